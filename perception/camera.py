"""Pinhole camera on the vehicle, looking forward-down at the seabed.

Intrinsics: a BlueROV2-like camera. A public 1920×1080 calibration gives
fx ≈ 1078 px (HFOV ≈ 83°, docs/perception.md); scaled to ``width × height``
(default 640×480) with square pixels, ``fx = fy = (width/2)/tan(HFOV/2)``,
principal point at the centre, no distortion (rendered frames have none).

Frames:

* camera: x right, y down, z along the optical axis (OpenCV's);
* body: forward, starboard, down (the vehicle's, level: roll = pitch = 0);
* the camera sits at ``mount`` (body, m) and is tilted ``tilt_deg`` below
  the horizontal (90°: straight down), image right = starboard.

With the defaults (tilt 70°, at 2 m altitude) the footprint on a flat
seabed runs from 0.48 m behind the camera to 2.71 m ahead, ±1.88 m wide
across the image's middle row (0.73 m ahead) — close to the pipeline task's
camera rectangle (0–3 m ahead, ±1 m, :data:`torchsub.envs.tasks.pipeline.CAMERA`).
A steeper tilt keeps the far edge of the view near enough for its colour to
survive the water (60° reached 4 m ahead, where the detector lost the far
end of the pipe in clear water).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PinholeCamera"]


@dataclass(frozen=True)
class PinholeCamera:
    width: int = 640
    height: int = 480
    hfov_deg: float = 83.0
    tilt_deg: float = 70.0
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise ValueError(f"camera size must be 16..8192 px, got {self.width}×{self.height}")
        if not (10.0 <= self.hfov_deg <= 170.0):
            raise ValueError(f"hfov_deg must be in [10, 170], got {self.hfov_deg}")
        if not (0.0 < self.tilt_deg <= 90.0):
            raise ValueError(f"tilt_deg must be in (0, 90], got {self.tilt_deg}")

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]``."""
        return np.array([[self.fx, 0.0, self.width / 2], [0.0, self.fx, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def R_body_cam(self) -> np.ndarray:
        """Rotation camera -> body ``[3, 3]`` (columns: camera x, y, z in body axes)."""
        t = math.radians(self.tilt_deg)
        z = np.array([math.cos(t), 0.0, math.sin(t)])  # optical axis: forward and down
        x = np.array([0.0, 1.0, 0.0])  # image right: starboard
        y = np.cross(z, x)  # image down
        return np.stack((x, y, z), 1)

    def rays(self) -> np.ndarray:
        """Unit ray of every pixel centre in the body frame, ``[H, W, 3]``."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return self.pixel_rays(np.stack((u, v), -1))

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit body-frame rays ``[..., 3]`` through pixel coordinates ``[..., 2]`` (u right, v down)."""
        p = np.asarray(pixels, dtype=float)
        d = np.stack(((p[..., 0] - self.width / 2) / self.fx, (p[..., 1] - self.height / 2) / self.fx, np.ones(p.shape[:-1])), -1)
        d = d @ self.R_body_cam.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame points ``[N, 3]`` (m) -> pixels ``[N, 2]`` and a mask of those in front and in the image."""
        p = np.asarray(points_body, dtype=float) - np.asarray(self.mount)
        c = p @ self.R_body_cam  # body -> camera
        z = c[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * c[..., 0] / z + self.width / 2
            v = self.fx * c[..., 1] / z + self.height / 2
        inside = (z > 1e-6) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        return np.stack((u, v), -1), inside

    def unproject_to_seabed(self, pixels: np.ndarray, altitude: float) -> tuple[np.ndarray, np.ndarray]:
        """Pixels ``[N, 2]`` -> body-frame seabed points ``[N, 3]`` on the plane ``altitude`` m below the camera.

        Returns ``(points, valid)``; rays at or above the horizon are invalid (NaN points).
        """
        if not (math.isfinite(altitude) and altitude > 0):
            raise ValueError(f"altitude must be a positive number of metres, got {altitude!r}")
        d = self.pixel_rays(pixels)
        valid = d[..., 2] > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(valid, altitude / d[..., 2], np.nan)
        pts = np.asarray(self.mount) + d * t[..., None]
        return pts, valid
