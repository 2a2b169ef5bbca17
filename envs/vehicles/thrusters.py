"""BlueROV2 thruster layout, ArduSub's motor mixing and the T200 thrust curve.

Everything here is batched torch over a leading ``[...]`` shape.

Pilot axes (ArduSub's ``AP_Motors6DOF`` inputs, docs/spec.md §D2 / docs/ardusub.md), each in
``[-1, 1]``: ``forward`` (+ ahead), ``lateral`` (+ starboard), ``throttle``
(bidirectional, + **up**, i.e. ``2·(thr − 0.5)`` of ArduSub's 0..1 throttle),
``yaw`` (+ clockwise seen from above, +ψ in NED), and on the Heavy frame
``roll`` (+ starboard down) and ``pitch`` (+ nose up). These are the
``norm_input()`` values ArduSub's MANUAL mode hands to the motor library; a
MAVLink ``RC_CHANNELS_OVERRIDE`` of 1500 ± 400 µs reaches ±1 (``MANUAL_CONTROL``
±1000 only at joystick gain 1; docs/ardusub.md).

Mixing, as ``AP_Motors6DOF::output_armed_stabilizing`` (ArduSub 4.x; read by
this project from ArduPilot's source, see docs/ardusub.md; checked against
ArduSub SITL's ``SERVO_OUTPUT_RAW`` by tests/test_sitl.py):

* ``vectored`` (6 thrusters): ``out_i = clamp(R_i r + P_i p + Y_i y + T_i t +
  F_i f + L_i l, −1, 1)`` with forward/vertical decoupling: on the four
  horizontal motors whose coupling direction matches the sign of ``f``, ``f``
  is limited to ``±max(0, 1 − k|t|)``, ``k = MOT_FV_CPLNG_K = 1``.
* ``vectored_6dof`` (Heavy, 8 thrusters): roll/pitch/throttle and
  yaw/forward/lateral are two groups; each group's per-motor sums are divided
  by their largest magnitude when that exceeds 1, then added and clamped.

Not modelled: ArduSub's throttle low-pass filter, battery current limiting,
``MOT_n_DIRECTION`` reversal (a wiring detail that cancels in the physics).

Thrust: motor output ``out ∈ [−1, 1]`` (PWM ``1500 + 400·out`` µs) -> force
along the thruster's axis. Default curve: von Benzon et al. 2022 (JMSE,
Table A1) ``F(V) = −140.3V⁹ + 389.9V⁷ − 404.1V⁵ + 176.0V³ + 8.9V`` N
(≈ 30.4 N at |V| = 1), with the T200 dead band 1472–1528 µs at 16 V (Blue
Robotics test data, docs/spec.md §D1) i.e. ``|out| < 0.07`` gives no thrust, and
saturation at ``|out| = 1``. Alternative: ArduSub's own SITL sub,
``F = 51.48·out·|out|`` N with dead band 1475–1525 µs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, ClassVar

import torch

__all__ = ["Frame", "FRAMES", "check_positions", "ThrustCurve", "THRUST_CURVES", "mix", "mix_rows", "ROW_AXES", "thrust"]


@dataclass(frozen=True)
class Frame:
    """A thruster frame: ArduSub factor table plus the geometry it implies.

    ``factors[i] = (roll, pitch, yaw, throttle, forward, lateral)`` for motor
    ``i+1`` (ArduSub's ``add_motor_raw_6dof`` order). ``positions[i]`` (m, body
    frame about the centre of gravity) and ``directions[i]`` (unit vector, body
    frame) give the force of a positive motor output. The directions follow
    from the factors: a positive output pushes along ``(F_i, L_i, −T_i)``
    normalised (throttle + is up = −z body), which is what makes ArduSub's table
    produce the intended body force; the real vehicle reaches the same by its
    propeller handedness and ``MOT_n_DIRECTION``.
    """

    name: str
    axes: tuple[str, ...]
    factors: tuple[tuple[float, ...], ...]
    positions: tuple[tuple[float, float, float], ...]
    fv_coupling: tuple[float, ...] | None
    group_normalise: bool
    #: per thruster, where its position comes from (public sources; comments above :data:`FRAMES`)
    sources: tuple[str, ...] = ()

    AXIS_ORDER: ClassVar[tuple[str, ...]] = ("roll", "pitch", "yaw", "throttle", "forward", "lateral")

    @property
    def n_thrusters(self) -> int:
        return len(self.factors)

    def directions(self) -> torch.Tensor:
        f = torch.tensor(self.factors, dtype=torch.float64)
        d = torch.stack((f[:, 4], f[:, 5], -f[:, 3]), -1)
        return d / d.norm(dim=-1, keepdim=True)

    def allocation(self) -> torch.Tensor:
        """``B [6, n]``: generalised force ``τ = B F`` for thruster forces ``F [n]`` (N)."""
        d = self.directions()
        r = torch.tensor(self.positions, dtype=torch.float64)
        return torch.cat((d, torch.linalg.cross(r, d)), -1).T.contiguous()

    def axis_matrix(self) -> torch.Tensor:
        """``A [n_axes, n]``: factor of each action axis (in ``self.axes`` order) per motor."""
        f = torch.tensor(self.factors, dtype=torch.float64)
        return torch.stack([f[:, self.AXIS_ORDER.index(a)] for a in self.axes], 0)


# Geometry (m, body frame about the CG: x forward, y starboard, z down). Sources, and where they disagree:
#
# * Horizontal thrusters (both frames, the same four corner mounts): x, y from von Benzon et al. 2022 (JMSE
#   10(12) 1898, Table A1: (±0.156, ±0.111) m, the 0.1888 m yaw arm 0.707·(0.156 + 0.111) of docs/spec.md §D1).
#   The ROS/Gazebo models put them at (+0.1355 / −0.1475, ±0.100) m (CentraleNantesROV/bluerov2,
#   bluerov2_description/urdf/thrusters.xacro) and (+0.14 / −0.15, ±0.092) m (clydemcqueen/bluerov2_ignition,
#   configs.yaml): within 2 cm. Height: every source puts them below the vertical thrusters (6.4-9 cm); their
#   height relative to the CG is the least certain value: +0.085 m (von Benzon Table A1), +0.011 m
#   (bluerov2_ignition: thrusters at z = 0, centre of mass 0.011 m above them), −0.043 m (CentraleNantes: its CG
#   is computed from a box's volume, not measured). We take +0.011 m, the one source that gives the CG, the CoB
#   and the thrusters of both frames together (docs/spec.md §D1 gives the spread; ``thruster_dz`` of
#   :class:`~torchsub.envs.vehicles.bluerov2_6dof.BlueROV2_6DOF` shifts it, and the published-spread randomisation draws it).
# * Standard frame's two vertical thrusters: at the centre, x = +0.0025 m, y = ±0.1105 m (CentraleNantesROV/bluerov2
#   thrusters.xacro; bluerov2_ignition: (0, ±0.105) m). ArduSub's SUB_FRAME_VECTORED gives them no pitch factor
#   (AP_Motors6DOF.cpp), as this geometry implies. Height −0.079 m (above the CG; bluerov2_ignition): a vertical
#   force has no moment about the CG from its height, so the value does not enter the dynamics.
# * Heavy frame's four vertical thrusters: (±0.12, ±0.218) m (von Benzon Table A1; bluerov2_ignition's Heavy:
#   (±0.118, ±0.215) m), height −0.053 m (above the CG; bluerov2_ignition's Heavy model).
#
# M1 front-right, M2 front-left, M3 rear-right, M4 rear-left, as ArduSub's factor table implies.
_HZ = 0.011
_H = ((0.156, 0.111, _HZ), (0.156, -0.111, _HZ), (-0.156, 0.111, _HZ), (-0.156, -0.111, _HZ))
_HF = ((0, 0, 1, 0, -1, 1), (0, 0, -1, 0, -1, -1), (0, 0, -1, 0, 1, 1), (0, 0, 1, 0, 1, -1))
_SOURCES_H = ("von Benzon et al. 2022 Table A1 (x, y); clydemcqueen/bluerov2_ignition (height below the CG)",) * 4

FRAMES: dict[str, Frame] = {
    # Standard BlueROV2, SUB_FRAME_VECTORED: the verticals at the centre (no pitch arm; rank-5 allocation:
    # pitch is held by the righting moment alone).
    "vectored": Frame(
        name="vectored",
        axes=("forward", "lateral", "throttle", "yaw"),
        factors=_HF + ((1, 0, 0, -1, 0, 0), (-1, 0, 0, -1, 0, 0)),
        positions=_H + ((0.0025, 0.1105, -0.079), (0.0025, -0.1105, -0.079)),
        fv_coupling=(-1, -1, 1, 1, 0, 0),
        group_normalise=False,
        sources=_SOURCES_H + ("CentraleNantesROV/bluerov2 thrusters.xacro (x, y); bluerov2_ignition (height)",) * 2,
    ),
    # BlueROV2 Heavy, SUB_FRAME_VECTORED_6DOF: four verticals at (±0.12, ±0.218) m.
    # M5 front-right, M6 front-left, M7 rear-right, M8 rear-left (factors below).
    "vectored_6dof": Frame(
        name="vectored_6dof",
        axes=("forward", "lateral", "throttle", "yaw", "roll", "pitch"),
        factors=_HF
        + ((1, -1, 0, -1, 0, 0), (-1, -1, 0, -1, 0, 0), (1, 1, 0, -1, 0, 0), (-1, 1, 0, -1, 0, 0)),
        positions=_H + ((0.12, 0.218, -0.053), (0.12, -0.218, -0.053), (-0.12, 0.218, -0.053), (-0.12, -0.218, -0.053)),
        fv_coupling=None,
        group_normalise=True,
        sources=_SOURCES_H + ("von Benzon et al. 2022 Table A1 (x, y); bluerov2_ignition Heavy model (height)",) * 4,
    ),
}


def check_positions(positions, n: int, what: str = "thruster_positions") -> tuple[tuple[float, float, float], ...]:
    """``positions`` as ``n`` finite (x, y, z) triples within 1 m of the CG, else a one-line ``ValueError`` naming it."""
    try:
        rows = tuple(tuple(float(c) for c in row) for row in positions)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} (x, y, z) triples in metres, got {positions!r}") from None
    if len(rows) != n or any(len(r) != 3 for r in rows):
        raise ValueError(f"{what} must be {n} (x, y, z) triples in metres (one per thruster), got {len(rows)} rows")
    for i, r in enumerate(rows):
        if not all(math.isfinite(c) and abs(c) <= 1.0 for c in r):
            raise ValueError(f"{what}[{i}] (thruster {i + 1}) must be finite and within 1 m of the CG, got {r}")
    return rows


def _group_sum(linear: torch.Tensor, rpt: torch.Tensor, dim: int) -> torch.Tensor:
    """The Heavy mixer's two groups, each divided by its largest motor magnitude when that exceeds 1, added, clamped."""
    linear = linear / linear.abs().amax(dim, keepdim=True).clamp_min(1.0)
    rpt = rpt / rpt.abs().amax(dim, keepdim=True).clamp_min(1.0)
    return (linear + rpt).clamp(-1.0, 1.0)


