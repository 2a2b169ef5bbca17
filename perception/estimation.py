"""Navigation filter (filterpy EKF) fusing IMU, depth and USBL, with sensor simulators.

State ``x = [n, e, d, v_n, v_e, v_d, ψ]`` (m NED, m/s NED, rad). Frames:
NED earth frame; body frame forward-starboard-down. Roll and pitch are
taken as level (a BlueROV2 in its stabilised modes; their AHRS is trusted).

* Prediction at the IMU rate (default 50 Hz), driven by the IMU:
  ``v̇ = R(ψ) f_b + g e₃`` (specific force ``f_b`` rotated to NED, gravity
  added back), ``ψ̇ = ω_z``; Jacobian in ψ for the covariance. Process
  noise from the IMU noise figures plus an acceleration random walk.
* Updates (filterpy ``ExtendedKalmanFilter.update``; ``z`` as a column):
  depth (pressure) ``d``; USBL fix ``[n, e, d]`` with σ from the slant
  range; heading ``ψ`` from the autopilot's AHRS/compass (optional).
* Gating: every update computes the innovation ``y`` and ``S = HPHᵀ + R``
  and rejects ``d² = yᵀS⁻¹y`` above χ²(0.99) (6.63 for 1-D, 11.34 for 3-D);
  after ``reset_after`` consecutive USBL rejections the position is
  re-initialised at the fix (the filter, not the fix, was wrong).
* Delayed USBL fixes (acoustic latency): the filter keeps ``history_s`` of
  states, covariances and IMU inputs; a fix stamped at ``t_meas`` is fused at
  that time and the stored IMU inputs are re-applied up to now.

Sensor figures (docs/perception.md): gyro noise density 4 mdps/√Hz, accelerometer
100 µg/√Hz (ICM-20602 class, the Navigator's), Bar30 depth 0.2 mbar ≈ 2 mm
resolution (σ 0.01 m used), USBL σ = √(0.5² + (sin 5.3°·slant)²) m
(Cerulean ROV Locator's expected error with a 0.5 m GNSS term) at 1 Hz,
0.3 s latency, 10 % dropouts and 2 % outliers of 20 m (Water Linked UGPS
field reports), AHRS heading σ 0.05 rad.
filterpy supplies the filter algebra; gating and the delay buffer are
written here because filterpy has neither (docs/perception.md).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

__all__ = ["NavigationEKF", "SensorSpec", "simulate_sensors", "lawnmower", "run_estimator", "CHI2_99"]

G = 9.81
CHI2_99 = {1: 6.635, 2: 9.210, 3: 11.345}  # χ²(0.99) by degrees of freedom


@dataclass(frozen=True)
class SensorSpec:
    """Noise figures of the simulated sensors (module docstring: sources)."""

    imu_hz: float = 50.0
    gyro_density: float = math.radians(0.004)  # rad/s/√Hz (4 mdps/√Hz)
    accel_density: float = 100e-6 * G  # m/s²/√Hz (100 µg/√Hz)
    accel_bias: float = 0.02  # m/s², constant per run, per axis (drawn)
    depth_hz: float = 10.0
    depth_sigma: float = 0.01  # m
    usbl_hz: float = 1.0
    usbl_base_sigma: float = 0.5  # m (GNSS CEP term)
    usbl_angle_deg: float = 5.3  # deg (angular error term)
    usbl_latency: float = 0.3  # s
    usbl_dropout: float = 0.10  # probability a fix is lost
    usbl_outlier: float = 0.02  # probability of a jump
    usbl_outlier_m: float = 20.0  # m
    heading_hz: float = 10.0
    heading_sigma: float = 0.05  # rad
    topside_depth: float = 0.5  # m, the USBL transceiver under the boat at the origin

    def usbl_sigma(self, slant: float) -> float:
        return math.hypot(self.usbl_base_sigma, math.sin(math.radians(self.usbl_angle_deg)) * slant)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class NavigationEKF(ExtendedKalmanFilter):
    """The filter of the module docstring (a filterpy ``ExtendedKalmanFilter`` with our prediction).

    Args:
        spec: sensor noise figures (process and measurement noise come from them).
        x0: initial state ``[7]``; P0: initial covariance ``[7, 7]``.
        accel_walk: acceleration random-walk density (m/s²/√Hz) added to the
            process noise for unmodelled dynamics and the accelerometer bias.
        reset_after: consecutive USBL rejections before re-initialising the position.
        history_s: how far back delayed fixes may be fused (s).
    """

    def __init__(self, spec: SensorSpec = SensorSpec(), x0=None, P0=None, accel_walk: float = 0.05,
                 reset_after: int = 5, history_s: float = 2.0):
        super().__init__(dim_x=7, dim_z=3)
        self.spec = spec
        self.x = np.zeros((7, 1)) if x0 is None else np.asarray(x0, dtype=float).reshape(7, 1)
        self.P = np.diag([25.0, 25.0, 1.0, 0.25, 0.25, 0.25, 0.5]) if P0 is None else np.asarray(P0, dtype=float)
        self.accel_walk = accel_walk
        self.reset_after = reset_after
        self.history: deque = deque(maxlen=max(2, int(history_s * spec.imu_hz) + 2))
        self.t = 0.0
        self.rejected = {"depth": 0, "usbl": 0, "heading": 0}
        self.accepted = {"depth": 0, "usbl": 0, "heading": 0}
        self.consecutive_usbl_rejections = 0
        self.resets = 0

    # ---------------------------------------------------------------- prediction
    def _propagate(self, x, P, f_body, gyro_z, dt):
        psi = float(x[6, 0])
        c, s = math.cos(psi), math.sin(psi)
        fx, fy, fz = f_body
        a = np.array([c * fx - s * fy, s * fx + c * fy, fz + G])  # NED acceleration
        xn = x.copy()
        xn[0:3, 0] += x[3:6, 0] * dt + 0.5 * a * dt * dt
        xn[3:6, 0] += a * dt
        xn[6, 0] = _wrap(psi + gyro_z * dt)
        F = np.eye(7)
        F[0:3, 3:6] = np.eye(3) * dt
        da = np.array([-s * fx - c * fy, c * fx - s * fy, 0.0])  # ∂a/∂ψ
        F[3:6, 6] = da * dt
        F[0:3, 6] = 0.5 * da * dt * dt
        q_a = self.spec.accel_density**2 * self.spec.imu_hz + self.accel_walk**2 / dt  # per-step accel variance
        q_g = self.spec.gyro_density**2 * self.spec.imu_hz
        G_ = np.zeros((7, 4))
        G_[0:3, 0:3] = np.eye(3) * 0.5 * dt * dt
        G_[3:6, 0:3] = np.eye(3) * dt
        G_[6, 3] = dt
        Q = G_ @ np.diag([q_a, q_a, q_a, q_g]) @ G_.T
        return xn, F @ P @ F.T + Q

    def predict_imu(self, t: float, f_body, gyro_z: float) -> None:
        """Propagate to time ``t`` (s) with the IMU sample (specific force ``[3]`` m/s², yaw rate rad/s)."""
        f_body = np.asarray(f_body, dtype=float)
        if not (np.isfinite(f_body).all() and math.isfinite(gyro_z) and math.isfinite(t)):
            return  # a corrupt IMU sample: skip it (the next one carries on); never poison the state
        dt = t - self.t
        if dt <= 0:
            return
        # [t0, x0, P0, f, g, t1, updates]: the updates fused in (t0, t1] are kept so a delayed fix can replay them
        self.history.append([self.t, self.x.copy(), self.P.copy(), f_body, gyro_z, t, []])
        self.x, self.P = self._propagate(self.x, self.P, f_body, gyro_z, dt)
        self.t = t

    # ---------------------------------------------------------------- updates
    def _gated_update(self, kind: str, z, H, R, residual=None, count: bool = True) -> bool:
        z = np.asarray(z, dtype=float).reshape(-1, 1)
        if not (np.isfinite(z).all() and np.isfinite(R).all()):
            if count:
                self.rejected[kind] += 1
            return False
        y = z - H @ self.x
        if residual is not None:
            y = residual(y)
        S = H @ self.P @ H.T + R
        d2 = float((y.T @ np.linalg.solve(S, y)).item())
        if not d2 <= CHI2_99[z.shape[0]]:  # also rejects a NaN distance
            if count:
                self.rejected[kind] += 1
            return False
        self.update(z, HJacobian=lambda x: H, Hx=lambda x: H @ x, R=R,
                    residual=(lambda a, b: residual(a - b)) if residual is not None else np.subtract)
        self.x[6, 0] = _wrap(float(self.x[6, 0]))
        self.P = 0.5 * (self.P + self.P.T)  # keep it symmetric against round-off
        if count:
            self.accepted[kind] += 1
        return True

    def _fuse(self, kind: str, z, H, R, residual=None) -> bool:
        """A measurement taken now: gate, update, and remember it for replays after a delayed fix."""
        ok = self._gated_update(kind, z, H, R, residual)
        if self.history:
            self.history[-1][6].append((self.t, kind, z, H, R, residual))
        return ok

    def update_depth(self, depth: float) -> bool:
        H = np.zeros((1, 7))
        H[0, 2] = 1.0
        return self._fuse("depth", [depth], H, np.array([[self.spec.depth_sigma**2]]))

    def update_heading(self, psi: float) -> bool:
        H = np.zeros((1, 7))
        H[0, 6] = 1.0

        def residual(y):
            return np.array([[_wrap(float(y[0, 0]))]])

        return self._fuse("heading", [psi], H, np.array([[self.spec.heading_sigma**2]]), residual)

    def update_usbl(self, fix, sigma: float, t_meas: float | None = None) -> bool:
        """Fuse a USBL fix ``[n, e, d]`` (m) with σ (m), measured at ``t_meas`` (default now)."""
        if not (isinstance(sigma, (int, float, np.floating)) and math.isfinite(sigma) and sigma > 0):
            self.rejected["usbl"] += 1
            return False
        H = np.zeros((3, 7))
        H[0:3, 0:3] = np.eye(3)
        R = np.eye(3) * sigma**2
        if t_meas is None or t_meas >= self.t - 1e-9:
            ok = self._fuse("usbl", fix, H, R)
        else:
            ok = self._delayed_usbl(fix, H, R, t_meas)
        if ok:
            self.consecutive_usbl_rejections = 0
        else:
            self.consecutive_usbl_rejections += 1
            if self.consecutive_usbl_rejections >= self.reset_after and np.isfinite(np.asarray(fix, dtype=float)).all():
                self.x[0:3, 0] = np.asarray(fix, dtype=float)
                self.P[0:3, :] = 0.0
                self.P[:, 0:3] = 0.0
                self.P[0:3, 0:3] = R
                self.P[3:6, 3:6] += np.eye(3) * 0.25
                self.consecutive_usbl_rejections = 0
                self.resets += 1
                self.history.clear()  # the past is no longer consistent with the re-initialised state
        return ok

    def _replay_record(self, rec, x, P):
        """Propagate ``(x, P)`` through one history record, applying its updates at their times."""
        t0, _, _, f, g, t1, updates = rec
        self.x, self.P = x, P
        t = t0
        for (tu, kind, z, H, R, residual) in sorted(updates, key=lambda u: u[0]):
            if tu > t:
                self.x, self.P = self._propagate(self.x, self.P, f, g, tu - t)
                t = tu
            self._gated_update(kind, z, H, R, residual, count=False)
        if t1 > t:
            self.x, self.P = self._propagate(self.x, self.P, f, g, t1 - t)

    def _delayed_usbl(self, fix, H, R, t_meas) -> bool:
        hist = self.history
        idx = next((i for i, h in enumerate(hist) if h[0] <= t_meas < h[5]), None)
        if idx is None:  # older than the buffer: too late to use
            self.rejected["usbl"] += 1
            return False
        rec = hist[idx]
        now_x, now_P = self.x, self.P
        # the state at t_meas: the record's start, its updates before t_meas, the partial IMU step
        before = [u for u in rec[6] if u[0] <= t_meas]
        self._replay_record([rec[0], rec[1], rec[2], rec[3], rec[4], t_meas, before], rec[1].copy(), rec[2].copy())
        ok = self._gated_update("usbl", fix, H, R)
        if not ok:
            self.x, self.P = now_x, now_P
            return False
        rec[6].append((t_meas, "usbl", np.asarray(fix, dtype=float), H, R, None))
        # replay this record and every later one (IMU inputs and the updates fused since) up to now
        x, P = rec[1].copy(), rec[2].copy()
        for r in list(hist)[idx:]:
            r[1], r[2] = x.copy(), P.copy()
            self._replay_record(r, x, P)
            x, P = self.x, self.P
        return True


# -------------------------------------------------------------------- truth and sensors
def lawnmower(duration: float = 600.0, dt: float = 0.02, speed: float = 0.5, leg: float = 20.0, spacing: float = 5.0,
              depth: float = 5.0) -> dict:
    """A survey manoeuvre: legs of ``leg`` m north/south ``spacing`` m apart, rounded turns, at ``speed`` m/s.

    Returns arrays over time: ``t``, ``pos [T, 3]``, ``vel [T, 3]``, ``acc [T, 3]`` (NED), ``psi``, ``r``.
    Built as a smooth heading profile integrated at ``speed``; depth constant.
    """
    t = np.arange(0.0, duration, dt)
    # heading: straight legs, then 180° turns of radius spacing/2 alternating sides
    straight = leg / speed
    turn = math.pi * (spacing / 2) / speed
    period = 2 * (straight + turn)
    phase = t % period
    r = np.zeros_like(t)
    rate = speed / (spacing / 2)
    r[(phase >= straight) & (phase < straight + turn)] = rate
    r[phase >= 2 * straight + turn] = -rate
    # smooth the rate steps (a real vehicle's yaw rate is continuous)
    k = max(1, int(2.0 / dt))
    kernel = np.ones(k) / k
    r = np.convolve(np.concatenate((np.zeros(k), r)), kernel, mode="same")[k:]
    psi = np.cumsum(r) * dt
    vel = np.stack((speed * np.cos(psi), speed * np.sin(psi), np.zeros_like(t)), -1)
    pos = np.cumsum(vel, 0) * dt + np.array([0.0, 0.0, depth])
    acc = np.gradient(vel, dt, axis=0)
    return {"t": t, "pos": pos, "vel": vel, "acc": acc, "psi": psi, "r": r}


def simulate_sensors(truth: dict, spec: SensorSpec = SensorSpec(), seed: int = 0) -> dict:
    """IMU, depth, heading and USBL measurements of ``truth`` (see :class:`SensorSpec`).

    USBL entries: ``(t_arrival, t_meas, fix [3], sigma, is_outlier)``.
    """
    rng = np.random.default_rng(seed)
    t, pos, acc, psi, r = truth["t"], truth["pos"], truth["acc"], truth["psi"], truth["r"]
    dt = float(t[1] - t[0])
    step = max(1, int(round(1.0 / (spec.imu_hz * dt))))
    bias = rng.normal(0, spec.accel_bias, 3)
    imu = []
    for i in range(0, len(t), step):
        c, s = math.cos(psi[i]), math.sin(psi[i])
        a = acc[i] - np.array([0.0, 0.0, G])  # specific force in NED
        f_body = np.array([c * a[0] + s * a[1], -s * a[0] + c * a[1], a[2]])
        f_body = f_body + bias + rng.normal(0, spec.accel_density * math.sqrt(spec.imu_hz), 3)
        g = r[i] + rng.normal(0, spec.gyro_density * math.sqrt(spec.imu_hz))
        imu.append((t[i], f_body, g))

    def sampled(hz):
        k = max(1, int(round(1.0 / (hz * dt))))
        return range(0, len(t), k)

    depth = [(t[i], pos[i, 2] + rng.normal(0, spec.depth_sigma)) for i in sampled(spec.depth_hz)]
    heading = [(t[i], _wrap(psi[i] + rng.normal(0, spec.heading_sigma))) for i in sampled(spec.heading_hz)]
    usbl = []
    top = np.array([0.0, 0.0, spec.topside_depth])
    for i in sampled(spec.usbl_hz):
        if rng.random() < spec.usbl_dropout:
            continue
        slant = float(np.linalg.norm(pos[i] - top))
        sigma = spec.usbl_sigma(slant)
        fix = pos[i] + rng.normal(0, sigma, 3)
        outlier = rng.random() < spec.usbl_outlier
        if outlier:
            ang = rng.uniform(0, 2 * math.pi)
            fix = fix + spec.usbl_outlier_m * np.array([math.cos(ang), math.sin(ang), 0.0])
        usbl.append((t[i] + spec.usbl_latency, t[i], fix, sigma, outlier))
    return {"imu": imu, "depth": depth, "heading": heading, "usbl": usbl, "bias": bias}


def run_estimator(truth: dict, sensors: dict, spec: SensorSpec = SensorSpec(), use_heading: bool = True,
                  delayed: bool = True) -> dict:
    """Run :class:`NavigationEKF` over simulated sensors; return the estimate track and the statistics."""
    x0 = np.concatenate((truth["pos"][0] + np.array([2.0, -2.0, 0.0]), truth["vel"][0], [truth["psi"][0] + 0.1]))
    ekf = NavigationEKF(spec, x0=x0)
    ekf.t = float(truth["t"][0])
    events = [(ti, 0, ("imu", f, g)) for ti, f, g in sensors["imu"]]
    events += [(ti, 1, ("depth", d)) for ti, d in sensors["depth"]]
    if use_heading:
        events += [(ti, 1, ("heading", h)) for ti, h in sensors["heading"]]
    events += [(ta, 2, ("usbl", fix, sig, tm, out)) for ta, tm, fix, sig, out in sensors["usbl"]]
    events.sort(key=lambda e: (e[0], e[1]))
    t_truth = truth["t"]
    est_t, est_pos, est_psi, min_eig = [], [], [], math.inf
    outliers_rejected = outliers = 0
    for ti, _, ev in events:
        if ev[0] == "imu":
            ekf.predict_imu(ti, ev[1], ev[2])
            est_t.append(ti)
            est_pos.append(ekf.x[0:3, 0].copy())
            est_psi.append(float(ekf.x[6, 0]))
            min_eig = min(min_eig, float(np.linalg.eigvalsh(ekf.P).min()))
        elif ev[0] == "depth":
            ekf.update_depth(ev[1])
        elif ev[0] == "heading":
            ekf.update_heading(ev[1])
        else:
            _, fix, sig, tm, out = ev
            ok = ekf.update_usbl(fix, sig, t_meas=tm if delayed else None)
            outliers += int(out)
            outliers_rejected += int(out and not ok)
    est_t = np.array(est_t)
    est_pos = np.array(est_pos)
    idx = np.clip(np.searchsorted(t_truth, est_t), 0, len(t_truth) - 1)
    err = est_pos - truth["pos"][idx]
    horiz = np.linalg.norm(err[:, :2], axis=1)
    fixes = np.array([u[2] for u in sensors["usbl"]])
    fix_idx = np.clip(np.searchsorted(t_truth, [u[1] for u in sensors["usbl"]]), 0, len(t_truth) - 1)
    usbl_err = np.linalg.norm((fixes - truth["pos"][fix_idx])[:, :2], axis=1)
    settle = est_t > est_t[0] + 30.0  # after the initial 2.8 m offset has been absorbed
    return {
        "estimate_rmse_m": float(np.sqrt(np.mean(horiz[settle] ** 2))),
        "estimate_max_error_m": float(horiz[settle].max()),
        "usbl_rmse_m": float(np.sqrt(np.mean(usbl_err**2))),
        "usbl_rmse_without_outliers_m": float(np.sqrt(np.mean(usbl_err[~np.array([u[4] for u in sensors["usbl"]])] ** 2))),
        "outliers": outliers, "outliers_rejected": outliers_rejected,
        "usbl_fixes": len(sensors["usbl"]), "usbl_accepted": ekf.accepted["usbl"], "usbl_rejected": ekf.rejected["usbl"],
        "resets": ekf.resets, "min_covariance_eigenvalue": min_eig,
        "heading_rmse_rad": float(np.sqrt(np.mean(np.array([_wrap(a - b) for a, b in zip(est_psi, truth["psi"][idx])]) ** 2))),
        "duration_s": float(est_t[-1] - est_t[0]),
        "track": {"t": est_t, "pos": est_pos},
    }

