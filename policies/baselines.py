"""Classic controllers that act on the same tensordicts as learned policies.

Each baseline is a :class:`tensordict.nn.TensorDictModule`, so
``env.rollout(steps, policy=baseline)`` works as with any TorchRL policy. The
report's PID reads the true ``"state"`` and ``"goal"`` of the task env
(full-state feedback), not the observation, so its behaviour does not depend
on observation options; the LOS tracker reads the tracking env's
observation (its look-ahead points are true geometry).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchsub.envs.gnc import ssa
from torchsub.envs.vehicles.base import VehicleModel

__all__ = ["ReportPID", "LOSTracker", "AttitudePD", "PipelineSupervisor", "make_baseline", "BASELINES", "baseline_tasks"]


class ReportPIDCore(nn.Module):
    """The report's proportional controller (docs/spec.md §B, "PID baseline").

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


class LOSTrackerCore(nn.Module):
    """Line-of-sight guidance with proportional surge, sway, heave and yaw loops (our tracking baseline).

    Reads the tracking env's observation (:class:`torchsub.envs.tasks.tracking.TrackingEnv`):
    the look-ahead point ``point`` (index into its look-ahead list; default 2,
    1 m ahead) in the heading frame, ``(x, y, z)``. Heading command towards
    it, ``yaw = K_ψ atan2(y, x)`` (line-of-sight), surge ``K_u x`` limited
    to ``u_max`` and reduced in turns by ``cos`` of the LOS angle, sway
    ``K_v y``, heave ``K_z z`` along the model's heave sign. Gains tuned here
    on the line and the square (4-DOF and 6-DOF, no current):
    ``K_ψ = 1.5, K_u = 0.8, u_max = 0.6, K_v = 0.8, K_z = 1.5``.
    """

    def __init__(self, model: VehicleModel, point: int = 2, k_yaw: float = 1.5, k_u: float = 0.8, u_max: float = 0.6,
                 k_v: float = 0.8, k_z: float = 1.5):
        super().__init__()
        if "thruster1" in model.action_names:
            raise ValueError("LOSTracker drives pilot axes; use action_mode='pilot' for the 6-DOF model")
        self.model, self.point = model, int(point)
        self.k_yaw, self.k_u, self.u_max, self.k_v, self.k_z = k_yaw, k_u, u_max, k_v, k_z

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        p = observation[..., 3 * self.point: 3 * self.point + 3]
        x, y, z = p.unbind(-1)
        los = torch.atan2(y, x)
        surge = (self.k_u * x).clamp(-self.u_max, self.u_max) * torch.cos(los).clamp_min(0.0)
        axes = torch.stack((surge, self.k_v * y, self.k_z * z * self.model.heave_sign, self.k_yaw * los), -1)
        extra = self.model.action_dim - 4
        if extra:
            axes = torch.cat((axes, axes.new_zeros(*axes.shape[:-1], extra)), -1)
        return axes.clamp(-1.0, 1.0)


def LOSTracker(model: VehicleModel, **gains) -> TensorDictModule:
    """The LOS tracking baseline as a TorchRL policy module (tracking env only)."""
    return TensorDictModule(LOSTrackerCore(model, **gains), in_keys=["observation"], out_keys=["action"])


class AttitudePDCore(nn.Module):
    """Quaternion-error PD attitude control plus body-frame PD position hold (our hydrobatics baseline).

    Reads the hydrobatics env's observation (:class:`torchsub.envs.tasks.hydrobatics.HydrobaticsEnv`,
    all body frame): the attitude error one decision ahead ``e₁`` (3:6), the
    reference rate ``ω_ref`` (9:12), the hold point ``Δp`` (12:15), and the
    motion features ``v`` (15:18), ``ω`` (18:21). Pilot axes of the Heavy
    frame (forward, lateral, throttle, yaw, roll, pitch)::

        [roll, pitch, yaw] = K_a e₁ + K_ω (ω_ref − ω) + f |f|,   f = ω_ref / ω_max
        [forward, lateral, −throttle] = K_p Δp − K_v v

    (throttle + is up, i.e. −z body). ``ω_max`` is the model's top rate per
    axis with full stick (4.6, 4.6, 3.9 rad/s, measured on the model); the
    feed-forward ``f|f|`` holds the reference rate against the quadratic
    damping that dominates at these rates. Gains from a grid over 3 rad/s
    rolls and spins in ±0.3 m/s currents (success first, then drift):
    ``K_a = 3, K_ω = 0.3, K_p = 4, K_v = 2``; a larger ``K_ω`` (0.6) fails
    3-22 % of the rolls (ends tilted).
    """

    def __init__(self, model: VehicleModel, k_att: float = 3.0, k_rate: float = 0.3, k_pos: float = 4.0, k_vel: float = 2.0,
                 max_rate: tuple[float, float, float] = (4.6, 4.6, 3.9)):
        super().__init__()
        if tuple(model.action_names) != ("forward", "lateral", "throttle", "yaw", "roll", "pitch"):
            raise ValueError("AttitudePD drives the Heavy frame's six pilot axes (bluerov2_6dof, frame='vectored_6dof', "
                             f"action_mode='pilot'), not {model.action_names}")
        self.k_att, self.k_rate, self.k_pos, self.k_vel = k_att, k_rate, k_pos, k_vel
        self.register_buffer("max_rate", torch.tensor(max_rate))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        e1, w_ref = observation[..., 3:6], observation[..., 9:12]
        dp, v, w = observation[..., 12:15], observation[..., 15:18], observation[..., 18:21]
        ff = w_ref / self.max_rate.to(w_ref)
        rpy = self.k_att * e1 + self.k_rate * (w_ref - w) + ff * ff.abs()
        f = self.k_pos * dp - self.k_vel * v
        return torch.stack((f[..., 0], f[..., 1], -f[..., 2], rpy[..., 2], rpy[..., 0], rpy[..., 1]), -1).clamp(-1.0, 1.0)


