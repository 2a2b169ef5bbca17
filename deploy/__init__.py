"""Deployment: export a trained policy and fly it on ArduSub over MAVLink.

* :mod:`torchsub.deploy.export`: TorchScript (+ ONNX) policy with a JSON manifest
  (``torchsub export``); :func:`torchsub.deploy.export.load_policy` checks a file.
* :mod:`torchsub.deploy.runner`: the MAVLink runner (``torchsub fly``).
* :mod:`torchsub.deploy.ardusub`: ArduSub's MAVLink conventions (modes, ids,
  ``MANUAL_CONTROL`` scaling), shared by the runner and the test vehicle.
* :mod:`torchsub.deploy.loopback`: a MAVLink test vehicle on our physics for tests
  and users without ArduPilot (``torchsub serve test-vehicle``; not ArduSub).
* :mod:`torchsub.deploy.sitl_bridge`: ArduPilot SITL's JSON physics backend on the
  6-DOF model (``torchsub serve sitl-bridge``).
* :mod:`torchsub.deploy.sitl`: starts and stops ArduSub SITL with the bridge (tests,
  ``fly --target sitl``).
* :mod:`torchsub.deploy.validate`: the same policy and goals in the sim and on
  ArduSub SITL (``torchsub fly --target sitl``).
* :mod:`torchsub.deploy.flightlog`: the runner's per-cycle CSV log and its plot.
"""


class DeployError(RuntimeError):
    """A refusal at start or a failure talking to the vehicle, with the reason."""


__all__ = ["DeployError"]
