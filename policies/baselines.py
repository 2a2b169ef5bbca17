"""Classic controllers that act on the same tensordicts as learned policies.

Each baseline is a :class:`tensordict.nn.TensorDictModule`, so
``env.rollout(steps, policy=baseline)`` works as with any TorchRL policy. They
read the true ``"state"`` and ``"goal"`` of the task env (full-state
feedback), not the observation, so their behaviour does not depend on
observation options.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from envs.gnc import ssa
from envs.vehicles.base import VehicleModel

__all__ = ["ReportPID", "make_baseline", "BASELINES"]


class ReportPIDCore(nn.Module):
    """The report's proportional controller (SPEC B, "PID baseline").

    Body-frame error mapping, with ``e`` the world-frame goal error and θ the
    heading::

        surge = Kp (e_x cosθ + e_y sinθ)     sway = Kp (−e_x sinθ + e_y cosθ)
        heave = Kp e_z                        yaw  = Kp_θ ssa(θ_goal − θ)

    ``Kp = 1.0`` (x, y, z) and ``Kp_θ = 0.8``; the report's ``Ki = Kd = 0``
    (so the integral and derivative paths are omitted, not zeroed). The
    heading error is wrapped (the report's code used the raw difference).
    Commands are saturated to [−1, 1]. On the 6-DOF model the heave command is
    sent as ArduSub throttle (+ up) and roll/pitch (Heavy frame) are left at 0.

    Inputs ``state [..., n]``, ``goal [..., 4]`` (x, y, z, yaw); output
    ``action [..., action_dim]``.
    """

    def __init__(self, model: VehicleModel, kp: float = 1.0, kp_yaw: float = 0.8):
        super().__init__()
        if "thruster1" in model.action_names:
            raise ValueError("ReportPID drives pilot axes; use action_mode='pilot' for the 6-DOF model")
        self.model = model
        self.kp, self.kp_yaw = float(kp), float(kp_yaw)

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        m = self.model
        err = goal[..., :3] - m.position(state)
        yaw = m.yaw(state)
        c, s = torch.cos(yaw), torch.sin(yaw)
        surge = self.kp * (err[..., 0] * c + err[..., 1] * s)
        sway = self.kp * (-err[..., 0] * s + err[..., 1] * c)
        heave = self.kp * err[..., 2] * m.heave_sign
        turn = self.kp_yaw * ssa(goal[..., 3] - yaw)
        axes = torch.stack((surge, sway, heave, turn), -1)
        extra = m.action_dim - 4
        if extra:
            axes = torch.cat((axes, axes.new_zeros(*axes.shape[:-1], extra)), -1)
        return axes.clamp(-1.0, 1.0)


def ReportPID(model: VehicleModel, **gains) -> TensorDictModule:
    """The report's PID baseline as a TorchRL policy module."""
    return TensorDictModule(ReportPIDCore(model, **gains), in_keys=["state", "goal"], out_keys=["action"])


#: baseline name -> factory(model) -> TensorDictModule
BASELINES = {"report_pid": ReportPID}


def make_baseline(name: str, model: VehicleModel) -> TensorDictModule:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {sorted(BASELINES)}")
    return BASELINES[name](model)
