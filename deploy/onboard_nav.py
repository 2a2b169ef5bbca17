"""The perception package's navigation filter on the vehicle: ArduSub's IMU, depth and attitude plus USBL fixes.

:class:`OnboardNavigation` runs :class:`torchsub.perception.estimation.NavigationEKF` (the filterpy EKF the sim's
``estimate=True`` runs) on the vehicle's clock, from what a BlueROV2's companion computer has:

* ``SCALED_IMU`` (the autopilot's first IMU: specific force in mG and body rates in mrad/s, body axes
  forward-starboard-down, stamped ``time_boot_ms``): each sample is rotated by ``ATTITUDE``'s roll and pitch
  into the level heading frame the filter predicts in (it takes roll and pitch from the AHRS), and the
  yaw-rate input is the Euler rate ``ψ̇ = (q sin φ + r cos φ)/cos θ``;
* depth (m, down +) from the depth sensor's ``SCALED_PRESSURE*`` message, as ArduSub computes it:
  ``(p − p_surface)/(ρ g)`` with ``p_surface`` given (``surface_pressure_pa``) or calibrated at the first
  reading from a known start depth ``d₀``: ``p_first − ρ g d₀`` (``start_depth_m``), ρ from ``water_density``;
* heading: ``ATTITUDE.yaw`` (the AHRS/compass), σ from the sensor figures;
* USBL fixes (:mod:`torchsub.deploy.usbl`), fused at their measurement time (the filter's delay buffer replays
  the IMU since then), gated by χ², with the filter's re-initialisation after repeated rejections.

Process noise: the sim's filter's (an acceleration random walk of 0.05 m/s²/√Hz,
``RunnerConfig.accel_walk``). It needs an aligned AHRS: on ArduSub SITL, flown 2 s after boot, before its
EKF had converged, ``ATTITUDE`` was 3.8° of roll and 14° of yaw off the truth, the IMU path leaked
gravity, the fixes were gated out and the filter re-initialised 8 times in 47 s (the 2 s and the 8 in 47 s
measured once, not recorded in the docs); after the EKF's ~45 s alignment the errors are 0.06° and 0.64°
(``torchsub fly --target sitl --navigation filter``; docs/ardusub.md, "SITL with an external physics (`--model JSON`)").

The estimate is in the USBL's frame (its transceiver's origin), the frame a topside positioning system
gives. The filter starts at a fix that the next one confirms (within 3 σ plus 1 m/s of motion: a 20 m jump
is never the start), at rest, heading from the AHRS. A fix stamped more than 1 s ahead of the vehicle's
clock or older than the filter's 2 s history is dropped (counted). :meth:`status` is ``"stale"`` when
no fix has been fused for ``fix_timeout_s`` (acoustic silence) or no IMU sample has come for 0.5 s;
the runner then flies neutral and, after ``nav_hold_after_s``, holds depth (:mod:`torchsub.deploy.runner`). The
vehicle's clock going back by more than 1 s (an autopilot reboot) restarts the filter.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["OnboardNavigation"]

G = 9.80665


class OnboardNavigation:
    """The filter of the module docstring.

    Args:
        spec: sensor figures (:class:`torchsub.perception.estimation.SensorSpec`; the filter's noise).
        fix_timeout_s: no fused fix this long: the estimate is stale (s on the vehicle's clock).
        accel_walk: the filter's acceleration random-walk density (m/s²/√Hz; module docstring).
    """

    def __init__(self, spec=None, fix_timeout_s: float = 5.0, accel_walk: float = 0.05):
        from torchsub.perception.estimation import SensorSpec

        self.spec = spec or SensorSpec()
        if not (math.isfinite(fix_timeout_s) and fix_timeout_s > 0):
            raise ValueError(f"fix_timeout_s must be positive, got {fix_timeout_s!r}")
        self.fix_timeout_s = float(fix_timeout_s)
        if not (math.isfinite(accel_walk) and accel_walk > 0):
            raise ValueError(f"accel_walk must be positive, got {accel_walk!r}")
        self.accel_walk = float(accel_walk)
        self.ekf = None
        self.attitude: tuple[float, float, float] | None = None  # roll, pitch, yaw (rad)
        self.t_imu: float | None = None
        self.t_fix: float | None = None  # vehicle time (s) of the last fused fix's arrival
        self.pending_depth: float | None = None
        self._candidate: tuple[float, list, float] | None = None  # (t_meas, fix, σ) awaiting confirmation
        self.counts = {"imu": 0, "depth": 0, "heading": 0, "usbl": 0, "usbl_fused": 0, "usbl_early": 0,
                       "usbl_untimely": 0, "nonfinite": 0, "restarts": 0}

    # ------------------------------------------------------------------ inputs
    def on_attitude(self, t_s: float, roll: float, pitch: float, yaw: float) -> None:
        if not all(math.isfinite(v) for v in (t_s, roll, pitch, yaw)):
            self.counts["nonfinite"] += 1
            return
        self.attitude = (float(roll), float(pitch), float(yaw))
        if self.ekf is not None and t_s >= self.ekf.t - 0.05:
            self.ekf.update_heading(float(yaw))
            self.counts["heading"] += 1

    def on_imu(self, t_s: float, accel_body, gyro_body) -> None:
        """An IMU sample at ``t_s`` (vehicle s): specific force ``[3]`` (m/s²), body rates ``[3]`` (rad/s), FRD."""
        vals = [t_s, *accel_body, *gyro_body]
        if not all(math.isfinite(v) for v in vals):
            self.counts["nonfinite"] += 1
            return
        self.counts["imu"] += 1
        if self.t_imu is not None and t_s < self.t_imu - 1.0:  # the clock went back: an autopilot reboot
            self.ekf, self.t_fix, self._candidate = None, None, None
            self.counts["restarts"] += 1
        if self.attitude is None:
            self.t_imu = float(t_s)
            return
        phi, theta, _ = self.attitude
        cp, sp, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        fx, fy, fz = accel_body
        # level heading frame = R_y(θ) R_x(φ) · body (the body-to-NED rotation without its yaw)
        f_level = [ct * fx + st * (sp * fy + cp * fz), cp * fy - sp * fz, -st * fx + ct * (sp * fy + cp * fz)]
        q, r = gyro_body[1], gyro_body[2]
        psi_dot = (q * sp + r * cp) / max(ct, 0.05)
        self.t_imu = float(t_s)
        if self.ekf is not None:
            self.ekf.predict_imu(float(t_s), f_level, psi_dot)
            if self.pending_depth is not None:
                self.ekf.update_depth(self.pending_depth)
                self.pending_depth = None

    def on_depth(self, t_s: float, depth: float) -> None:
        if not (math.isfinite(t_s) and math.isfinite(depth)):
            self.counts["nonfinite"] += 1
            return
        self.counts["depth"] += 1
        self.pending_depth = float(depth)  # fused at the next IMU step (the filter's clock)

    def on_usbl(self, t_now: float, t_meas: float, fix, sigma: float) -> bool:
        """A fix measured at ``t_meas`` arriving at ``t_now`` (vehicle s); True when fused."""
        from torchsub.perception.estimation import NavigationEKF

        self.counts["usbl"] += 1
        if not (math.isfinite(t_now) and t_now - 2.0 <= t_meas <= t_now + 1.0):
            self.counts["usbl_untimely"] += 1  # stamped on another clock, or too late for the delay buffer
            return False
        if self.ekf is None:
            if self.attitude is None or self.t_imu is None:
                self.counts["usbl_early"] += 1
                return False
            c = self._candidate
            self._candidate = (float(t_meas), list(fix), float(sigma))
            if c is None or math.dist(c[1], fix) > 3.0 * math.hypot(c[2], sigma) + 1.0 * abs(t_meas - c[0]):
                return False  # the first fix, or one the next does not confirm: wait for a pair that agrees
            x0 = [*fix, 0.0, 0.0, 0.0, self.attitude[2]]
            P0 = np.diag([sigma**2, sigma**2, sigma**2, 0.05, 0.05, 0.05, self.spec.heading_sigma**2])
            self.ekf = NavigationEKF(self.spec, x0=x0, P0=P0, accel_walk=self.accel_walk)
            self.ekf.t = self.t_imu
            self.t_fix = float(t_now)
            self.counts["usbl_fused"] += 1
            return True
        resets = self.ekf.resets
        ok = self.ekf.update_usbl(list(fix), float(sigma), t_meas=float(t_meas))
        if ok or self.ekf.resets > resets:  # fused, or the filter re-initialised its position at this fix
            self.t_fix = float(t_now)
        self.counts["usbl_fused"] += int(ok)
        return ok

    # ------------------------------------------------------------------ output
    def status(self, t_now: float) -> str:
        """``"none"`` (no fix yet), ``"stale"`` (no fused fix for ``fix_timeout_s``) or ``"ok"``."""
        if self.ekf is None:
            return "none"
        if self.t_fix is None or t_now - self.t_fix > self.fix_timeout_s or t_now - self.ekf.t > 0.5:
            return "stale"
        return "ok"

    def estimate(self) -> dict | None:
        """``position_ned``, ``velocity_ned`` (lists of 3), ``yaw``, ``sigma_horizontal_m``; ``None`` before a fix."""
        if self.ekf is None:
            return None
        x, P = self.ekf.x[:, 0], self.ekf.P
        return {"position_ned": x[0:3].tolist(), "velocity_ned": x[3:6].tolist(), "yaw": float(x[6]),
                "sigma_horizontal_m": float(math.sqrt(max(P[0, 0] + P[1, 1], 0.0) / 2))}
