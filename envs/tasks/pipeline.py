"""The paper's pipeline-following task (docs/spec.md §A) as a batched, stateless TorchRL env.

Description
    A torpedo AUV (:class:`~torchsub.envs.vehicles.auv_3dof.PaperAUV3DOF`) flies over a
    pipeline lying on the seabed, seen by a downward camera. Each decision
    (1 Hz) picks a waypoint angle ``a``; the earth-frame PD controller flies
    towards the waypoint at ``a`` on a circle of radius R for 1 s (10 inner
    RK4 steps of 0.1 s). Episodes are 20 decisions (docs/spec.md §A2).

Pipelines (``track=``), polylines in the horizontal NED plane (m), the
vehicle starting at the origin heading north (ψ = 0) 1 m along the first
segment, with a random lateral offset U(±0.3) m, heading U(±10°) and surge
U(0.2, 0.35) m/s:

* ``analysis``: three straight segments with two 90° **left** turns:
  (−1, 0) → (3.5, 0) → (3.5, −3) → (−10, −3).
* ``mirror``: the same with right turns (east negated).
* ``paper_validation``: the paper's validation experiment as its text reads
  (Fig. 4 shows a ~20 m × 20 m path with several turns, and the learner was
  trained on 90° turns of both signs), never used for training: six
  segments over 19 m × 18 m with five 90° turns, left, right, right, left,
  right: (−1, 0) → (6, 0) → (6, −6) → (12, −6) → (12, 6) → (18, 6) →
  (18, 12).
* ``validation``: our harder extension, never used for training: seven
  segments over ~19 m × 20 m, 90° and **45°** turns of both signs
  (−1, 0) → (6, 0) → (6, 6) → (12, 12) → (18, 12) → (18, 4) → (12, −2) →
  (12, −8).
* ``random``: a new random polyline per element at every reset (from the
  env's generator): 1 m behind the start, then a first straight of
  U(3, 5) m ahead and four segments of U(2, 5) m, each turning by
  ±U(30°, 90°), either sign.
A list of names gives element ``i`` the track ``names[i % len(names)]``.

Camera (the visible rectangle, paper Fig. 2): in the vehicle frame,
forward 0–3 m and lateral −1–1 m by default (the ranges of the RBF centres of
``y1`` and ``x1``, ``x2``: docs/spec.md §A3); ``camera_lateral`` sets the
half-width (the rendered camera of ``perception/`` sees ±1.9 m at 2 m
altitude). The visible pipe is the pipeline clipped
to it; of its connected visible pieces the one furthest along the pipeline is
used: its far end ``(x1, y1)`` and its near end ``(x2, y2)`` in camera
coordinates, **x lateral (+ starboard), y forward** (m).

Observation ``[B, 4]``: ``[x1, y1, x2, u]`` (m, m, m, m/s; docs/spec.md §A2). While the
pipe is not in view it is ``[0, 0, 0, u]`` and ``lost`` is True.

Action ``[B, 1]`` in [−1, 1]: the waypoint angle ``a = action · π/2`` (rad,
+ starboard). Non-finite actions are neutralised (NaN -> 0, straight ahead).

Reward (paper eq. 19, angles in radians), on the state after the decision::

    R = u − e_dist² − e_angle² − (a − a_prev)²

with ``e_dist = (x1 + x2)/2`` (m, the visible pipe's lateral offset from the
image centre line) and ``e_angle = atan2(x1 − x2, y1 − y2)`` (rad, its angle
from the image vertical). While the pipe is lost the safety behaviour flies
and every decision costs ``h`` (default −100, docs/spec.md §A2); the action
is ignored. The paper says only "a heuristic circular search algorithm";
``search=`` picks the reading:

* ``rotate`` (default): surge and sway damped to zero, yaw rate 0.3 rad/s
  towards the side the pipe was last seen on (a search in place).
* ``last_seen``: the PD controller flies back to the furthest pipe point
  last in view (its world position is remembered), which it then circles
  at 1–2 m, as the printed PD does around any fixed point, until the
  camera finds the pipe. A vehicle that has not seen the pipe since its
  reset has no such point and searches as ``rotate`` does. ``supervisor_action`` holds the
heuristic supervisor's angle (rad): the direction of the visible pipe
endpoint furthest from the vehicle (docs/spec.md §A4), clipped to ±90°.

Perception in the loop (``perception=True``): the observation, the lost
flag, the side last seen and the supervisor's angle come from a rendered
camera frame of each vehicle (:func:`torchsub.perception.render.render`, water type
``water``, at ``altitude`` m, 640×480, the camera of
:class:`torchsub.perception.camera.PinholeCamera`) through the OpenCV detector
(:func:`torchsub.perception.pipeline.detect`) instead of the geometric rectangle; the
reward (its ``e_dist``, ``e_angle`` and lost penalty) comes from the *true*
visible centre-line of that same camera (a training signal, not a sensor). That camera sees 0.48 m behind to 2.71 m ahead and ±1.9 m wide
at 2 m altitude, not exactly the rectangle above, so ``x1, y1, x2`` differ
slightly in range from the geometric ones. About 35 ms per vehicle and
decision on one core: meant for evaluation and small batches.

Termination: ``terminated`` when the vehicle passes the end of the track
(within 1 m of its last point); ``truncated`` at ``max_steps`` (20).
``success``: the episode ended without ever losing the pipe.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from ..checks import check_choice, check_range
from ..vehicles.auv_3dof import PaperAUV3DOF
from ..registry import register_task
from .base import TaskEnv, config_names

__all__ = ["PipelineEnv", "TRACKS", "VALIDATION_TRACKS", "SEARCHES", "camera_view", "clip_polyline", "heading_frame", "CAMERA",
           "pipeline_reward", "random_tracks", "redraw_random"]

TRACKS: dict[str, tuple[tuple[float, float], ...]] = {
    "analysis": ((-1.0, 0.0), (3.5, 0.0), (3.5, -3.0), (-10.0, -3.0)),
    "mirror": ((-1.0, 0.0), (3.5, 0.0), (3.5, 3.0), (-10.0, 3.0)),
    "paper_validation": ((-1.0, 0.0), (6.0, 0.0), (6.0, -6.0), (12.0, -6.0), (12.0, 6.0), (18.0, 6.0), (18.0, 12.0)),
    "validation": ((-1.0, 0.0), (6.0, 0.0), (6.0, 6.0), (12.0, 12.0), (18.0, 12.0), (18.0, 4.0), (12.0, -2.0), (12.0, -8.0)),
}
#: the validation tracks (never trained on): the paper's reading first, then our harder extension
VALIDATION_TRACKS = ("paper_validation", "validation")
#: the safety behaviours while the pipe is lost (module docstring)
SEARCHES = ("rotate", "last_seen")
#: the visible rectangle in the vehicle frame (m): forward [0, 3], lateral [-1, 1]
CAMERA = {"forward": (0.0, 3.0), "lateral": (-1.0, 1.0)}


def pipeline_reward(u, e_dist, e_angle, a, a_prev):
    """Paper eq. 19: ``u − e_dist² − e_angle² − (a − a_prev)²`` (m/s, m, rad, rad, rad)."""
    return u - e_dist**2 - e_angle**2 - (a - a_prev) ** 2


RANDOM_POINTS = 6  # points of a random track: the start and five segment ends (module docstring)


def random_tracks(n: int, generator: torch.Generator, device=None, dtype=torch.float32) -> torch.Tensor:
    """``[n, 6, 2]`` random polylines (module docstring), starting 1 m behind the origin heading north."""
    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand((n, *shape), generator=generator, device=device, dtype=dtype)

    turns = u(math.radians(30), math.radians(90), 4) * torch.where(u(0, 1, 4) < 0.5, -1.0, 1.0)
    heading = torch.cat((torch.zeros(n, 1, device=device, dtype=dtype), turns.cumsum(-1)), -1)  # [n, 5]
    lengths = torch.cat((u(3, 5, 1) + 1.0, u(2, 5, 4)), -1)
    steps = torch.stack((torch.cos(heading), torch.sin(heading)), -1) * lengths.unsqueeze(-1)
    start = torch.tensor([-1.0, 0.0], device=device, dtype=dtype).expand(n, 1, 2)
    return torch.cat((start, start + steps.cumsum(1)), 1)


def redraw_random(tracks: torch.Tensor, rows: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """``tracks [B, P, 2]`` with new :func:`random_tracks` in ``rows [B]`` (padded to P points). Drawn for every row,
    so the generator's stream does not depend on which rows are reset."""
    B, P = tracks.shape[:2]
    fresh = random_tracks(B, generator, tracks.device, tracks.dtype)
    if P > fresh.shape[1]:
        fresh = torch.cat((fresh, fresh[:, -1:].expand(B, P - fresh.shape[1], 2)), 1)
    return torch.where(rows[:, None, None], fresh, tracks)