def _fv_excess(fwd: torch.Tensor, thr: torch.Tensor, fv_k: float) -> torch.Tensor:
    """Forward/vertical decoupling: how far ``fwd`` exceeds ±max(0, 1 − k|throttle|) (0 unless it does), signed."""
    limit = (1.0 - fv_k * thr.abs()).clamp_min(0.0)
    return torch.maximum(torch.minimum(fwd, limit), -limit) - fwd


def mix(axes: torch.Tensor, frame: Frame, axis_matrix: torch.Tensor, fv_k: float = 1.0) -> torch.Tensor:
    """ArduSub's mixer: pilot axes ``[..., n_axes]`` -> motor outputs ``[..., n]`` in ``[-1, 1]``.

    ``axis_matrix`` is ``frame.axis_matrix()`` on the right device/dtype (passed in
    so that it is built once, not every step).
    """
    if frame.group_normalise:
        # rows of axis_matrix in frame.axes order: forward, lateral, throttle, yaw, roll, pitch
        linear = axes[..., [0, 1, 3]] @ axis_matrix[[0, 1, 3]]  # yaw, forward, lateral group
        rpt = axes[..., [2, 4, 5]] @ axis_matrix[[2, 4, 5]]  # roll, pitch, throttle group
        return _group_sum(linear, rpt, -1)
    out = axes @ axis_matrix
    if frame.fv_coupling is not None:
        # Forward/vertical decoupling: on the motors whose coupling direction has
        # the sign of `forward`, forward is limited to ±max(0, 1 − k|throttle|).
        fwd = axes[..., 0]
        excess = _fv_excess(fwd, axes[..., 2], fv_k)  # [...]
        coupling = axis_matrix.new_tensor(frame.fv_coupling)
        fwd_row = axis_matrix[0]
        pos_rows = fwd_row * (coupling > 0)  # motors limited when forward > 0
        neg_rows = fwd_row * (coupling < 0)  # motors limited when forward < 0
        rows = torch.where((fwd > 0).unsqueeze(-1), pos_rows, neg_rows)
        out = torch.addcmul(out, excess.unsqueeze(-1), rows)
    return out.clamp(-1.0, 1.0)


