"""A batch of navigation filters that an env can observe instead of the true state.

:class:`FilteredNavigation` keeps one :class:`~torchsub.perception.estimation.NavigationEKF`
per batch element. Every control period it simulates that element's
sensors from the true motion (:class:`~torchsub.perception.estimation.SensorSpec`:
IMU at its rate with the period's mean specific force and yaw rate, depth,
heading, USBL fixes once a second with latency, dropouts and outliers) and
runs the filter, then hands back the estimated navigation solution. Roll,
pitch and the body rates come from the (trusted) AHRS, with gyro noise on
the rates. Used by :class:`torchsub.envs.tasks.waypoint.WaypointEnv` with
``estimate=True``; numpy on the CPU, so meant for evaluation and small
batches (about 0.3 ms per element and decision).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .estimation import G, NavigationEKF, SensorSpec

__all__ = ["FilteredNavigation"]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class FilteredNavigation:
    """``B`` filters (module docstring).

    Args:
        batch: number of elements.
        dt: control period (s); the IMU runs at ``spec.imu_hz`` inside it.
        spec: sensor noise figures.
        seed: seed of the sensor noise.
        start_sigma: σ (m) of the initial position (a surface fix before diving).
    """

    def __init__(self, batch: int, dt: float, spec: SensorSpec = SensorSpec(), seed: int = 0, start_sigma: float = 0.5):
        self.B, self.dt, self.spec, self.start_sigma = batch, dt, spec, start_sigma
        self.rng = np.random.default_rng(seed)
        self.filters: list[NavigationEKF] = [NavigationEKF(spec) for _ in range(batch)]
        self.time = np.zeros(batch)
        self.next_fix = np.zeros(batch)
        self.pending: list[list] = [[] for _ in range(batch)]
        self.bias = self.rng.normal(0, spec.accel_bias, (batch, 3))

    def reset(self, nav: dict, mask: np.ndarray | None = None) -> dict:
        """Restart the filters of ``mask`` (default all) at the true navigation ``nav`` (torch ``[B, 3]`` each)."""
        pos, vel, euler = (nav[k].detach().double().cpu().numpy() for k in ("position_ned", "velocity_ned", "euler"))
        idx = range(self.B) if mask is None else np.flatnonzero(mask)
        for i in idx:
            x0 = np.concatenate((pos[i] + self.rng.normal(0, self.start_sigma, 3) * [1, 1, 0.1], vel[i], [euler[i, 2]]))
            P0 = np.diag([self.start_sigma**2] * 2 + [0.01, 0.01, 0.01, 0.01, 0.01])
            f = NavigationEKF(self.spec, x0=x0, P0=P0)
            self.filters[i] = f
            self.time[i] = 0.0
            self.next_fix[i] = 1.0 / self.spec.usbl_hz
            self.pending[i] = []
        return self.estimate(nav)

    def step(self, nav_old: dict, nav_new: dict) -> dict:
        """Simulate one control period of sensors between two true navigation states and filter; return the estimate."""
        s = self.spec
        v0, v1 = nav_old["velocity_ned"].detach().double().cpu().numpy(), nav_new["velocity_ned"].detach().double().cpu().numpy()
        p1 = nav_new["position_ned"].detach().double().cpu().numpy()
        psi0 = nav_old["euler"][..., 2].detach().double().cpu().numpy()
        psi1 = nav_new["euler"][..., 2].detach().double().cpu().numpy()
        n_imu = max(1, int(round(self.dt * s.imu_hz)))
        h = self.dt / n_imu
        for i, f in enumerate(self.filters):
            a = (v1[i] - v0[i]) / self.dt - np.array([0.0, 0.0, G])  # mean specific force, NED
            rate = _wrap(psi1[i] - psi0[i]) / self.dt
            t0 = self.time[i]
            for k in range(1, n_imu + 1):
                psi = psi0[i] + rate * h * (k - 0.5)
                c, sn = math.cos(psi), math.sin(psi)
                fb = np.array([c * a[0] + sn * a[1], -sn * a[0] + c * a[1], a[2]]) + self.bias[i]
                fb = fb + self.rng.normal(0, s.accel_density * math.sqrt(s.imu_hz), 3)
                f.predict_imu(t0 + k * h, fb, rate + self.rng.normal(0, s.gyro_density * math.sqrt(s.imu_hz)))
            t = t0 + self.dt
            self.time[i] = t
            f.update_depth(p1[i, 2] + self.rng.normal(0, s.depth_sigma))
            f.update_heading(_wrap(psi1[i] + self.rng.normal(0, s.heading_sigma)))
            if t >= self.next_fix[i] - 1e-9:
                self.next_fix[i] += 1.0 / s.usbl_hz
                if self.rng.random() >= s.usbl_dropout:
                    slant = float(np.linalg.norm(p1[i] - [0.0, 0.0, s.topside_depth]))
                    sigma = s.usbl_sigma(slant)
                    fix = p1[i] + self.rng.normal(0, sigma, 3)
                    if self.rng.random() < s.usbl_outlier:
                        ang = self.rng.uniform(0, 2 * math.pi)
                        fix = fix + s.usbl_outlier_m * np.array([math.cos(ang), math.sin(ang), 0.0])
                    self.pending[i].append((t + s.usbl_latency, t, fix, sigma))
            due = [p for p in self.pending[i] if p[0] <= t + 1e-9]
            self.pending[i] = [p for p in self.pending[i] if p[0] > t + 1e-9]
            for _, t_meas, fix, sigma in due:
                f.update_usbl(fix, sigma, t_meas=t_meas)
        return self.estimate(nav_new)

    def estimate(self, nav: dict) -> dict:
        """The filters' navigation solution in ``nav``'s layout (torch, its dtype and device)."""
        ref = nav["position_ned"]
        x = np.stack([f.x[:, 0] for f in self.filters])
        out = {
            "position_ned": torch.as_tensor(x[:, 0:3], dtype=ref.dtype, device=ref.device),
            "velocity_ned": torch.as_tensor(x[:, 3:6], dtype=ref.dtype, device=ref.device),
        }
        euler = nav["euler"].clone()
        euler[..., 2] = torch.as_tensor(x[:, 6], dtype=ref.dtype, device=ref.device)
        noise = torch.as_tensor(self.rng.normal(0, self.spec.gyro_density * math.sqrt(self.spec.imu_hz), (self.B, 3)),
                                dtype=ref.dtype, device=ref.device)
        out["euler"], out["body_rates"] = euler, nav["body_rates"] + noise
        return out

    def position_error(self, nav: dict) -> np.ndarray:
        """Horizontal estimate error (m) per element against the true ``nav``."""
        x = np.stack([f.x[0:2, 0] for f in self.filters])
        return np.linalg.norm(x - nav["position_ned"][:, 0:2].detach().double().cpu().numpy(), axis=1)