def _per_vehicle(name: str, value, check) -> list:
    """A scalar option or a non-empty list of them (one per vehicle, cycled), each checked."""
    values = [value] if isinstance(value, (str, int, float)) else list(value)
    if not values:
        raise ValueError(f"{name} must be a value or a non-empty list of values")
    for v in values:
        check(v)
    return values


def _stack_tracks(names: Sequence[str], batch: int, device, dtype, generator=None) -> torch.Tensor:
    """``[B, P, 2]`` polylines; shorter tracks padded by repeating their last point (zero-length segments)."""
    for n in names:
        if n not in TRACKS and n != "random":
            raise ValueError(f"unknown track {n!r}; known: {sorted(TRACKS) + ['random']}")
    P = max(len(TRACKS[n]) if n in TRACKS else RANDOM_POINTS for n in names)
    polys = []
    for i in range(batch):
        name = names[i % len(names)]
        pts = list(TRACKS[name]) if name in TRACKS else [(0.0, 0.0)] * RANDOM_POINTS  # random: filled at reset
        polys.append(pts + [pts[-1]] * (P - len(pts)))
    return torch.tensor(polys, device=device, dtype=dtype)


def camera_view(pose: torch.Tensor, track: torch.Tensor, forward=CAMERA["forward"], lateral=CAMERA["lateral"]):
    """Visible pipe endpoints from ``pose [B, 3]`` (north, east, ψ) over ``track [B, P, 2]``.

    Returns ``(visible [B], far [B, 2], near [B, 2])`` with points as
    ``(lateral, forward)`` camera coordinates (m); zeros where not visible.
    Each segment is clipped to the rectangle (:func:`clip_polyline`); the connected
    visible piece furthest along the pipeline is chosen (module docstring).
    """
    fwd, lat = heading_frame(pose, track)
    # the rectangle as half-planes n·(forward, lateral) <= c
    halfplanes = ((-1.0, 0.0, -forward[0]), (1.0, 0.0, forward[1]), (0.0, -1.0, -lateral[0]), (0.0, 1.0, lateral[1]))
    return clip_polyline(fwd, lat, halfplanes)


