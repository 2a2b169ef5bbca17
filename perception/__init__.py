"""Perception: a synthetic underwater camera, an OpenCV pipeline detector, a filterpy navigation filter.

* :mod:`torchsub.perception.camera`: pinhole camera on the vehicle (BlueROV2-like intrinsics, forward-down tilt).
* :mod:`torchsub.perception.render`: synthetic frames of a pipeline on the seabed with underwater image
  formation (Akkaynak & Treibitz's revised model, Jerlov water types), lamp, noise, blur, marine snow.
* :mod:`torchsub.perception.pipeline`: the classical detector: frame -> endpoints in pixels and the vehicle frame.
* :mod:`torchsub.perception.estimation`: EKF (filterpy) over IMU, depth, USBL and heading, with gating,
  delayed-fix handling and reset; sensor simulators with stated noise figures.
* :mod:`torchsub.perception.navigation`: the filter run per vehicle inside a batched env.

The figures of ``torchsub perception bench`` and the ``perception-demo``
flight sit in the application layer (:mod:`torchsub.perception_bench`,
:mod:`torchsub.perception_demo`): they fly the pipeline task's tracks, and
perception, the lowest layer, imports nothing above it.
"""
