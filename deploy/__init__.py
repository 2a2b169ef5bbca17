"""Deployment: TorchScript/ONNX export and the MAVLink runner for ArduSub.

Empty in this release: the deployment issue (export, MAVLink runner, SITL
physics bridge, loopback test vehicle) builds it. The 6-DOF model's action
axes are already ArduSub's pilot axes (see :mod:`envs.vehicles.thrusters`),
so a policy trained now keeps its meaning there.
"""
