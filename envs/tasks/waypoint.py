"""The report's waypoint-reaching task as a batched, stateless TorchRL env.

Description
    Each episode a vehicle starts at the origin and must reach one goal pose
    (position and heading) within 50 decisions (report, §3: "generalisable
    policy"). Works with any :class:`~envs.vehicles.base.VehicleModel`.

Observation ``[B, 4 + k]`` (SI units, radians)
    ``[off_x, off_y, off_z, off_θ, *motion]``: the goal offset ``goal − pos``
    rotated into the vehicle's heading frame (``offset_frame="body"``, the
    default) or left in the world frame (``"world"``, the report's literal
    choice; with a free start heading the policy then cannot tell which way is
    forward), ``off_θ = ssa(θ_goal − θ)`` wrapped to [−π, π), then the model's
    motion features (4-DOF: ``vx, vy, vz, ω``; 6-DOF: ``u, v, w, p, q, r`` and
    gravity in the body frame). Unnormalised: normalise with a TorchRL
    transform (``ObservationNorm``/``VecNorm``).

Action ``[B, action_dim]`` in [−1, 1]
    The model's axes (4-DOF: surge, sway, heave, yaw; 6-DOF: ArduSub pilot
    axes or raw thrusters). Non-finite entries are **neutralised**: NaN -> 0
    (centred stick), ±inf -> ±1, everything saturated to [−1, 1]
    (:func:`~envs.vehicles.base.sanitize_action`). A wrong shape raises.

Start state and goals (``preset``)
    ``report``: start yaw ~ U(−2π, 2π); goal at distance R ~ U(0.5, 2) m in a
    uniformly random direction; goal yaw ~ U(−2π, 2π); success within 0.1 m
    and 0.1 rad (heading error wrapped). ``report_code``: as the report's code
    when its results table was made: start yaw 0; goal uniform in a ball of
    radius 1 m; goal yaw ~ U(−π/2, π/2); success 0.1 m and 0.2 rad.

Termination / truncation (kept apart)
    ``terminated``: success; leaving the world (|x|, |y| > 15 m or
    |z| > 10 m); moving away (distance > d₀ + 0.5 m). ``truncated``: 50 steps.
    ``success`` is also reported on its own, with ``success_position``
    (position condition only, as the report's code tested). A non-finite
    state (diverged physics; not seen with sanitised actions) terminates as a
    failure with reward −1000 and a zero observation rather than propagating
    NaN into learning.

Reward (``reward=``, see :data:`REWARDS`), d the distance, e the wrapped heading error
    ``l2`` (report eq. 2): ``−d² − 0.1e² + 1000·success``.
    ``exponential`` (eq. 3, with the printed ``+0.1e^{θ²}`` read as the intended
    ``e^{−θ²}``; the printed form grows without bound away from the goal):
    ``e^{−d²} + 0.1e^{−e²} + 1000·success``.
    ``progress`` (eq. 4): ``1000·success + e^{−d²} + e^{−e²} + 20(d_{t−1} − d_t)
    − 500·[bounds or moving away]``.
    ``report_code`` (the report's code for its table, SPEC B1):
    ``e^{−d³} + e^{−e²} + 15(d_min − d) − 500·terminated + 1500·success``
    with ``d_min`` the closest distance before this step.
    Every reward then has ``time_penalty`` (default 0) subtracted per step:
    the report's "time penalty" option, available to all four.

Arguments
    See :class:`WaypointEnv`. Physical parameters live under ``"params"`` in
    the tensordict (one set per batch element); pass ``params=`` to change them.
    The tensordict's ``"params"`` share storage with ``env.params`` (they are
    constant across episodes and not copied every reset): an in-place edit of
    either changes the physics of that element from the next step on.

Filtered navigation (``estimate=True``)
    The observation is built from a navigation filter's estimate instead of
    the true state: one filterpy EKF per element fed by simulated IMU, depth,
    heading and USBL (:class:`perception.navigation.FilteredNavigation`, noise
    figures in :mod:`perception.estimation`). Reward, success and
    termination stay on the true state. 1-D batches only; numpy on the CPU
    (for evaluation and small batches).

Version history
    v0: first release.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from ._specs import done_spec

from ..gnc import ssa
from ..vehicles.base import VehicleModel, sanitize_action

__all__ = ["WaypointEnv", "WaypointPreset", "PRESETS", "REWARDS", "observe"]


@dataclass(frozen=True)
class WaypointPreset:
    """Goal sampling and success thresholds of one waypoint-task variant."""

    start_yaw: tuple[float, float]  # rad, uniform range
    goal_radius: tuple[float, float]  # m, uniform range of the goal distance
    goal_in_ball: bool  # True: uniform in the ball of radius goal_radius[1]
    goal_yaw: tuple[float, float]  # rad, uniform range
    success_distance: float  # m
    success_heading: float  # rad (heading error wrapped to [-pi, pi))
    reward: str  # default reward function of this preset
    source: str


PRESETS: dict[str, WaypointPreset] = {
    "report": WaypointPreset(
        start_yaw=(-2 * math.pi, 2 * math.pi), goal_radius=(0.5, 2.0), goal_in_ball=False,
        goal_yaw=(-2 * math.pi, 2 * math.pi), success_distance=0.1, success_heading=0.1,
        reward="progress", source="report text §3 (generalisable policy), SPEC B",
    ),
    "report_code": WaypointPreset(
        start_yaw=(0.0, 0.0), goal_radius=(0.0, 1.0), goal_in_ball=True,
        goal_yaw=(-math.pi / 2, math.pi / 2), success_distance=0.1, success_heading=0.2,
        reward="report_code", source="report repository at its results-table commit, SPEC B1",
    ),
}


# ---------------------------------------------------------------- rewards
# Each reward is a pure function of the step's quantities (all [B] tensors):
# d, d_prev, d_min (closest distance before this step), e (wrapped heading
# error), success, failed (bounds or moving away), time_penalty (float).
RewardFn = Callable[..., torch.Tensor]


def reward_l2(d, d_prev, d_min, e, success, failed, time_penalty):
    return -d * d - 0.1 * e * e + 1000.0 * success


def reward_exponential(d, d_prev, d_min, e, success, failed, time_penalty):
    return torch.exp(-d * d) + 0.1 * torch.exp(-e * e) + 1000.0 * success


def reward_progress(d, d_prev, d_min, e, success, failed, time_penalty):
    return 1000.0 * success + torch.exp(-d * d) + torch.exp(-e * e) + 20.0 * (d_prev - d) - 500.0 * failed


def reward_report_code(d, d_prev, d_min, e, success, failed, time_penalty):
    terminated = torch.maximum(success, failed)
    return torch.exp(-d**3) + torch.exp(-e * e) + 15.0 * (d_min - d) - 500.0 * terminated + 1500.0 * success


REWARDS: dict[str, RewardFn] = {
    "l2": reward_l2,
    "exponential": reward_exponential,
    "progress": reward_progress,
    "report_code": reward_report_code,
}


def observe(model: VehicleModel, state: torch.Tensor, goal: torch.Tensor, offset_frame: str = "body"):
    """The task's observation ``[..., 4 + k]`` and the wrapped heading error ``[...]``.

    ``state [..., state_dim]`` of ``model``, ``goal [..., 4]`` = ``[x, y, z, ψ]``
    in the model's frame (see the module docstring for the layout). The one
    definition of the observation: the env and the MAVLink runner
    (:mod:`deploy.runner`) both call it, so a deployed policy sees exactly
    what it was trained on.
    """
    offset = goal[..., :3] - model.position(state)
    yaw = model.yaw(state)
    if offset_frame == "body":
        c, s = torch.cos(yaw), torch.sin(yaw)
        ox, oy = offset[..., 0], offset[..., 1]
        offset = torch.stack((c * ox + s * oy, -s * ox + c * oy, offset[..., 2]), -1)
    elif offset_frame != "world":
        raise ValueError(f"offset_frame must be 'body' or 'world', got {offset_frame!r}")
    heading_err = ssa(goal[..., 3] - yaw)
    obs = torch.cat((offset, heading_err.unsqueeze(-1), model.motion_features(state)), -1)
    return obs, heading_err


def _choice(name: str, value: str, known) -> str:
    if value not in known:
        raise ValueError(f"unknown {name} {value!r}; known: {sorted(known)}")
    return value


class WaypointEnv(EnvBase):
    """Batched waypoint task (full description in the module docstring).

    Args:
        model: the vehicle model.
        batch_size: number of vehicles stepped together, e.g. ``[4096]``.
        device: torch device (CPU or CUDA).
        preset: ``"report"`` or ``"report_code"``.
        reward: a name in :data:`REWARDS`; default the preset's.
        max_steps: truncation horizon (decisions); report: 50.
        world_xy, world_z: world half-extents (m); report: 15, 10.
        move_away_margin: terminate when d > d₀ + margin (m); report: 0.5.
        success_distance, success_heading: override the preset's thresholds.
        offset_frame: ``"body"`` (heading frame, default) or ``"world"``.
        time_penalty: per-step penalty subtracted from the reward (≥ 0).
        params: physical parameters (a TensorDict of ``batch_size``); default
            the model's.
        dtype: float32 (default) or float64.
        seed: seed of the env's ``torch.Generator``.
    """

    batch_locked = True

    def __init__(
        self,
        model: VehicleModel,
        batch_size: Sequence[int] = (1,),
        device: torch.device | str | None = None,
        *,
        preset: str = "report",
        reward: str | None = None,
        max_steps: int = 50,
        world_xy: float = 15.0,
        world_z: float = 10.0,
        move_away_margin: float = 0.5,
        success_distance: float | None = None,
        success_heading: float | None = None,
        offset_frame: str = "body",
        time_penalty: float = 0.0,
        params: TensorDictBase | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
        estimate: bool = False,
    ):
        batch_size = torch.Size(batch_size)
        if len(batch_size) == 0 or any(b < 1 for b in batch_size):
            raise ValueError(f"batch_size must be a non-empty shape of positive sizes, got {list(batch_size)}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.preset = PRESETS[_choice("preset", preset, PRESETS)]
        self.preset_name = preset
        self.reward_name = _choice("reward", reward or self.preset.reward, REWARDS)
        self.offset_frame = _choice("offset_frame", offset_frame, ("body", "world"))
        for name, value, lo, hi in (
            ("max_steps", max_steps, 1, 100_000),
            ("world_xy", world_xy, 0.1, 1e4),
            ("world_z", world_z, 0.1, 1e4),
            ("move_away_margin", move_away_margin, 0.0, 1e4),
            ("time_penalty", time_penalty, 0.0, 1e4),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} must be a finite number in [{lo}, {hi}], got {value!r}")
        self.success_distance = self.preset.success_distance if success_distance is None else success_distance
        self.success_heading = self.preset.success_heading if success_heading is None else success_heading
        for name, value in (("success_distance", self.success_distance), ("success_heading", self.success_heading)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        super().__init__(device=device, batch_size=batch_size)
        self.model = model
        self.max_steps = int(max_steps)
        self.world_xy, self.world_z = float(world_xy), float(world_z)
        self.move_away_margin = float(move_away_margin)
        self.time_penalty = float(time_penalty)
        self.dtype_ = dtype
        default = model.default_params(batch_size, device=self.device, dtype=dtype)
        if params is None:
            params = default
        else:
            if tuple(params.batch_size) != tuple(batch_size):
                raise ValueError(f"params batch_size {list(params.batch_size)} != env batch_size {list(batch_size)}")
            missing = set(default.keys()) - set(params.keys())
            if missing:
                raise ValueError(f"params lack {sorted(missing)} for model {model.name}")
            params = params.to(self.device)
        self.params = params
        self.navigation_filter = None
        if estimate:
            if len(batch_size) != 1:
                raise ValueError(f"estimate=True needs a 1-D batch, got {list(batch_size)}")
            from perception.navigation import FilteredNavigation

            self.navigation_filter = FilteredNavigation(batch_size[0], model.dt, seed=0 if seed is None else int(seed))
        self._make_specs()
        self.set_seed(seed if seed is not None else int(torch.empty((), dtype=torch.int64).random_().item()))

    # ---------------------------------------------------------------- specs
    @property
    def observation_dim(self) -> int:
        return 4 + len(self.model.motion_feature_names)

    @property
    def observation_names(self) -> tuple[str, ...]:
        return ("off_x", "off_y", "off_z", "off_yaw", *self.model.motion_feature_names)

    def _make_specs(self):
        B, dev, dt = self.batch_size, self.device, self.dtype_

        def unb(*shape, dtype=dt):
            return Unbounded(shape=(*B, *shape), device=dev, dtype=dtype)

        def from_td(td):
            return Composite(
                {k: from_td(v) if isinstance(v, TensorDictBase) else Unbounded(shape=v.shape, dtype=v.dtype, device=dev)
                 for k, v in td.items()},
                shape=td.shape, device=dev,
            )

        def state_entries():
            return dict(
                state=unb(self.model.state_dim),
                goal=unb(4),
                d0=unb(),
                d_min=unb(),
                step_count=Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
                params=from_td(self.params),
            )

        self.observation_spec = Composite(
            observation=unb(self.observation_dim),
            success=Unbounded(shape=(*B, 1), dtype=torch.bool, device=dev),
            success_position=Unbounded(shape=(*B, 1), dtype=torch.bool, device=dev),
            **state_entries(),
            shape=B, device=dev,
        )
        self.state_spec = Composite(**state_entries(), shape=B, device=dev)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, self.model.action_dim), dtype=dt, device=dev)
        self.reward_spec = unb(1)
        self.done_spec = done_spec(B, dev)

    def _set_seed(self, seed: int | None):
        # Two streams: episode sampling (resets) and the dynamics noise. The noise
        # stream is drawn for the whole batch every step, so with the same seed
        # every controller meets the same disturbances, however its episodes end.
        seed = int(seed) if seed is not None else 0
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(seed)
        self.noise_rng = torch.Generator(device=self.device)
        self.noise_rng.manual_seed((seed * 0x9E3779B1 + 0x632BE5AB) % (2**63))
        if getattr(self, "navigation_filter", None) is not None:  # simulated sensor noise follows the env seed
            import numpy as np

            self.navigation_filter.rng = np.random.default_rng(seed)

    def rng_state(self) -> dict:
        """Both generator states (for exact checkpoint/resume), and the sensor noise stream with ``estimate``."""
        state = {"reset": self.rng.get_state(), "noise": self.noise_rng.get_state()}
        if getattr(self, "navigation_filter", None) is not None:
            state["sensors"] = self.navigation_filter.rng.bit_generator.state
        return state

    def set_rng_state(self, state: dict) -> None:
        self.rng.set_state(state["reset"])
        self.noise_rng.set_state(state["noise"])
        if getattr(self, "navigation_filter", None) is not None and "sensors" in state:
            self.navigation_filter.rng.bit_generator.state = state["sensors"]

    # -------------------------------------------------------------- helpers
    def _uniform(self, lo: float, hi: float, shape=()) -> torch.Tensor:
        u = torch.rand((*self.batch_size, *shape), generator=self.rng, device=self.device, dtype=self.dtype_)
        return lo + (hi - lo) * u

    def _observe(self, state, goal):
        return observe(self.model, state, goal, self.offset_frame)

    def _estimated_observation(self, nav: dict, goal: torch.Tensor) -> torch.Tensor:
        est_state = self.model.state_from_navigation(nav["position_ned"], nav["velocity_ned"], nav["euler"], nav["body_rates"])
        obs, _ = self._observe(est_state, goal)
        return torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)

    def _distance(self, state, goal):
        return (goal[..., :3] - self.model.position(state)).norm(dim=-1)

    # ------------------------------------------------------------ reset/step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        p = self.preset
        B = self.batch_size
        start_yaw = self._uniform(*p.start_yaw)
        position = torch.zeros((*B, 3), device=self.device, dtype=self.dtype_)
        direction = torch.randn((*B, 3), generator=self.rng, device=self.device, dtype=self.dtype_)
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        if p.goal_in_ball:
            radius = p.goal_radius[1] * self._uniform(0.0, 1.0) ** (1.0 / 3.0)
        else:
            radius = self._uniform(*p.goal_radius)
        goal = torch.cat((position + radius.unsqueeze(-1) * direction, self._uniform(*p.goal_yaw).unsqueeze(-1)), -1)
        state = self.model.initial_state(position, start_yaw)
        obs, heading_err = self._observe(state, goal)
        if self.navigation_filter is not None:
            mask = tensordict.get("_reset", None) if tensordict is not None else None
            mask = None if mask is None else mask.reshape(-1).cpu().numpy()
            obs = self._estimated_observation(self.navigation_filter.reset(self.model.navigation(state), mask), goal)
        d = self._distance(state, goal)
        false = torch.zeros((*B, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                # every entry its own tensor: TorchRL's partial reset writes in place
                # (``where(..., out=...)``), so aliased entries would overwrite each other
                "state": state, "goal": goal, "d0": d, "d_min": d.clone(),
                "step_count": torch.zeros((*B, 1), dtype=torch.int64, device=self.device),
                # the env's per-element parameters (not a copy: they are constant
                # across episodes; change them with ``env.params`` or ``params=``)
                "params": self.params,
                "observation": obs, "success": false, "success_position": false.clone(),
                "done": false.clone(), "terminated": false.clone(), "truncated": false.clone(),
            },
            batch_size=B, device=self.device,
        )

    def _transition(self, state, goal, d0, d_min, step_count, action, params, noise):
        """The pure tensor part of a step: tensors in, tensors out."""
        m = self.model
        d_prev = self._distance(state, goal)
        action = sanitize_action(action)
        state = m.step(state, action, params, noise)
        obs, heading_err = self._observe(state, goal)
        d = self._distance(state, goal)
        pos = m.position(state)
        at_position = d < self.success_distance
        success = at_position & (heading_err.abs() < self.success_heading)
        out_of_bounds = (pos[..., :2].abs() > self.world_xy).any(-1) | (pos[..., 2].abs() > self.world_z)
        moved_away = d > d0 + self.move_away_margin
        nonfinite = ~torch.isfinite(obs.sum(-1))  # NaN/inf anywhere in the state reaches the observation
        failed = (out_of_bounds | moved_away | nonfinite) & ~success
        step_count = step_count + 1
        terminated = (success | failed).unsqueeze(-1)
        truncated = (step_count >= self.max_steps) & ~terminated
        dtype = state.dtype
        reward = REWARDS[self.reward_name](
            d, d_prev, d_min, heading_err, success.to(dtype), failed.to(dtype), self.time_penalty
        )
        if self.time_penalty:
            reward = reward - self.time_penalty
        # a diverged element: finite placeholders, the failure reward, terminated (above)
        reward = torch.where(nonfinite, torch.full_like(reward, -1000.0), reward).unsqueeze(-1)
        obs = torch.where(nonfinite.unsqueeze(-1), torch.zeros_like(obs), obs)
        return (state, obs, torch.minimum(d_min, d), step_count, success.unsqueeze(-1),
                at_position.unsqueeze(-1), reward, terminated, truncated)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        m = self.model
        action = tensordict["action"]
        m.check_action(action, self.batch_size)
        state = tensordict["state"]
        noise = None
        if m.noise_dim:
            noise = torch.randn((*self.batch_size, m.noise_dim), generator=self.noise_rng, device=self.device, dtype=state.dtype)
        params = tensordict["params"]
        (state, obs, d_min, step_count, success, at_position, reward, terminated, truncated) = self._transition(
            state, tensordict["goal"], tensordict["d0"], tensordict["d_min"],
            tensordict["step_count"], action, params, noise,
        )
        if self.navigation_filter is not None:
            est = self.navigation_filter.step(m.navigation(tensordict["state"]), m.navigation(state))
            obs = self._estimated_observation(est, tensordict["goal"])
        return TensorDict(
            {
                # pass-through entries are copied: a later in-place partial reset must
                # not rewrite earlier steps that a rollout still holds
                "state": state, "goal": tensordict["goal"].clone(), "d0": tensordict["d0"].clone(), "d_min": d_min,
                "step_count": step_count, "params": params,
                "observation": obs, "success": success, "success_position": at_position,
                "reward": reward,
                "done": terminated | truncated, "terminated": terminated, "truncated": truncated,
            },
            batch_size=self.batch_size, device=self.device,
        )
