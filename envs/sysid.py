"""System identification by gradient descent through the batched physics (``torchsub fit``).

Data: one or more :class:`Record` s, a vehicle's measured state and its
inputs on a uniform clock of step ``dt`` (``deploy.ardulog`` turns dive logs
into them). The fit is multiple shooting over many short horizons at once:
every window of ``horizon`` steps whose samples are all valid, starting every
``stride`` steps, becomes one batch element. Each starts from the measured
attitude and body rates at its first step and from a start position (NED)
and velocity (body) that are free variables of the fit (6 per segment, first
guessed from the first measured position and the first two positions
differenced; with ``start_position=False`` the velocity alone, 3), and is
stepped by the model under the logged inputs.
Anchoring every segment on the log keeps an error from growing over the whole
dive. Freeing the start velocity keeps the fit off the EKF's velocity, which
on ArduSub SITL drifts by up to 0.15 m/s while its position stays within a
few centimetres (docs/ardusub.md, "Dive logs (what `deploy/ardulog.py` and `torchsub fit` rely on)"). Freeing the start position
(it keeps a residual against its measurement) fits each segment's offset
from all of its positions instead of its first alone: on ArduSub SITL the
EKF's horizontal position is quantised and at times held (in two dives, 43 %
of the ``XKF1`` north moves are whole multiples of the GPS's 1e-7° latitude
grid, 1.1 cm, against 10 % at random, and 6 % of its 10 Hz samples repeat the
one before; ``benchmarks/sysid_truth_states.py``), so one sample can be a
step off the path the others give (docs/results/system-identification.md,
"The set-up and the fit": refits with the start position held and freed). All segments step
together, as one batch of the model's physics, and the parameters are one
vector shared by the batch (L-BFGS, float64, autograd through the model's
own RK4).

Loss (stated): ``½ Σ (r/σ)² + ½ Σ (θ/σ_prior)²`` over every segment and step
after the first (and the free start position against the first), with
residuals ``r`` and their scales ``σ``:

* ``bluerov2_6dof``: position NED (σ 0.03 m), body rates ``p q r`` (0.05
  rad/s) and the attitude error, the rotation vector of ``q_meas⁻¹ ⊗
  q_pred`` (0.02 rad); and, where the record has the accelerometer, the
  mean acceleration of the centre of gravity in the body frame over each
  0.5 s block of the segment (:data:`ACCEL_WINDOW_S`; σ 0.05 m/s² per
  axis): the model's ``(v_{k+1} − v_k)/dt + mean(ω × v)`` against the
  accelerometer's mean specific force plus gravity at the measured attitude,
  ``f + g·mean(R(q)ᵀ e₃)``.

  - Why the accelerometer: the position is the EKF's, whose few-centimetre
    errors over a 2 s segment the fit reads as motion
    (docs/results/system-identification.md, "The set-up and the fit"); the accelerometer measures
    ``forces/(m + A)`` directly.
  - Why gravity at the log's attitude: so that an attitude the model predicts
    a degree off (g·1° = 0.17 m/s²) does not count as a wrong acceleration.
  - Why 0.5 s blocks: ArduSub filters the accelerometer (``INS_ACCEL_FILTER``
    20 Hz) and logs it at 25 Hz, behind the motion. Over one 0.1 s step that
    smearing is a tenth of any jump in thrust; over 0.5 s a fiftieth. Measured
    on SITL's dives (short fits, each at the accelerometer lead its loss
    prefers): per-step residuals put the surge added mass 23 % off, 0.5 s
    blocks 9 %. The remaining delay is a lead the caller finds from the data
    (:meth:`torchsub.deploy.ardulog.DiveLog.accel`).
  - Why σ 0.05 m/s²: g·0.3°, the attitude estimate's error, which enters the
    gravity term; the fit's own residual RMS per 0.1 s step is 0.05-0.08.
  - Not modelled: the accelerometer's bias (ArduSub SITL has none,
    ``SIM_ACC*_BIAS`` 0). On a vehicle, subtract the EKF's estimate
    (``XKF2.AX..AZ``), or leave the accelerometer out (``torchsub fit --no-accel``).
* ``bluerov2_4dof``: body velocity ``vx vy vz`` and yaw rate (the report's
  states; σ 0.02 m/s, 0.05 rad/s), horizon 1 by default: its identified
  disturbance is white per step, so the one-step error is its likelihood,
  and its velocities are measured (no free start velocity).

Parameters (``θ``, the fitted vector; everything else is held at the prior
model's value): ``bluerov2_6dof``: added mass (6), linear and quadratic
damping (6 + 6) and ``thrust_scale`` — each ``p = ref · exp(θ)`` with the
bound ``|θ| ≤ ln 10`` (``θ = ln10 · tanh(φ/ln10)``) and the prior
``θ ~ N(0, ln 3)``; ``ref`` is the prior value, or for a prior of zero a
floor (0.5 N·s/m, 0.02 N·m·s/rad). Mass, volume, inertia and the centre of
buoyancy stay fixed: motion alone determines only ``M = m + A`` and the
forces up to one common scale, which the known weight and buoyancy
``(m − ρ∇) g`` fix. ``bluerov2_4dof``: the report's 15 coefficients, linear
``p = prior + scale · θ`` (its damping terms are signed accelerations), and
the disturbance's mean (4, fitted) and covariance (the one-step residuals');
the prior is ``θ ~ N(0, ln 3)`` with a step of ``max(|prior|, floor)`` (floors
0.5 for damping, gains and cross terms, 1 for quadratic damping, 0.05 m/s²
for the mean).

Uncertainty: the Hessian ``H`` of the loss at the optimum in ``θ`` (central
differences of the autograd gradient, the start states held at their
optimum) scaled by the reduced χ² of the fit, ``cov_θ = χ²_ν H⁻¹``, and a leave-one-block-out jackknife over ``blocks``
contiguous stretches of the data (which, unlike ``H``, knows that residuals
of one segment and of overlapping segments are correlated), and, when the
caller gives input variants (``deploy.fit``: each logged output change moved
to a random moment within its sampling interval), the spread of refits on
them: the uncertainty of the inputs' timing, which a 10 Hz log of the motor
outputs leaves at ±0.07 s. A parameter is **pinned** when the largest of
the relative standard deviations is below ``pinned_rel`` (10 %); the report
lists, per parameter, its value, the standard deviations, its most
correlated partner, and pinned or not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from .gnc import quat_conjugate, quat_multiply, quat_rotate_inverse, quat_to_rotvec
from .vehicles.bluerov2_6dof import GRAVITY  # the model's g, as the SITL bridge's specific force uses it
from .vehicles.parameter_file import KEYS

__all__ = ["Record", "FitResult", "fit", "segments", "predict", "measured_acceleration", "model_acceleration", "prediction_errors", "prediction_start", "body_state_6dof", "excitation", "FIT_KEYS", "SIGMAS"]

#: the fitted keys per model (the rest are held at the prior's values, module docstring)
FIT_KEYS = {"bluerov2_6dof": ("added_mass", "linear_damping", "quadratic_damping", "thrust_scale"),
            "bluerov2_4dof": ("lin", "quad", "cross", "gain", "dist_mean")}
#: residual scales (module docstring)
SIGMAS = {"position": 0.03, "velocity": 0.02, "rate": 0.05, "attitude": 0.02, "accel": 0.05}
#: L-BFGS iterations of a fit (on SITL's dives 200 stopped short: the loss fell from 11560 to 11449 at 400 and 11416
#: at 800, every parameter with a non-zero truth within 1.0 point of the 800's at 400; docs/results/system-identification.md,
#: "The set-up and the fit")
ITERS = 400
#: seconds per accelerometer residual: the mean acceleration over 0.5 s blocks of each segment (module docstring)
ACCEL_WINDOW_S = 0.5
_BOUND = math.log(10.0)
_PRIOR_SIGMA = math.log(3.0)
_FLOORS = {"linear_damping": (0.5, 0.5, 0.5, 0.02, 0.02, 0.02), "added_mass": (0.5, 0.5, 0.5, 0.01, 0.01, 0.01),
           "quadratic_damping": (1.0, 1.0, 1.0, 0.02, 0.02, 0.02), "thrust_scale": (0.1,)}
#: the 4-DOF model's linear parameters: the smallest step per key (its coefficients' scale in the report, so a
#: prior of zero, e.g. no cross coupling, still lets the data move it by its natural size)
_LINEAR_FLOORS = {"lin": 0.5, "quad": 1.0, "cross": 0.5, "gain": 0.5, "dist_mean": 0.05}


@dataclass
class Record:
    """Measured states and inputs on a uniform clock.

    ``state [N, state_dim]`` in the model's own layout (``bluerov2_6dof``: position NED, quaternion body->NED,
    body velocity, body rates; ``bluerov2_4dof``: ``x y z θ vx vy vz ω``), ``inputs [N, action_dim]`` in the
    model's action space (thruster outputs for the 6-DOF model in ``action_mode="thrusters"``, pilot axes for the
    4-DOF one), held over each step; ``valid [N]`` bool; ``dt`` s. ``accel [N, 3]`` (optional, 6-DOF model): the
    accelerometer's mean specific force over step ``k`` (body, m/s²; NaN where not measured).
    """

    state: torch.Tensor
    inputs: torch.Tensor
    valid: torch.Tensor
    dt: float
    name: str = ""
    accel: torch.Tensor | None = None


def measured_acceleration(r: Record) -> torch.Tensor:
    """``[N, 3]``: each step's mean acceleration of the CG in the body frame from the accelerometer, ``f + g·mean(R(q)ᵀ
    e₃)`` at the record's attitude (trapezoid over the step's ends; module docstring). NaN where not measured, and
    at the last sample."""
    n = r.state.shape[0]
    out = torch.full((n, 3), math.nan, dtype=r.state.dtype)
    if r.accel is None or n < 2:
        return out
    e3 = torch.tensor([0.0, 0.0, 1.0], dtype=r.state.dtype).expand(n, 3)
    down = quat_rotate_inverse(r.state[:, 3:7], e3)
    out[:-1] = r.accel[:-1] + GRAVITY * 0.5 * (down[:-1] + down[1:])
    return out

def segments(records, horizon: int, stride: int, time_mask=None, accel: bool = False):
    """``(x0 [S, d], u [S, H, m], y [S, H, d], block [S])``: every all-valid window of ``horizon`` steps.

    ``y[:, k]`` is the measured state after ``k + 1`` steps; ``block`` the index of the record each came from
    (``time_mask``, optional per record ``[N]`` bool, further restricts the windows' start and span). With
    ``accel``, a fifth item ``a [S, H, 3]``: step ``k``'s :func:`measured_acceleration` (NaN where none).
    """
    x0s, us, ys, blocks, accs = [], [], [], [], []
    for i, r in enumerate(records):
        ok = r.valid.clone() if time_mask is None else r.valid & time_mask[i]
        n = len(ok)
        if n <= horizon:
            continue
        bad = (~ok).to(torch.int64).cumsum(0)
        starts = torch.arange(0, n - horizon, stride)
        # a window [s, s + horizon] is clean when no invalid sample lies in it
        before = torch.where(starts > 0, bad[(starts - 1).clamp(min=0)], torch.zeros_like(starts))
        clean = starts[(bad[starts + horizon] - before) == 0]
        if len(clean) == 0:
            continue
        idx = clean.unsqueeze(1) + torch.arange(horizon + 1).unsqueeze(0)  # [S, H + 1]
        x0s.append(r.state[clean])
        us.append(r.inputs[idx[:, :-1]])
        ys.append(r.state[idx[:, 1:]])
        blocks.append(torch.full((len(clean),), i))
        if accel:
            accs.append(measured_acceleration(r)[idx[:, :-1]])
    if not x0s:
        raise ValueError(f"no window of {horizon} valid steps in the data")
    out = (torch.cat(x0s), torch.cat(us), torch.cat(ys), torch.cat(blocks))
    return (*out, torch.cat(accs)) if accel else out


class _Param:
    """The fitted vector ``θ`` <-> the model's parameter dict (module docstring)."""

    def __init__(self, model, prior: dict):
        self.model_name = model.name
        self.prior = {k: (list(v) if isinstance(v, (list, tuple)) else [float(v)]) for k, v in prior.items()}
        self.entries = []  # (key, index, ref, kind)
        for key in FIT_KEYS[model.name]:
            values = self.prior[key]
            for j, v in enumerate(values):
                if model.name == "bluerov2_6dof":
                    ref = v if v > 0 else _FLOORS[key][j]
                    self.entries.append((key, j, ref, "log"))
                else:  # the step of θ = 1 (and the prior's σ / ln 3): the prior's size, at least a floor per key
                    self.entries.append((key, j, max(abs(v), _LINEAR_FLOORS[key]), "linear"))
        self.names = [f"{k}[{j}]" if len(self.prior[k]) > 1 else k for k, j, _, _ in self.entries]
        self.is_log = torch.tensor([kind == "log" for *_, kind in self.entries])
        self.scalar = {k for k in self.prior if len(self.prior[k]) == 1 and not isinstance(prior[k], (list, tuple))}

    def __len__(self):
        return len(self.entries)

    def theta(self, phi: torch.Tensor) -> torch.Tensor:
        return torch.where(self.is_log, _BOUND * torch.tanh(phi / _BOUND), phi)

    def dtheta_dphi(self, phi: torch.Tensor) -> torch.Tensor:
        """``∂θ/∂φ`` per entry: the tanh bound's slope for log entries, 1 for linear ones."""
        return torch.where(self.is_log, 1.0 - torch.tanh(phi / _BOUND).square(), torch.ones_like(phi))

    def start(self) -> torch.Tensor:
        """``φ`` of the prior (0 for every entry, except a log entry whose prior is 0: at its floor, also 0)."""
        return torch.zeros(len(self.entries), dtype=torch.float64)

    def values(self, phi: torch.Tensor) -> dict:
        """Parameter dict (tensors, differentiable in ``φ``) of every prior key."""
        th = self.theta(phi)
        out = {k: torch.tensor(v, dtype=torch.float64) for k, v in self.prior.items()}
        cols = {k: list(out[k].unbind(0)) for k in out}
        for i, (key, j, ref, kind) in enumerate(self.entries):
            cols[key][j] = ref * torch.exp(th[i]) if kind == "log" else self.prior[key][j] + ref * th[i]
        return {k: torch.stack(c) for k, c in cols.items()}

    def as_plain(self, phi: torch.Tensor) -> dict:
        vals = self.values(phi.detach())
        return {k: (float(v[0]) if k in self.scalar else [float(x) for x in v]) for k, v in vals.items()}

    def dvalue_dtheta(self, phi: torch.Tensor) -> torch.Tensor:
        """``∂p/∂θ`` per entry (for the standard deviations in parameter units)."""
        th = self.theta(phi.detach())
        return torch.tensor([ref * math.exp(float(th[i])) if kind == "log" else ref
                             for i, (_, _, ref, kind) in enumerate(self.entries)], dtype=torch.float64)


def _params_td(model, vals: dict, batch: int) -> TensorDict:
    """The model's params TensorDict ``[batch]`` with these values (current zero for the 6-DOF model)."""
    if model.name == "bluerov2_6dof":
        scalar = {k for k, (length, _) in KEYS[model.name].items() if length == 0}  # the parameter files' scalars
        d = {k: (v.reshape(()) if k in scalar else v) for k, v in vals.items()}
        d["current"] = torch.zeros(3, dtype=torch.float64)
        return TensorDict({k: v.expand(batch, *v.shape) for k, v in d.items()}, batch_size=[batch])
    cov = vals["dist_cov"].reshape(4, 4)
    d = {k: vals[k] for k in ("lin", "quad", "cross", "gain", "dist_mean")}
    d["dist_chol"] = torch.linalg.cholesky(cov)
    return TensorDict({k: v.expand(batch, *v.shape) for k, v in d.items()}, batch_size=[batch])


def predict(model, vals: dict, x0: torch.Tensor, u: torch.Tensor, with_mean: bool = True) -> torch.Tensor:
    """States ``[S, H, d]`` after each of the ``H`` steps of inputs ``u [S, H, m]`` from ``x0 [S, d]`` (no noise;
    the 4-DOF disturbance's mean is added when ``with_mean``)."""
    params = _params_td(model, vals, x0.shape[0])
    x, out = x0, []
    flags = model.step_flags(params) if model.name == "bluerov2_6dof" else ()
    for k in range(u.shape[1]):
        if model.name == "bluerov2_6dof":
            x = model.advance(x, u[:, k], params, None, flags)
        else:
            x = model.advance(x, u[:, k], params, None, ())
            if with_mean:
                x = torch.cat((x[:, :4], x[:, 4:] + params["dist_mean"] * model.dt), -1)
        out.append(x)
    return torch.stack(out, 1)


def accel_block_steps(dt: float, horizon: int) -> int:
    """Steps per accelerometer block: :data:`ACCEL_WINDOW_S` at step ``dt``, at most the segment's ``horizon``."""
    return max(1, min(int(round(ACCEL_WINDOW_S / dt)), horizon))


def model_acceleration(start: torch.Tensor, pred: torch.Tensor, dt: float) -> torch.Tensor:
    """``[S, H, 3]``: each predicted step's mean acceleration of the CG in the body frame, ``(v_{k+1} − v_k)/dt`` plus
    the trapezoid of ``ω × v`` (6-DOF state layout; ``start [S, 13]``, ``pred [S, H, 13]``)."""
    full = torch.cat((start.unsqueeze(1), pred), 1)
    v, w = full[..., 7:10], full[..., 10:13]
    wxv = torch.linalg.cross(w, v)
    return (v[:, 1:] - v[:, :-1]) / dt + 0.5 * (wxv[:, 1:] + wxv[:, :-1])


def _residuals(model, pred: torch.Tensor, y: torch.Tensor, start=None, acc=None) -> torch.Tensor:
    """Scaled residuals ``[S, H, C]`` (module docstring); ``start``/``acc``: the segments' start states and measured
    accelerations (:func:`segments` with ``accel``), for the 6-DOF accelerometer term (0 where not measured)."""
    if model.name == "bluerov2_6dof":
        dq = quat_multiply(quat_conjugate(y[..., 3:7]), pred[..., 3:7])
        dq = dq * torch.where(dq[..., :1] < 0, -1.0, 1.0)
        r = torch.cat(((pred[..., 0:3] - y[..., 0:3]) / SIGMAS["position"],
                       (pred[..., 10:13] - y[..., 10:13]) / SIGMAS["rate"],
                       quat_to_rotvec(dq) / SIGMAS["attitude"]), -1)
        if acc is None:
            return r
        S, H = acc.shape[:2]
        w = accel_block_steps(model.dt, H)
        n = (H // w) * w
        da = (model_acceleration(start, pred, model.dt) - acc)[:, :n].reshape(S, n // w, w, 3).mean(2)
        ra = torch.where(torch.isfinite(da), da / SIGMAS["accel"], torch.zeros_like(da))
        return torch.cat((r.reshape(S, -1), ra.reshape(S, -1)), -1)
    return torch.cat(((pred[..., 4:7] - y[..., 4:7]) / SIGMAS["velocity"],
                      (pred[..., 7:8] - y[..., 7:8]) / SIGMAS["rate"]), -1)


@dataclass
class FitResult:
    values: dict  # the fitted model's full parameter dict (plain numbers), ready for a parameter file
    report: list  # one row per fitted parameter (module docstring)
    loss: float
    prior_loss: float
    chi2_reduced: float
    segments: int
    horizon: int
    iterations: int
    seconds: float
    cov_theta: list
    names: list
    accelerometer: dict | None = None  # used: its σ, measured steps and the fit's residual RMS per axis (m/s²)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("report", "loss", "prior_loss", "chi2_reduced", "segments", "horizon",
                                              "iterations", "seconds", "names", "accelerometer")}


def _start(x0: torch.Tensor, free: torch.Tensor | None) -> torch.Tensor:
    """The segments' start states ``[S, 13]``: the measured ``x0`` with, when the fit frees them, the start position and
    velocity from ``free [S, 6]`` (NED position, body velocity), or the velocity alone from ``free [S, 3]``."""
    if free is None:
        return x0
    if free.shape[1] == 3:
        return torch.cat((x0[:, :7], free, x0[:, 10:]), -1)
    return torch.cat((free[:, :3], x0[:, 3:7], free[:, 3:6], x0[:, 10:]), -1)


def _objective(model, par: _Param, x0, u, y, n_free: int, acc=None):
    """``f(z) -> (total, data, n)`` with ``z = [φ, s]``: the parameters and every segment's ``n_free`` start
    variables ``s [S, n_free]`` (flattened), which the fit estimates with them: 6, the start position (NED) and body
    velocity, the position with its own residual against the measured one; 3, the velocity alone; 0, none.
    ``acc [S, H, 3]``: the measured accelerations (optional, 6-DOF; ``n`` counts only the measured ones)."""
    P, S = len(par), x0.shape[0]
    n_acc_missing = 0
    if acc is not None:
        w = accel_block_steps(model.dt, acc.shape[1])
        n = (acc.shape[1] // w) * w
        blocks = acc[:, :n].reshape(acc.shape[0], n // w, w, 3)
        n_acc_missing = int((~torch.isfinite(blocks).all(2)).sum())

    def f(z):
        phi = z[:P]
        free = z[P:].reshape(S, n_free) if n_free else None
        start = _start(x0, free)
        r = _residuals(model, predict(model, par.values(phi), start, u), y, start, acc)
        data = 0.5 * r.square().sum()
        n = r.numel() - n_acc_missing
        if n_free == 6:  # the start position against its measurement
            r0 = (free[:, :3] - x0[:, :3]) / SIGMAS["position"]
            data = data + 0.5 * r0.square().sum()
            n += r0.numel()
        prior = 0.5 * (par.theta(phi) / _PRIOR_SIGMA).square().sum()
        return data + prior, data, n
    return f


def _initial_start(x0: torch.Tensor, y: torch.Tensor, dt: float) -> torch.Tensor:
    """Each segment's start guess ``[S, 6]``: the measured start position, and the velocity (body) from its first two
    measured positions, differenced, rotated into the body frame (the fit refines both; the log's EKF velocity is
    not used, docs/ardusub.md, "Dive logs (what `deploy/ardulog.py` and `torchsub fit` rely on)":
    on ArduSub SITL it drifts by up to 0.15 m/s while its position stays
    within centimetres)."""
    v_ned = (y[:, 1, 0:3] - x0[:, 0:3]) / (2 * dt)
    return torch.cat((x0[:, 0:3], quat_rotate_inverse(x0[:, 3:7], v_ned)), -1)


def _lbfgs(f, phi0: torch.Tensor, iters: int) -> tuple[torch.Tensor, int]:
    phi = phi0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([phi], lr=1.0, max_iter=iters, tolerance_grad=1e-9, tolerance_change=1e-12,
                            history_size=20, line_search_fn="strong_wolfe")
    count = [0]

    def closure():
        opt.zero_grad()
        total, _, _ = f(phi)
        total.backward()
        count[0] += 1
        return total

    opt.step(closure)
    return phi.detach(), count[0]


def _hessian(f, phi: torch.Tensor, h: float = 1e-4) -> torch.Tensor:
    def grad(p):
        p = p.clone().requires_grad_(True)
        total, _, _ = f(p)
        (g,) = torch.autograd.grad(total, p)
        return g

    n = len(phi)
    H = torch.zeros(n, n, dtype=torch.float64)
    for i in range(n):
        e = torch.zeros_like(phi)
        e[i] = h
        H[i] = (grad(phi + e) - grad(phi - e)) / (2 * h)
    return 0.5 * (H + H.T)


def fit(model, records, prior: dict | None = None, horizon: int | None = None, stride: int | None = None,
        iters: int = ITERS, blocks: int = 5, pinned_rel: float = 0.10, progress=None,
        input_variants=(), accel: bool = True, start_position: bool = True) -> FitResult:
    """Fit ``model``'s parameters to ``records`` (module docstring); ``prior``: the start and prior values
    (default the model's own, :meth:`parameter_values`).

    ``input_variants``: other input sequences the data allow (per variant, one ``[N, m]`` tensor per record,
    e.g. the logged output changes moved within their sampling interval); each is refitted from the optimum and
    the spread of the results is the input-timing standard deviation, a third one beside the Hessian's and
    the jackknife's (a parameter is pinned only when all are below ``pinned_rel``).

    ``accel``: use the records' accelerometer (6-DOF model, module docstring) where they have one.
    ``start_position``: fit each segment's start position (6-DOF; module docstring); ``False``: start it at its first
    measured sample, as before (for comparison).
    """
    import time

    if model.name not in FIT_KEYS:
        raise ValueError(f"no identification for model {model.name!r}; models: {sorted(FIT_KEYS)}")
    if model.name == "bluerov2_6dof" and model.action_mode != "thrusters":
        raise ValueError("fit the 6-DOF model with action_mode='thrusters' (the logs give motor outputs)")
    t_start = time.monotonic()
    horizon = horizon or (20 if model.name == "bluerov2_6dof" else 1)
    stride = stride or (3 if model.name == "bluerov2_6dof" else 1)
    if not (1 <= horizon <= 500 and 1 <= stride <= 500):
        raise ValueError(f"horizon and stride must be in [1, 500] steps, got {horizon}, {stride}")
    for r in records:
        if abs(r.dt - model.dt) > 1e-9:
            raise ValueError(f"record {r.name!r} has dt {r.dt} s, the model {model.dt} s")
    par = _Param(model, prior or model.parameter_values())
    use_acc = accel and model.name == "bluerov2_6dof" and any(r.accel is not None for r in records)
    x0, u, y, block, *rest = segments(records, horizon, stride, accel=use_acc)
    acc = rest[0] if use_acc else None
    P, S = len(par), x0.shape[0]
    free = (6 if start_position else 3) if model.name == "bluerov2_6dof" and horizon > 1 else 0
    f = _objective(model, par, x0, u, y, free, acc)
    z0 = torch.cat((par.start(), _initial_start(x0, y, model.dt)[:, 6 - free:].reshape(-1) if free
                    else x0.new_zeros(0)))
    z, n_eval = _lbfgs(f, z0, iters)
    phi = z[:P]
    with torch.no_grad():
        total, data, n_res = f(z)
    prior_total = float(total - data)
    chi2 = float(2 * data) / max(n_res - len(z), 1)
    # the Hessian in φ with the segments' start states held at their optimum (a conditional curvature: it
    # understates the spread, which is why the jackknife below is the one `pinned` trusts as well)
    start_opt = _start(x0, z[P:].reshape(S, free) if free else None)
    fp = _objective(model, par, start_opt, u, y, 0, acc)
    H = _hessian(fp, phi)
    cov = chi2 * torch.linalg.pinv(H)
    # jackknife: leave out one of `blocks` contiguous stretches (in segment order = time order per record)
    jack = []
    if blocks >= 2 and S >= 4 * blocks:
        edges = torch.linspace(0, S, blocks + 1).long()
        for b in range(blocks):
            keep = torch.ones(S, dtype=torch.bool)
            keep[edges[b]:edges[b + 1]] = False
            fb = _objective(model, par, x0[keep], u[keep], y[keep], free, None if acc is None else acc[keep])
            zb0 = torch.cat((phi, z[P:].reshape(S, free)[keep].reshape(-1))) if free else phi
            zb, _ = _lbfgs(fb, zb0, max(iters // 2, 20))
            jack.append(par.theta(zb[:P]))
            if progress:
                progress(f"jackknife {b + 1}/{blocks}")
    timing = []
    for k, variant in enumerate(input_variants):
        recs = [Record(r.state, u_alt, r.valid, r.dt, r.name, r.accel) for r, u_alt in zip(records, variant)]
        xv, uv, yv, _, *av = segments(recs, horizon, stride, accel=use_acc)
        fv = _objective(model, par, xv, uv, yv, free, av[0] if use_acc else None)
        zv, _ = _lbfgs(fv, z, max(iters // 3, 20))
        timing.append(par.theta(zv[:P]))
        if progress:
            progress(f"input timing {k + 1}/{len(input_variants)}")
    std_timing = (torch.stack(timing).std(0) if len(timing) >= 2
                  else torch.full((P,), float("nan"), dtype=torch.float64))
    jac = par.dtheta_dphi(phi).clamp_min(1e-12)
    cov_theta = cov * jac.unsqueeze(0) * jac.unsqueeze(1)
    std_theta = cov_theta.diagonal().clamp_min(0).sqrt()
    if jack:
        J = torch.stack(jack)
        std_jack = ((blocks - 1) / blocks * (J - J.mean(0)).square().sum(0)).sqrt()
    else:
        std_jack = torch.full_like(std_theta, float("nan"))
    corr = cov_theta / (std_theta.unsqueeze(0) * std_theta.unsqueeze(1)).clamp_min(1e-30)
    dp = par.dvalue_dtheta(phi)  # θ -> parameter units (for a log entry the value itself: θ's std is relative)
    fitted = par.values(phi.detach())
    vals = par.as_plain(phi)
    report = []
    for i, (key, j, _, _) in enumerate(par.entries):
        value = float(fitted[key][j])
        c = corr[i].clone()
        c[i] = 0.0
        partner = int(c.abs().argmax()) if len(par) > 1 else i
        stds = [float(v[i] * dp[i]) for v in (std_theta, std_jack, std_timing)]  # Hessian, jackknife, timing
        rel = max(sd / max(abs(value), 1e-9) for sd in stds if math.isfinite(sd))
        report.append({"name": par.names[i], "value": value, "prior": par.prior[key][j], "std_hessian": stds[0],
                       "std_jackknife": stds[1] if math.isfinite(stds[1]) else None,  # None: not computed
                       "std_timing": stds[2] if math.isfinite(stds[2]) else None,
                       "rel_std": rel, "most_correlated": par.names[partner], "correlation": round(float(c[partner]), 3),
                       "pinned": bool(rel < pinned_rel)})
    acc_info = None
    if acc is not None:
        with torch.no_grad():
            start = start_opt
            ra = model_acceleration(start, predict(model, par.values(phi), start, u), model.dt) - acc
            seen = torch.isfinite(acc).all(-1)
            rms = ra[seen].square().mean(0).sqrt() if bool(seen.any()) else None
        acc_info = {"sigma_m_s2": SIGMAS["accel"], "block_s": round(accel_block_steps(model.dt, horizon) * model.dt, 3),
                    "steps": int(seen.sum()),
                    "residual_rms_m_s2": None if rms is None else [round(float(v), 4) for v in rms]}
    if model.name == "bluerov2_4dof":  # the disturbance's covariance: of the one-step acceleration residuals
        with torch.no_grad():
            pred = predict(model, par.values(phi), x0, u)
            acc = (y[:, 0, 4:8] - pred[:, 0, 4:8]) / model.dt
        vals["dist_cov"] = [float(v) for v in torch.cov(acc.T).reshape(-1)]
    return FitResult(values=vals, report=report, loss=float(total), prior_loss=prior_total, chi2_reduced=chi2,
                     segments=S, horizon=horizon, iterations=n_eval, seconds=round(time.monotonic() - t_start, 2),
                     cov_theta=cov_theta.tolist(), names=par.names, accelerometer=acc_info)


def prediction_start(model, x0: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The start states of open-loop predictions: as measured, but for the 6-DOF model with the velocity from the
    first measured positions (:func:`_initial_start`), not the log's EKF velocity (module docstring)."""
    if model.name != "bluerov2_6dof":
        return x0
    return torch.cat((x0[:, :7], _initial_start(x0, y, model.dt)[:, 3:], x0[:, 10:]), -1)


def prediction_errors(model, vals: dict, records, horizon: int, stride: int) -> dict:
    """Open-loop prediction over ``horizon`` steps from each valid window's start (:func:`prediction_start`): RMS
    position error (m) and attitude error (deg; the 6-DOF model's rotation angle, the 4-DOF model's heading), over
    all steps and at the end."""
    x0, u, y, _ = segments(records, horizon, stride)
    x0 = prediction_start(model, x0, y)
    with torch.no_grad():
        vt = {k: torch.as_tensor(v, dtype=torch.float64).reshape(-1) for k, v in vals.items()}
        pred = predict(model, vt, x0, u)
    pos = (pred[..., 0:3] - y[..., 0:3]).norm(dim=-1)
    if model.name == "bluerov2_6dof":
        dq = quat_multiply(quat_conjugate(y[..., 3:7]), pred[..., 3:7])
        ang = torch.rad2deg(quat_to_rotvec(dq * torch.where(dq[..., :1] < 0, -1.0, 1.0)).norm(dim=-1))
    else:
        d = pred[..., 3] - y[..., 3]
        ang = torch.rad2deg(torch.atan2(torch.sin(d), torch.cos(d)).abs())
    return {"segments": int(x0.shape[0]), "horizon_s": round(horizon * model.dt, 3),
            "position_rms_m": round(float(pos.square().mean().sqrt()), 4),
            "position_rms_end_m": round(float(pos[:, -1].square().mean().sqrt()), 4),
            "attitude_rms_deg": round(float(ang.square().mean().sqrt()), 3),
            "attitude_rms_end_deg": round(float(ang[:, -1].square().mean().sqrt()), 3)}


def body_state_6dof(pos_ned: torch.Tensor, quat: torch.Tensor, vel_ned: torch.Tensor, gyro: torch.Tensor) -> torch.Tensor:
    """The 6-DOF model's state ``[N, 13]`` from navigation data (velocity rotated into the body frame)."""
    return torch.cat((pos_ned, quat, quat_rotate_inverse(quat, vel_ned), gyro), -1)


#: per model: the degrees of freedom whose excitation is checked, as (name, state column, unit threshold)
_DOFS = {"bluerov2_6dof": (("surge", 7, 0.03), ("sway", 8, 0.03), ("heave", 9, 0.03), ("roll", 10, 0.03),
                           ("pitch", 11, 0.03), ("yaw", 12, 0.03)),
         "bluerov2_4dof": (("surge", 4, 0.03), ("sway", 5, 0.03), ("heave", 6, 0.03), ("yaw", 7, 0.03))}


def excitation(model, records, dead_band: float = 0.07) -> dict:
    """How much the data moved each degree of freedom: RMS body velocity/rate per DOF (m/s, rad/s) over the
    valid samples, and the share of samples with any input outside ``dead_band``.

    Raises ``ValueError`` naming what is missing when the inputs are idle (< 5 % of samples) or no DOF moved
    (every RMS below its threshold, 0.03); ``not_excited`` lists the DOFs that did not move (their parameters
    then stay near the prior, and the report marks them not pinned).
    """
    states = torch.cat([r.state[r.valid] for r in records])
    inputs = torch.cat([r.inputs[r.valid] for r in records])
    if len(states) == 0:
        raise ValueError("no valid samples in the data")
    active = float((inputs.abs() > dead_band).any(-1).double().mean())
    rms = {name: round(float(states[:, col].square().mean().sqrt()), 4) for name, col, _ in _DOFS[model.name]}
    not_excited = [name for name, col, thr in _DOFS[model.name] if rms[name] < thr]
    if active < 0.05:
        raise ValueError(f"too little excitation: the inputs are outside the dead band in only {active:.1%} of the "
                         f"samples (motors idle); fly an excitation plan (`torchsub fit --plan`)")
    if len(not_excited) == len(_DOFS[model.name]):
        raise ValueError(f"too little excitation: no degree of freedom moved (RMS {rms}, each below 0.03 m/s or "
                         f"rad/s); fly an excitation plan (`torchsub fit --plan`)")
    return {"active_input_share": round(active, 4), "rms": rms, "not_excited": not_excited}