def heading_frame(pose: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``points [B, P, 2]`` (north, east) relative to ``pose [B, ≥3]`` (north, east, ψ): ``(forward, lateral)`` ``[B, P]`` each."""
    rel = points - pose[:, None, 0:2]
    c, s = torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3])
    return c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]


def clip_polyline(fwd: torch.Tensor, lat: torch.Tensor, halfplanes, choose: str = "last"):
    """The visible piece of polylines ``(fwd, lat) [B, P]`` inside a convex region: ``(visible [B], far [B, 2], near [B, 2])``.

    ``halfplanes``: ``(n_f, n_l, c)`` triples, the region ``n_f·forward + n_l·lateral <= c`` (numbers or
    tensors broadcasting to ``[B, P-1]``). Each segment is clipped by Liang–Barsky (Cyrus–Beck for a
    general convex polygon); of the connected visible pieces the one furthest along the polyline
    (``choose="last"``, the paper's camera) or the longest (``"longest"``, as the OpenCV detector keeps
    the largest region) is chosen: ``far`` its end, ``near`` its start, as ``(lateral, forward)`` (m);
    zeros where nothing is visible. Written here because the batch of clipped polylines must stay one tensor program (no
    geometry library clips thousands of polylines per step on the device).
    """
    B = fwd.shape[0]
    eps = 1e-9
    a_f, a_l = fwd[:, :-1], lat[:, :-1]
    d_f, d_l = fwd[:, 1:] - a_f, lat[:, 1:] - a_l
    t0 = torch.zeros_like(a_f)
    t1 = torch.ones_like(a_f)
    ok = (d_f.abs() + d_l.abs()) > eps  # zero-length (padding) segments are never visible
    # Liang–Barsky: for each boundary n·(a + t d) <= c, i.e. p·t <= q with p = n·d, q = c − n·a
    for n_f, n_l, c in halfplanes:
        p = n_f * d_f + n_l * d_l
        q = c - (n_f * a_f + n_l * a_l)
        parallel = p.abs() < eps
        ok = ok & ~(parallel & (q < 0))
        t = q / torch.where(parallel, torch.ones_like(p), p)
        t0 = torch.where(~parallel & (p < 0), torch.maximum(t0, t), t0)
        t1 = torch.where(~parallel & (p > 0), torch.minimum(t1, t), t1)
    vis = ok & (t1 > t0 + 1e-6)  # [B, K]
    K = vis.shape[1]
    idx = torch.arange(K, device=fwd.device).expand(B, K)
    visible = vis.any(-1)
    # start of the connected piece ending at each segment: walk back over segments joined in view
    joined = torch.zeros_like(vis)
    joined[:, 1:] = vis[:, 1:] & vis[:, :-1] & (t0[:, 1:] <= 1e-6) & (t1[:, :-1] >= 1 - 1e-6)
    start = torch.zeros_like(idx)
    for k in range(1, K):
        start[:, k] = torch.where(joined[:, k], start[:, k - 1], idx[:, k])
    if choose == "last":
        k_far = torch.where(vis, idx, torch.full_like(idx, -1)).max(-1).values.clamp_min(0)
    elif choose == "longest":  # the running visible length of each piece peaks at its last segment
        run = torch.where(vis, (t1 - t0) * torch.sqrt(d_f * d_f + d_l * d_l), torch.zeros_like(t0))
        piece = [run[:, 0]]
        for k in range(1, K):
            piece.append(run[:, k] + torch.where(joined[:, k], piece[-1], torch.zeros_like(piece[-1])))
        k_far = torch.stack(piece, -1).argmax(-1)
    else:
        raise ValueError(f"choose must be 'last' or 'longest', got {choose!r}")
    k_near = start.gather(1, k_far[:, None]).squeeze(1)

    def point(k, t):
        kk = k[:, None]
        tt = t.gather(1, kk).squeeze(1)
        return torch.stack((a_l.gather(1, kk).squeeze(1) + tt * d_l.gather(1, kk).squeeze(1),
                            a_f.gather(1, kk).squeeze(1) + tt * d_f.gather(1, kk).squeeze(1)), -1)

    far = point(k_far, t1)
    near = point(k_near, t0)
    zero = torch.zeros_like(far)
    return visible, torch.where(visible[:, None], far, zero), torch.where(visible[:, None], near, zero)


@register_task(
    "pipeline", own_model="auv_3dof", options=("track",), env_options=lambda cfg: {"track": config_names(cfg.track, "analysis")},
    export_refusal="pipeline policies fly the paper's AUV, not a BlueROV2 on ArduSub")
class PipelineEnv(TaskEnv):
    """Batched pipeline following (full description in the module docstring).

    Args:
        batch_size: vehicles stepped together.
        device: torch device.
        track: a name in :data:`TRACKS` or a list of names (cycled over the batch).
        max_steps: decisions per episode (paper: 20).
        lost_penalty: ``h``, the reward per decision while the pipe is lost (paper: about −100).
        rho: vehicle option (:class:`~torchsub.envs.vehicles.auv_3dof.PaperAUV3DOF`).
        radius: waypoint circle radius (m); a list gives one per vehicle (cycled over the batch).
        camera_lateral: half-width of the camera rectangle (m); a list gives one per vehicle.
        search: the safety behaviour while lost, ``rotate`` or ``last_seen`` (module docstring); a list gives one per vehicle.
        inner_steps: PD/RK4 steps per 1 s decision (10: 0.1 s each).
        search_rate: yaw rate of the circular search (rad/s).
        start_noise: scale of the random start (1: as stated; 0: exactly on the pipe at 0.3 m/s).
        perception, water, altitude: rendered camera and detector in the loop (module docstring).
        dtype, seed: as :class:`~torchsub.envs.tasks.waypoint.WaypointEnv`.
    """

    compilable = False  # the camera view loops over vehicles on the host

    def __init__(self, batch_size: Sequence[int] = (1,), device=None, *, track: str | Sequence[str] = "analysis",
                 max_steps: int = 20, lost_penalty: float = -100.0, rho: float = 1.025,
                 radius: float | Sequence[float] = 2.5, camera_lateral: float | Sequence[float] = 1.0,
                 search: str | Sequence[str] = "rotate", inner_steps: int = 10, search_rate: float = 0.3, start_noise: float = 1.0,
                 perception: bool = False, water: str = "clear", altitude: float = 2.0,
                 dtype: torch.dtype = torch.float32, seed: int | None = None):
        check_range("max_steps", max_steps, 1, 100_000, integer=True)
        check_range("lost_penalty", lost_penalty, -1e6, 0.0)
        check_range("inner_steps", inner_steps, 1, 1000, integer=True)
        check_range("search_rate", search_rate, 0.0, 5.0)
        check_range("start_noise", start_noise, 0.0, 10.0)
        radii = _per_vehicle("radius", radius, lambda v: check_range("radius", v, 0.1, 100.0))
        lateral = _per_vehicle("camera_lateral", camera_lateral, lambda v: check_range("camera_lateral", v, 0.1, 20.0))
        searches = _per_vehicle("search", search, lambda v: check_choice("search", v, SEARCHES))
        super().__init__(PaperAUV3DOF(rho=rho, dt=1.0 / inner_steps, radius=float(radii[0])), batch_size, device, dtype=dtype)
        batch_size = self.batch_size
        B = batch_size[0]
        self.radius = torch.tensor([float(radii[i % len(radii)]) for i in range(B)], device=self.device, dtype=dtype)
        self.camera_lateral = torch.tensor([float(lateral[i % len(lateral)]) for i in range(B)], device=self.device, dtype=dtype)
        self.search_last_seen = torch.tensor([searches[i % len(searches)] == "last_seen" for i in range(B)], device=self.device)
        self.track_names = [track] if isinstance(track, str) else list(track)
        if not self.track_names:
            raise ValueError("track must be a name or a non-empty list of names")
        self.tracks = _stack_tracks(self.track_names, batch_size[0], self.device, dtype)
        self.random_rows = torch.tensor([self.track_names[i % len(self.track_names)] == "random" for i in range(batch_size[0])],
                                        device=self.device)
        self.track_end = self.tracks[:, -1].clone()
        self.max_steps, self.lost_penalty = int(max_steps), float(lost_penalty)
        self.inner_steps, self.search_rate, self.start_noise = int(inner_steps), float(search_rate), float(start_noise)
        self.perception = bool(perception)
        if self.perception and any(float(v) != 1.0 for v in lateral):
            raise ValueError("camera_lateral sets the geometric camera rectangle; with perception=True the rendered camera's own "
                             "view is used (perception.camera.PinholeCamera), so leave camera_lateral at its default")
        if self.perception:
            from torchsub.perception.camera import PinholeCamera
            from torchsub.perception.render import WATER

            if water not in WATER:
                raise ValueError(f"unknown water type {water!r}; known: {sorted(WATER)}")
            try:
                altitude = float(altitude)
            except (TypeError, ValueError):
                raise ValueError(f"altitude must be a number of metres, got {altitude!r}") from None
            if not (math.isfinite(altitude) and 0.3 <= altitude <= 20):
                raise ValueError(f"altitude must be in [0.3, 20] m, got {altitude!r}")
            self.water, self.altitude, self.camera = water, float(altitude), PinholeCamera()
        self._m_inv = torch.linalg.inv(self.model.mass_matrix(self.params["rho"]))
        self._ready(seed)

    observation_names = ("x1", "y1", "x2", "u")
    observation_dim = 4
    action_dim = 1
    _reads = ("lost",)

    def _carry_specs(self) -> dict:
        u = self._unbounded
        return dict(a_prev=u(1), last_side=u(1), last_seen=u(2), seen=self._flag(), lost_steps=u(1, dtype=torch.int64))

    def _output_specs(self) -> dict:
        u = self._unbounded
        return dict(lost=self._flag(), supervisor_action=u(1), e_dist=u(1), e_angle=u(1))

    def _check_action(self, action):
        if tuple(action.shape) != (*self.batch_size, 1):
            raise ValueError(f"pipeline: action has shape {tuple(action.shape)}, expected {(*self.batch_size, 1)} (waypoint angle / 90°)")

    def _seed_host_streams(self, seed: int) -> None:
        if getattr(self, "perception", False):  # the renderer's noise stream follows the env seed
            import numpy as np

            self._np_rng = np.random.default_rng(seed)

    def rng_state(self) -> dict:
        state = super().rng_state()
        if self.perception:
            state["render"] = self._np_rng.bit_generator.state
        return state

    def set_rng_state(self, state: dict) -> None:
        super().set_rng_state(state)
        if self.perception and "render" in state:
            self._np_rng.bit_generator.state = state["render"]

    # ------------------------------------------------------------------ view
    def _per_vehicle_endpoints(self, state: torch.Tensor, endpoints):
        """``(visible [B], far [B, 2], near [B, 2])`` as (lateral, forward) from ``endpoints(pose, track)``.

        ``endpoints`` returns ``(near, far)`` body-frame (forward, starboard) pairs, or None when nothing is seen.
        """
        B = state.shape[0]
        far = torch.zeros(B, 2, dtype=state.dtype, device=state.device)
        near = torch.zeros_like(far)
        visible = torch.zeros(B, dtype=torch.bool, device=state.device)
        poses = state[:, 0:3].detach().cpu().tolist()
        tracks = self.tracks.detach().cpu().numpy()
        for i in range(B):
            ends = endpoints(poses[i], tracks[i])
            if ends is not None:
                visible[i] = True
                near[i] = torch.tensor((ends[0][1], ends[0][0]), dtype=state.dtype)
                far[i] = torch.tensor((ends[1][1], ends[1][0]), dtype=state.dtype)
        return visible, far, near

    def _detected_endpoints(self, state: torch.Tensor):
        """From rendered frames through the detector (module docstring)."""
        from torchsub.perception.pipeline import detect
        from torchsub.perception.render import render

        def endpoints(pose, track):
            frame = render(pose, self.altitude, track, self.camera, self.water, marine_snow=20, rng=self._np_rng)
            d = detect(frame, self.altitude, self.camera)
            return (d.near_body, d.far_body) if d.found else None

        return self._per_vehicle_endpoints(state, endpoints)

    def _true_camera_endpoints(self, state: torch.Tensor):
        """The true visible centre-line endpoints of the rendered camera (:func:`torchsub.perception.render.visible_endpoints`)."""
        from torchsub.perception.render import visible_endpoints

        return self._per_vehicle_endpoints(
            state, lambda pose, track: visible_endpoints(pose, self.altitude, track, self.camera, step=0.02))

    def view(self, state: torch.Tensor) -> dict:
        """Camera quantities of ``state [B, 6]``: observation, lost, e_dist, e_angle, supervisor angle."""
        half = self.camera_lateral[:, None]
        visible, far, near = camera_view(state[:, 0:3], self.tracks, lateral=(-half, half))
        e_terms, reward_lost = None, None
        if self.perception:  # the reward from the true view of the same camera; what the vehicle sees from the detector
            t_vis, t_far, t_near = self._true_camera_endpoints(state)
            e_terms, reward_lost = self._geometry_terms(t_vis, t_far, t_near), ~t_vis
            visible, far, near = self._detected_endpoints(state)
        x1, y1, x2 = far[:, 0], far[:, 1], near[:, 0]
        obs = torch.stack((x1, y1, x2, state[:, 3]), -1)
        e_dist, e_angle = e_terms if e_terms is not None else self._geometry_terms(visible, far, near)
        # supervisor: towards the visible endpoint furthest from the vehicle
        far_is_further = far.norm(dim=-1) >= near.norm(dim=-1)
        target = torch.where(far_is_further[:, None], far, near)
        sup = torch.atan2(target[:, 0], target[:, 1]).clamp(-math.pi / 2, math.pi / 2)
        # the far endpoint in the world (north, east): where the search ``last_seen`` flies back to
        c, s = torch.cos(state[:, 2]), torch.sin(state[:, 2])
        far_world = state[:, 0:2] + torch.stack((c * y1 - s * x1, s * y1 + c * x1), -1)
        return {"observation": obs, "lost": ~visible, "e_dist": e_dist, "e_angle": e_angle, "supervisor_action": sup,
                "lateral": 0.5 * (x1 + x2), "far_world": far_world,
                "reward_lost": ~visible if reward_lost is None else reward_lost}

    @staticmethod
    def _geometry_terms(visible, far, near):
        """``(e_dist, e_angle)`` of eq. 19 from the endpoints (lateral, forward)."""
        e_dist = 0.5 * (far[:, 0] + near[:, 0])
        e_angle = torch.atan2(far[:, 0] - near[:, 0], (far[:, 1] - near[:, 1]).clamp_min(1e-6))
        return e_dist, e_angle

    def _out(self, state, a_prev, last_side, last_seen, seen, lost_steps, step_count, view):
        lost = view["lost"].unsqueeze(-1)
        last_seen = torch.where(lost, last_seen, view["far_world"])
        seen = seen | ~lost
        obs = torch.where(lost, torch.cat((torch.zeros_like(view["observation"][:, :3]), view["observation"][:, 3:]), -1),
                          view["observation"])
        return {"state": state, "a_prev": a_prev, "last_side": last_side, "last_seen": last_seen, "seen": seen, "lost_steps": lost_steps,
                "step_count": step_count,
                "observation": obs, "lost": lost, "e_dist": view["e_dist"].unsqueeze(-1), "e_angle": view["e_angle"].unsqueeze(-1),
                "supervisor_action": view["supervisor_action"].unsqueeze(-1)}

    # ------------------------------------------------------------ reset/step
    def _on_reset(self, mask):
        if not bool(self.random_rows.any()):
            return
        B = self.batch_size[0]  # new random tracks for the elements being reset
        rows = self.random_rows if mask is None else self.random_rows & mask
        self.tracks = redraw_random(self.tracks, rows, self.rng)
        self.track_end = self.tracks[:, -1].clone()

    def _draw_reset(self) -> dict:
        return {"lateral": self._uniform(-0.3, 0.3), "heading": self._uniform(-math.radians(10), math.radians(10)),
                "surge": self._uniform(0.2, 0.35)}

    def _initial(self, draws, params):
        B, dev, dt = self.batch_size[0], self.device, self.dtype_
        n = self.start_noise
        zero = torch.zeros(B, device=dev, dtype=dt)
        state = torch.stack((zero, n * draws["lateral"], n * draws["heading"], 0.3 + n * (draws["surge"] - 0.3),
                             zero, zero), -1)
        view = self.view(state)
        zeros = torch.zeros(B, 1, device=dev, dtype=dt)
        izeros = torch.zeros(B, 1, device=dev, dtype=torch.int64)
        out = self._out(state, zeros, torch.sign(view["lateral"]).unsqueeze(-1), state[:, 0:2],
                        torch.zeros(B, 1, device=dev, dtype=torch.bool), izeros, izeros.clone(), view)
        del out["step_count"]
        return out

    def _transition(self, carry, action, draws, params, flags):
        a = action.squeeze(-1) * (math.pi / 2)
        state = carry["state"]
        was_lost = carry["lost"].squeeze(-1)
        side = carry["last_side"].squeeze(-1)
        m, p = self.model, params
        # while lost, ``last_seen`` rows fly the PD to the remembered pipe point instead of the action's waypoint
        back = was_lost & self.search_last_seen & carry["seen"].squeeze(-1)
        waypoint = torch.where(back[:, None], carry["last_seen"], m.waypoint(state, a, self.radius))
        rotate = (was_lost & ~back)[:, None]
        for _ in range(self.inner_steps):
            tau = m.pd_force(state, waypoint, p)
            # circular search in place: damp surge/sway, hold a yaw rate towards the last seen side
            kd = p["kd"]
            search = torch.stack((-kd[:, 0] * state[:, 3], -kd[:, 1] * state[:, 4],
                                  kd[:, 2] * (self.search_rate * torch.where(side < 0, -1.0, 1.0) - state[:, 5])), -1)
            tau = torch.where(rotate, search, tau)
            state = m.step(state, tau, p, self._m_inv)
        view = self.view(state)
        lost = view["lost"]
        a_prev = carry["a_prev"].squeeze(-1)
        a_exec = torch.where(was_lost, a_prev, a)  # the action is ignored while lost
        reward = pipeline_reward(state[:, 3], view["e_dist"], view["e_angle"], a_exec, a_prev)
        reward = torch.where(view["reward_lost"], torch.full_like(reward, self.lost_penalty), reward)
        step_count = carry["step_count"]
        lost_steps = carry["lost_steps"] + lost.long().unsqueeze(-1)
        side = torch.where(lost, side, torch.sign(view["lateral"]))
        at_end = (state[:, 0:2] - self.track_end).norm(dim=-1) < 1.0
        terminated = at_end.unsqueeze(-1)
        truncated = (step_count >= self.max_steps) & ~terminated
        success = (terminated | truncated) & (lost_steps == 0)
        out = self._out(state, a_exec.unsqueeze(-1), side.unsqueeze(-1), carry["last_seen"], carry["seen"], lost_steps, step_count,
                        view)
        out.update(reward=reward.unsqueeze(-1), success=success, success_position=success.clone(),
                   terminated=terminated, truncated=truncated)
        return out