#: the axis order of :func:`mix_rows`: the Heavy mixer's two groups as contiguous rows
ROW_AXES = ("forward", "lateral", "yaw", "throttle", "roll", "pitch")


def mix_rows(axes: torch.Tensor, frame: Frame, matrix: torch.Tensor, fv_k: float = 1.0) -> torch.Tensor:
    """:func:`mix` component-first: ``axes [6, ...]`` in :data:`ROW_AXES` order -> motor outputs ``[n, ...]``.

    ``matrix`` is ``[n, 6]``: each motor's factor per axis in :data:`ROW_AXES` order (transposed, so one
    matmul per group gives rows). The same arithmetic as :func:`mix` (tests compare them); this layout is
    what the assisted modes' controller ticks produce, and it saves the transposes of :func:`mix`.
    """
    flat = axes.reshape(6, -1)
    if frame.group_normalise:
        linear = matrix[:, 0:3] @ flat[0:3]  # yaw, forward, lateral group
        rpt = matrix[:, 3:6] @ flat[3:6]  # roll, pitch, throttle group
        return _group_sum(linear, rpt, 0).reshape(-1, *axes.shape[1:])
    out = matrix @ flat
    if frame.fv_coupling is not None:  # as in mix: forward limited on the coupled motors by the throttle
        fwd = flat[0]
        excess = _fv_excess(fwd, flat[3], fv_k)
        coupling = matrix.new_tensor(frame.fv_coupling).unsqueeze(-1)
        fwd_col = matrix[:, 0:1]
        rows = torch.where(fwd > 0, fwd_col * (coupling > 0), fwd_col * (coupling < 0))
        out = torch.addcmul(out, excess, rows)
    return out.clamp(-1.0, 1.0).reshape(-1, *axes.shape[1:])


