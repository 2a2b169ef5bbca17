"""The report's identified 4-DOF BlueROV2 model (docs/spec.md §B1), batched.

Source: the BlueROV2 hydrobatics report (Team Offset, docs/spec.md §B) and its
public repository (https://github.com/Offset-official/bluerov_hydrobatics,
``bluerov2_gym/envs/core/dynamics.py``), restated in docs/spec.md §B1.
The coefficients come from a system identification shared with the report's
authors; they are per-unit-mass accelerations, so the model has no mass.

State ``[..., 8]``: ``[x, y, z, θ, vx, vy, vz, ω]``

* ``x, y, z`` (m): position in the report's world frame. The report never
  says whether z is up or down; a positive heave command drives z positive
  (``b_vz > 0``). World bounds are ±15 m in x, y and ±10 m in z.
* ``θ`` (rad): heading, *not* wrapped (the report integrates it freely).
* ``vx, vy, vz`` (m/s): surge, sway, heave velocity in the body frame.
* ``ω`` (rad/s): yaw rate.

Action ``[..., 4]``: ``w = [w_x, w_y, w_z, w_ω]`` = surge, sway, heave, yaw,
each in ``[-1, 1]`` (normalised PWM 1000–2000 µs). The report lists its
channels as surge, yaw, heave, sway; the dynamics use this order.

Integration: explicit Euler at ``dt = 0.1 s``, every right-hand side taken at
the old state (exactly as the repository's ``Dynamics.step``)::

    x += (vx cosθ − vy sinθ) dt        y += (vx sinθ + vy cosθ) dt
    z += vz dt                         θ += ω dt
    vx += (a_vx vx + a_vx2 vx|vx| + a_vyw vy ω + b_vx w_x + d_x) dt
    vy += (a_vy vy + a_vy2 vy|vy| + a_vwx vx ω + b_vy w_y + d_y) dt
    vz += (a_vz vz + a_vz2 vz|vz|              + b_vz w_z + d_z) dt
    ω  += (a_vw ω  + a_vw2 ω|ω|   + a_vxy vx vy + b_vw w_ω + d_ω) dt

``d ~ N(mean, cov)`` is drawn every step (the repository's
``scipy.stats.multivariate_normal(...).rvs()``); here as ``mean + L z`` with
``L`` the Cholesky factor of ``cov`` and ``z`` standard normal from the task
env's generator. With ``disturbance=False`` d = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Sequence

import torch
from tensordict import TensorDict

from .base import VehicleModel, stack_last
from .parameter_file import ParameterFileError, is_parameter_file, load_parameter_file

__all__ = ["BlueROV2_4DOF", "REPORT_COEFFICIENTS", "DISTURBANCE_MEAN", "DISTURBANCE_COV"]

#: Identified coefficients, docs/spec.md §B1 (report repository, ``Dynamics.params``).
#: Units: ``a_v*`` 1/s, ``a_v*2`` 1/m (1/rad for ω), cross terms 1/rad (vy ω, vx ω) and
#: 1/m (vx vy), ``b_v*`` m/s² (rad/s² for yaw) per unit command.
REPORT_COEFFICIENTS: dict[str, float] = {
    "a_vx": -0.5265, "a_vy": -0.5357, "a_vz": -1.0653, "a_vw": -4.2579,
    "a_vx2": -1.1984, "a_vy2": -5.1626, "a_vz2": -1.7579e-5, "a_vw2": -2.4791e-8,
    "a_vyw": -0.5350, "a_vwx": -1.2633, "a_vxy": -0.9808,
    "b_vx": 1.2810, "b_vy": 0.9512, "b_vz": 0.7820, "b_vw": 2.6822,
}
#: Disturbance mean (m/s², m/s², m/s², rad/s²), docs/spec.md §B1.
DISTURBANCE_MEAN = (-0.01461447, -0.02102184, -0.00115958, 0.05391866)
#: Disturbance covariance, docs/spec.md §B1.
DISTURBANCE_COV = (
    (2.89596342e-2, 5.90296868e-3, -4.22672521e-5, -6.38837738e-3),
    (5.90296868e-3, 2.05937494e-2, 8.59805304e-5, 2.92258483e-3),
    (-4.22672521e-5, 8.59805304e-5, 2.44296056e-3, 1.64117342e-3),
    (-6.38837738e-3, 2.92258483e-3, 1.64117342e-3, 3.71338116e-1),
)


@dataclass(frozen=True)
class BlueROV2_4DOF(VehicleModel):
    """The report's 4-DOF model (module docstring gives equations and sources).

    Args:
        disturbance: draw the identified multivariate-normal disturbance every
            step (True, the report's setting) or not.
        dt: Euler step and control period (s); the report's 0.1 s. The
            coefficients were identified at this step, so change it only to
            study the integrator.
        parameters: ``"report"`` (the identified coefficients above) or the path of a parameter file
            (:mod:`torchsub.envs.vehicles.parameter_file`, keys ``lin quad cross gain dist_mean dist_cov``).
    """

    disturbance: bool = True
    dt: float = 0.1
    parameters: str = "report"
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    name: ClassVar[str] = "bluerov2_4dof"
    state_dim: ClassVar[int] = 8
    action_names: ClassVar[tuple[str, ...]] = ("surge", "sway", "heave", "yaw")
    motion_feature_names: ClassVar[tuple[str, ...]] = ("vx", "vy", "vz", "omega")
    vertical: ClassVar[str] = "z along positive heave command (report's frame)"
    heave_sign: ClassVar[float] = 1.0

    def __post_init__(self):
        if not (math.isfinite(self.dt) and 0.0 < self.dt <= 1.0):
            raise ValueError(f"bluerov2_4dof: dt must be in (0, 1] s, got {self.dt!r}")
        if is_parameter_file(self.parameters):
            try:
                self._cache["values"] = load_parameter_file(self.parameters, self.name)
            except ParameterFileError as exc:
                raise ValueError(f"bluerov2_4dof: {exc}") from None
        elif self.parameters != "report":
            raise ValueError(f"bluerov2_4dof: unknown parameters {self.parameters!r}; known: ['report'] "
                             f"or the path of a parameter file (.json, written by `torchsub fit`)")

    @property
    def noise_dim(self) -> int:  # type: ignore[override]
        return 4 if self.disturbance else 0

    def parameter_values(self) -> dict:
        """The coefficients of ``parameters`` (the report's or a file's) as plain lists, keys as the params."""
        if "values" in self._cache:
            return dict(self._cache["values"])
        c = REPORT_COEFFICIENTS
        return {
            # [vx, vy, vz, ω] linear damping (1/s)
            "lin": [c["a_vx"], c["a_vy"], c["a_vz"], c["a_vw"]],
            # [vx, vy, vz, ω] quadratic damping
            "quad": [c["a_vx2"], c["a_vy2"], c["a_vz2"], c["a_vw2"]],
            # cross couplings [a_vyw (vy ω → vx), a_vwx (vx ω → vy), a_vxy (vx vy → ω)]
            "cross": [c["a_vyw"], c["a_vwx"], c["a_vxy"]],
            # control effectiveness [b_vx, b_vy, b_vz, b_vw]
            "gain": [c["b_vx"], c["b_vy"], c["b_vz"], c["b_vw"]],
            "dist_mean": list(DISTURBANCE_MEAN),
            "dist_cov": [x for row in DISTURBANCE_COV for x in row],
        }

    def default_params(self, batch_shape: Sequence[int], device=None, dtype=torch.float32) -> TensorDict:
        p = self.parameter_values()
        batch_shape = tuple(batch_shape)

        def vec(*values):
            return torch.tensor(values, device=device, dtype=dtype).expand(*batch_shape, len(values)).clone()

        cov = torch.tensor(p["dist_cov"], dtype=torch.float64).reshape(4, 4)
        chol = torch.linalg.cholesky(cov).to(device=device, dtype=dtype)
        return TensorDict(
            {
                "lin": vec(*p["lin"]),
                "quad": vec(*p["quad"]),
                "cross": vec(*p["cross"]),
                "gain": vec(*p["gain"]),
                "dist_mean": vec(*p["dist_mean"]),
                "dist_chol": chol.expand(*batch_shape, 4, 4).clone(),
            },
            batch_size=batch_shape,
            device=device,
        )

    def initial_state(self, position, yaw, velocity=None):
        vel = (torch.zeros_like(yaw),) * 4 if velocity is None else velocity.unbind(-1)
        return stack_last((*position.unbind(-1), yaw, *vel))

    def position(self, state):
        return state[..., 0:3]

    def yaw(self, state):
        return state[..., 3]

    def motion_features(self, state):
        return state[..., 4:8]

    # The report's frame against NED: x, y and θ are NED north, east and heading
    # (its kinematics are those of a NED heading, and positive sway/yaw commands
    # go starboard/clockwise as ArduSub's do); its z runs along a positive heave
    # command, which this project maps to ArduSub's throttle (+ up), so z is
    # *up*: z = −z_NED, vz = −w. Roll and pitch are not modelled (held level).
    def state_from_navigation(self, position_ned, velocity_ned, euler, body_rates):
        yaw = euler[..., 2]
        c, s = torch.cos(yaw), torch.sin(yaw)
        vn, ve, vd = velocity_ned.unbind(-1)
        body = torch.stack((c * vn + s * ve, -s * vn + c * ve, -vd, body_rates[..., 2]), -1)
        pos = torch.stack((position_ned[..., 0], position_ned[..., 1], -position_ned[..., 2]), -1)
        return torch.cat((pos, yaw.unsqueeze(-1), body), -1)

    def navigation(self, state):
        x, y, z, th, vx, vy, vz, om = state.unbind(-1)
        c, s = torch.cos(th), torch.sin(th)
        zero = torch.zeros_like(x)
        return {
            "position_ned": torch.stack((x, y, -z), -1),
            "velocity_ned": torch.stack((vx * c - vy * s, vx * s + vy * c, -vz), -1),
            "euler": torch.stack((zero, zero, th), -1),
            "body_rates": torch.stack((zero, zero, om), -1),
        }

    def step(self, state, action, params, noise=None):
        if self.disturbance and noise is None:
            raise ValueError("bluerov2_4dof: disturbance=True needs `noise` ([..., 4] standard normal)")
        return self.advance(state, action, params, noise, ())

    def advance(self, state, action, params, noise, flags=()):
        # Whole [..., 4] blocks where the equations allow (few operations: the B = 1 runner and test vehicle
        # pay per operation), single components where they mix, stacked batch-innermost (base.stack_last).
        th, vel = state[..., 3], state[..., 4:8]
        vx, vy, vz, om = vel.unbind(-1)
        c, s = torch.cos(th), torch.sin(th)
        dt = self.dt
        pos = stack_last((state[..., 0] + (vx * c - vy * s) * dt, state[..., 1] + (vx * s + vy * c) * dt,
                          state[..., 2] + vz * dt, th + om * dt))
        cross = params["cross"]
        coupling = stack_last((cross[..., 0] * vy * om, cross[..., 1] * vx * om, torch.zeros_like(vx),
                               cross[..., 2] * vx * vy))
        acc = params["lin"] * vel + params["quad"] * vel * vel.abs() + coupling + params["gain"] * action
        if noise is not None:  # d = mean + L z, L the Cholesky factor of the covariance
            acc = acc + params["dist_mean"] + (params["dist_chol"] * noise.unsqueeze(-2)).sum(-1)
        return torch.cat((pos, vel + acc * dt), -1)