def AttitudePD(model: VehicleModel, **gains) -> TensorDictModule:
    """The hydrobatics baseline as a TorchRL policy module (hydrobatics env only)."""
    return TensorDictModule(AttitudePDCore(model, **gains), in_keys=["observation"], out_keys=["action"])


class PipelineSupervisorCore(nn.Module):
    """The paper's heuristic supervisor (docs/spec.md §A4) on the BlueROV2's sticks (our pipeline baseline).

    Reads the BlueROV2 pipeline env's observation (:class:`torchsub.envs.tasks.pipeline_rov.PipelineROVEnv`:
    ``x1, y1, x2, y2, seen, u, v, r, dz``). As the paper's supervisor it heads for the visible endpoint
    furthest from the vehicle: ``α = atan2(lateral, forward)`` of that end, yaw stick ``K_ψ α``;
    forward stick ``u_max cos α`` (no surge while it points more than 90° off), lateral stick
    ``K_y e_dist`` towards the pipe's centre line (``e_dist = (x1 + x2)/2``), throttle ``−K_z dz``
    (throttle + climbs). Out of view it centres the sticks (the env's search flies then). Gains tuned
    here on the random tracks in ALT_HOLD (docs/results/pipeline.md, "Trained"):
    ``K_ψ = 1.5, u_max = 0.5, K_y = 0.8, K_z = 1.0``.
    """

    def __init__(self, model: VehicleModel, k_yaw: float = 1.5, u_max: float = 0.5, k_lat: float = 0.8, k_z: float = 1.0):
        super().__init__()
        if "thruster1" in model.action_names:
            raise ValueError("PipelineSupervisor drives pilot axes; use action_mode='pilot' for the 6-DOF model")
        self.model = model
        self.k_yaw, self.u_max, self.k_lat, self.k_z = k_yaw, u_max, k_lat, k_z

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x1, y1, x2, y2, seen, dz = (observation[..., i] for i in (0, 1, 2, 3, 4, 8))
        far_is_further = x1 * x1 + y1 * y1 >= x2 * x2 + y2 * y2
        lat, fwd = torch.where(far_is_further, x1, x2), torch.where(far_is_further, y1, y2)
        alpha = torch.atan2(lat, fwd)
        axes = torch.stack((self.u_max * torch.cos(alpha).clamp_min(0.0), self.k_lat * 0.5 * (x1 + x2), -self.k_z * dz,
                            self.k_yaw * alpha), -1) * (seen > 0.5).to(observation.dtype).unsqueeze(-1)
        extra = self.model.action_dim - 4
        if extra:
            axes = torch.cat((axes, axes.new_zeros(*axes.shape[:-1], extra)), -1)
        return axes.clamp(-1.0, 1.0)


def PipelineSupervisor(model: VehicleModel, **gains) -> TensorDictModule:
    """The heuristic pipeline supervisor as a TorchRL policy module (BlueROV2 pipeline env only)."""
    return TensorDictModule(PipelineSupervisorCore(model, **gains), in_keys=["observation"], out_keys=["action"])


#: baseline name -> factory(model) -> TensorDictModule
BASELINES = {"report_pid": ReportPID, "los": LOSTracker, "attitude_pd": AttitudePD, "supervisor": PipelineSupervisor}


#: baseline name -> the tasks whose tensordicts it reads (the PID: ``state`` and ``goal``; LOS and the
#: attitude PD: their task's observation layout)
def baseline_tasks(name: str) -> list[str]:
    """The tasks baseline ``name`` drives: those whose spec lists it (:data:`torchsub.envs.registry.SPECS`)."""
    from torchsub.envs.registry import SPECS

    return [task for task, spec in SPECS.items() if name in spec.baselines]


def make_baseline(name: str, model: VehicleModel, task: str | None = None) -> TensorDictModule:
    """Baseline ``name`` for ``model``; with ``task``, refuse a task whose tensordicts it cannot read."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {sorted(BASELINES)}")
    if task is not None and task not in baseline_tasks(name):
        raise ValueError(f"baseline {name!r} drives the {' and '.join(baseline_tasks(name))} task(s), not {task!r}")
    return BASELINES[name](model)


def make_controller(name: str, env):
    """A controller for ``env`` by name: a classic baseline, or ``"random"`` / ``"zero"`` actions."""
    import torch
    from torchrl.envs.utils import RandomPolicy

    from torchsub import envs

    if name == "random":
        return RandomPolicy(env.action_spec)
    if name == "zero":
        return lambda td: td.set("action", torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype, device=env.device))
    task = next((t for t, cls in envs.TASKS.items() if type(env) is cls), None)
    return make_baseline(name, env.model, task)
