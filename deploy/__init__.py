"""Deployment: export a trained policy and fly it on ArduSub over MAVLink.

* :mod:`deploy.export`: TorchScript (+ ONNX) policy with a JSON manifest
  (``torchsub export``); :func:`deploy.export.load_policy` checks a file.
* :mod:`deploy.runner`: the MAVLink runner (``torchsub deploy``).
* :mod:`deploy.ardusub`: ArduSub's MAVLink conventions (modes, ids,
  ``MANUAL_CONTROL`` scaling), shared by the runner and the test vehicle.
* :mod:`deploy.loopback`: a MAVLink test vehicle on our physics for tests
  and users without ArduPilot (``torchsub test-vehicle``; not ArduSub).
* :mod:`deploy.sitl_bridge`: ArduPilot SITL's JSON physics backend on the
  6-DOF model (``torchsub sitl-bridge``).
* :mod:`deploy.sitl`: starts and stops ArduSub SITL with the bridge (tests,
  ``sitl-validate``).
* :mod:`deploy.validate`: the same policy and goals in the sim and on
  ArduSub SITL (``torchsub sitl-validate``).
* :mod:`deploy.flightlog`: the runner's per-cycle CSV log and its plot.
"""


class DeployError(RuntimeError):
    """A refusal at start or a failure talking to the vehicle, with the reason."""


__all__ = ["DeployError"]
