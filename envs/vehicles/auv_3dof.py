"""The paper's 3-DOF torpedo AUV (docs/spec.md §A1) and its earth-frame PD waypoint controller, batched.

Equations (docs/spec.md §A1, the paper's eq. 16)::

    M ν̇ + C(ν) ν + D(ν) ν = τ,     η̇ = R(ψ) ν

* ``ν = [u, v, r]``: surge (m/s), sway (m/s), yaw rate (rad/s), body frame.
* ``η = [x, y, ψ]``: north, east (m) and heading (rad, clockwise from
  north seen from above), earth frame (NED, horizontal plane).
* State ``[..., 6]`` = ``[x, y, ψ, u, v, r]``; force ``τ [..., 3]`` =
  surge force (N), sway force (N), yaw moment (N·m).

Matrices exactly as printed, with ``ρ`` a parameter (default ``1.025``, the
printed value, which the paper calls the density of sea water; with ρ in
kg/m³ = 1025 the added-mass terms become physically plausible, about 27 kg
in surge and 41 kg in sway). The printed ``C`` carries its added-mass terms
with the opposite sign to Fossen's form (Fossen: C13 = −(80 + 0.04ρ)v −
0.0135ρr): negligible at ρ = 1.025, not at 1025; implemented as printed.
``D₂₃ = 7.5``, ``D₃₂ = 0.0313`` and ``D₃₃ = 1.90`` as docs/spec.md §A1 reads the
OCR (``d33`` is configurable: ``params["D"]``).

The PD waypoint controller "in an earth-fixed reference frame" (docs/spec.md §A1):
the waypoint error ``e = p_wp − [x, y]`` is taken in the earth frame and
rotated into the body frame, the heading error is the wrapped bearing to the
waypoint, ``τ = K_p ⊙ [e_u, e_v, e_ψ] − K_d ⊙ ν`` with
``K_p = [1.5, 0.3, 1]``, ``K_d = [6, 4, 2]`` (as printed; no saturation is
given, none is applied). Waypoints lie on a circle of radius ``R`` around the
vehicle at angle ``a ∈ [−90°, 90°]`` from its heading; ``R = 2.5 m`` by
default (docs/spec.md §A1: 2–3 m fits the paper's speed range, 0.32–0.45 m/s).

Integration: classical RK4 at ``dt = 0.1 s`` (the controller's inner rate,
10 Hz; the RL decision rate is 1 Hz, so 10 inner steps per decision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDict

from ..gnc import ssa

__all__ = ["PaperAUV3DOF", "KP", "KD"]

KP = (1.5, 0.3, 1.0)  # docs/spec.md §A1 (paper): surge, sway, yaw gains
KD = (6.0, 4.0, 2.0)  # docs/spec.md §A1 (paper)
D_LINEAR = ((0.72, 0.0, 0.0), (0.0, 0.8896, 7.5), (0.0, 0.0313, 1.90))  # docs/spec.md §A1


@dataclass(frozen=True)
class PaperAUV3DOF:
    """The paper's AUV (module docstring: equations, frames, sources).

    Args:
        rho: the ρ of the printed matrices (default 1.025, as printed).
        dt: inner integration and control step (s).
        radius: waypoint circle radius (m).
    """

    rho: float = 1.025
    dt: float = 0.1
    radius: float = 2.5

    name = "auv_3dof"
    state_dim = 6
    noise_dim = 0  # deterministic (the paper models no disturbance)

    def step_flags(self, params) -> tuple:
        return ()

    def __post_init__(self):
        for n, v, lo, hi in (("rho", self.rho, 0.0, 2000.0), ("dt", self.dt, 1e-4, 1.0), ("radius", self.radius, 0.1, 100.0)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"auv_3dof: {n} must be in [{lo}, {hi}], got {v!r}")

    # ---------------------------------------------------------------- matrices
    def default_params(self, batch_shape: Sequence[int], device=None, dtype=torch.float32) -> TensorDict:
        batch_shape = tuple(batch_shape)

        def rep(x):
            t = torch.as_tensor(x, device=device, dtype=dtype)
            return t.expand(*batch_shape, *t.shape).clone()

        return TensorDict({"rho": rep(self.rho), "D": rep(D_LINEAR), "kp": rep(KP), "kd": rep(KD)},
                          batch_size=batch_shape, device=device)

    @staticmethod
    def mass_matrix(rho: torch.Tensor) -> torch.Tensor:
        """``M [..., 3, 3]`` as printed (docs/spec.md §A1)."""
        z = torch.zeros_like(rho)
        return torch.stack((
            torch.stack((80 + 0.026 * rho, z, z), -1),
            torch.stack((z, 80 + 0.04 * rho, 0.0135 * rho), -1),
            torch.stack((z, 0.0135 * rho, 10 + 0.0107 * rho), -1),
        ), -2)

    @staticmethod
    def coriolis(nu: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """``C(ν) [..., 3, 3]`` as printed (docs/spec.md §A1; skew-symmetric)."""
        u, v, r = nu.unbind(-1)
        z = torch.zeros_like(u)
        c13 = (0.04 * rho - 80) * v + 0.0135 * rho * r
        c23 = (80 - 0.026 * rho) * u
        return torch.stack((
            torch.stack((z, z, c13), -1),
            torch.stack((z, z, c23), -1),
            torch.stack((-c13, -c23, z), -1),
        ), -2)

    @staticmethod
    def damping(nu: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
        """``D(ν) = D + D_n(ν) [..., 3, 3]`` (docs/spec.md §A1)."""
        u, v, r = nu.abs().unbind(-1)
        us = nu[..., 0]
        z = torch.zeros_like(u)
        dn = torch.stack((
            torch.stack((1.33 * u + 5.87 * us * us, z, z), -1),
            torch.stack((z, 36.5 * v + 0.805 * r, 0.845 * v + 3.45 * r), -1),
            torch.stack((z, 3.96 * v - 0.130 * r, -0.080 * v + 0.75 * r), -1),
        ), -2)
        return D + dn

    # ---------------------------------------------------------------- dynamics
    def derivative(self, state: torch.Tensor, tau: torch.Tensor, params: TensorDict,
                   m_inv: torch.Tensor | None = None) -> torch.Tensor:
        """``ẋ [..., 6]`` for state ``[..., 6]`` and force ``τ [..., 3]``.

        Written out elementwise (the matrix products of :meth:`coriolis` and
        :meth:`damping`, tested equal) because a [B, 3, 3] stack per RK4 stage
        costs ~5x more small ops. ``m_inv``: ``M⁻¹ [..., 3, 3]`` if precomputed.
        """
        rho, D = params["rho"], params["D"]
        if m_inv is None:
            m_inv = torch.linalg.inv(self.mass_matrix(rho))
        psi = state[..., 2]
        u, v, r = state[..., 3], state[..., 4], state[..., 5]
        au, av, ar = u.abs(), v.abs(), r.abs()
        c13 = (0.04 * rho - 80) * v + 0.0135 * rho * r
        c23 = (80 - 0.026 * rho) * u
        f1 = tau[..., 0] - c13 * r - (D[..., 0, 0] + 1.33 * au + 5.87 * u * u) * u
        f2 = tau[..., 1] - c23 * r - (D[..., 1, 1] + 36.5 * av + 0.805 * ar) * v - (D[..., 1, 2] + 0.845 * av + 3.45 * ar) * r
        f3 = (tau[..., 2] + c13 * u + c23 * v - (D[..., 2, 1] + 3.96 * av - 0.130 * ar) * v
              - (D[..., 2, 2] - 0.080 * av + 0.75 * ar) * r)
        nu_dot = (m_inv @ torch.stack((f1, f2, f3), -1).unsqueeze(-1)).squeeze(-1)
        c, s = torch.cos(psi), torch.sin(psi)
        return torch.cat((torch.stack((c * u - s * v, s * u + c * v, r), -1), nu_dot), -1)

    def pd_force(self, state: torch.Tensor, waypoint: torch.Tensor, params: TensorDict) -> torch.Tensor:
        """The earth-frame PD controller's ``τ [..., 3]`` towards ``waypoint [..., 2]`` (north, east, m)."""
        psi = state[..., 2]
        e = waypoint - state[..., 0:2]
        c, s = torch.cos(psi), torch.sin(psi)
        e_body = torch.stack((c * e[..., 0] + s * e[..., 1], -s * e[..., 0] + c * e[..., 1]), -1)
        e_psi = ssa(torch.atan2(e[..., 1], e[..., 0]) - psi)
        err = torch.cat((e_body, e_psi.unsqueeze(-1)), -1)
        return params["kp"] * err - params["kd"] * state[..., 3:6]

    def step(self, state: torch.Tensor, tau: torch.Tensor, params: TensorDict, m_inv: torch.Tensor | None = None) -> torch.Tensor:
        """One RK4 step of ``dt`` under constant ``τ``."""
        if m_inv is None:
            m_inv = torch.linalg.inv(self.mass_matrix(params["rho"]))
        h = self.dt
        f = self.derivative
        k1 = f(state, tau, params, m_inv)
        k2 = f(state + 0.5 * h * k1, tau, params, m_inv)
        k3 = f(state + 0.5 * h * k2, tau, params, m_inv)
        k4 = f(state + h * k3, tau, params, m_inv)
        return state + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

    def waypoint(self, state: torch.Tensor, angle: torch.Tensor, radius: torch.Tensor | None = None) -> torch.Tensor:
        """The waypoint ``[..., 2]`` at ``angle`` (rad, from the heading, + starboard) on the radius-R circle.

        ``radius``: per-vehicle radii ``[...]`` (m) instead of the model's ``radius``.
        """
        bearing = state[..., 2] + angle
        r = self.radius if radius is None else radius.unsqueeze(-1)
        return state[..., 0:2] + r * torch.stack((torch.cos(bearing), torch.sin(bearing)), -1)
