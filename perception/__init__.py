"""Perception: a synthetic underwater camera, an OpenCV pipeline detector, a filterpy navigation filter.

* :mod:`perception.camera`: pinhole camera on the vehicle (BlueROV2-like intrinsics, forward-down tilt).
* :mod:`perception.render`: synthetic frames of a pipeline on the seabed with underwater image
  formation (Akkaynak & Treibitz's revised model, Jerlov water types), lamp, noise, blur, marine snow.
* :mod:`perception.pipeline`: the classical detector: frame -> endpoints in pixels and the vehicle frame.
* :mod:`perception.estimation`: EKF (filterpy) over IMU, depth, USBL and heading, with gating,
  delayed-fix handling and reset; sensor simulators with stated noise figures.
* :mod:`perception.bench`: the figures of ``torchsub perception-bench``.
"""