def _von_benzon_2022(v: torch.Tensor) -> torch.Tensor:
    v2 = v * v  # Horner form of the odd 9th-order polynomial, in place (runs every step)
    p = v2 * -140.3
    for c in (389.9, -404.1, 176.0):
        p.add_(c).mul_(v2)
    return p.add_(8.9).mul_(v)


def _ardusub_sitl(v: torch.Tensor) -> torch.Tensor:
    return 51.48 * v * v.abs()


@dataclass(frozen=True)
class ThrustCurve:
    """Motor output ``[-1, 1]`` -> thrust (N) with a symmetric dead band."""

    name: str
    dead_band: float  # |out| below which there is no thrust (fraction of 400 us)
    force: Callable[[torch.Tensor], torch.Tensor]
    source: str

    def __call__(self, out: torch.Tensor) -> torch.Tensor:
        v = out.clamp(-1.0, 1.0)
        return self.force(v) * (v.abs() >= self.dead_band)


THRUST_CURVES: dict[str, ThrustCurve] = {
    "von_benzon_2022": ThrustCurve(
        "von_benzon_2022", 28.0 / 400.0, _von_benzon_2022,
        "von Benzon et al. 2022 Table A1; T200 dead band 1472-1528 us at 16 V (Blue Robotics)",
    ),
    "ardusub_sitl": ThrustCurve(
        "ardusub_sitl", 25.0 / 400.0, _ardusub_sitl,
        "ArduSub SITL sub model: 51.48 N * out|out|, ESC dead band 1475-1525 us",
    ),
}


def thrust(out: torch.Tensor, curve: str = "von_benzon_2022") -> torch.Tensor:
    """Thrust (N) of motor outputs ``out [..., n]`` for a named curve."""
    try:
        return THRUST_CURVES[curve](out)
    except KeyError:
        raise ValueError(f"unknown thrust curve {curve!r}; known: {sorted(THRUST_CURVES)}") from None
