"""Synthetic underwater camera frames of a pipeline on a flat seabed.

``render(pose, altitude, track, camera, water)`` -> ``uint8 [H, W, 3]`` in
**BGR** order (OpenCV's). Geometry: every pixel's ray (:class:`PinholeCamera`,
body frame) is rotated by the vehicle heading (level vehicle) and meets the
seabed plane ``altitude`` m below the camera; rays at or above the horizon
see open water. The pipeline is the polyline ``track`` (north, east, m) drawn
as a band of ``pipe_width`` m with cylinder-like shading; the seabed is sand
with a fixed, world-anchored value-noise texture (so consecutive frames
agree).

Image formation, the revised model (Akkaynak & Treibitz, CVPR 2018), per
colour channel ``c`` and range ``z`` (m, along the ray)::

    I_c = J_c · exp(−β^D_c z) + B^∞_c · (1 − exp(−β^B_c z))

``J`` = albedo × illumination (a lamp on the vehicle: ambient 0.35 plus a
spot of 0.9 along the optical axis falling off with the angle and
``1/(1 + 0.15 z²)`` — the uneven lighting). Water types (:data:`WATER`):
β^D from docs/perception.md — ``clear`` = Jerlov 1C diffuse attenuation Kd
(R 0.45, G 0.12, B 0.25 m⁻¹; Kd is diffuse, so the beam attenuation of real
1C water is somewhat larger), ``coastal_3C`` from its per-metre
transmission (0.71/0.82/0.80 -> 0.34/0.20/0.22 m⁻¹), ``coastal_5C`` = Kd 5C
(0.54/0.30/0.56), ``turbid_9C`` from its transmission (0.55/0.46/0.29 ->
0.60/0.78/1.24 m⁻¹); β^B = 0.8 β^D (the model's two coefficients differ; the
ratio is our choice); veiling light B^∞ blue-green, about 0.75–0.8 of full
scale in its strongest channel. Options: sensor noise (Gaussian, σ in
[0, 1] units), Gaussian blur (px), marine snow (bright specks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import PinholeCamera

__all__ = ["WaterType", "WATER", "render", "visible_endpoints", "PIPE_COLOUR", "SAND_COLOUR"]

PIPE_COLOUR = np.array([0.85, 0.65, 0.15])  # RGB: a yellow-coated pipe / cable
SAND_COLOUR = np.array([0.62, 0.55, 0.42])  # RGB


@dataclass(frozen=True)
class WaterType:
    name: str
    beta_d: tuple[float, float, float]  # m⁻¹, RGB
    veiling: tuple[float, float, float]  # B∞, RGB in [0, 1]
    source: str

    @property
    def beta_b(self) -> np.ndarray:
        return 0.8 * np.asarray(self.beta_d)


WATER = {
    "clear": WaterType("clear", (0.45, 0.12, 0.25), (0.05, 0.45, 0.60), "Jerlov 1C Kd (docs/perception.md)"),
    "coastal_3C": WaterType("coastal_3C", (0.34, 0.20, 0.22), (0.08, 0.50, 0.62), "Jerlov 3C transmission"),
    "coastal_5C": WaterType("coastal_5C", (0.54, 0.30, 0.56), (0.10, 0.55, 0.55), "Jerlov 5C Kd"),
    "turbid_9C": WaterType("turbid_9C", (0.60, 0.78, 1.24), (0.20, 0.60, 0.45), "Jerlov 9C transmission"),
}

_TEXTURE_CELL = 0.05  # m
_texture_cache: dict[int, np.ndarray] = {}


def _texture(seed: int = 1234, n: int = 256) -> np.ndarray:
    if seed not in _texture_cache:
        rng = np.random.default_rng(seed)
        fine = rng.random((n, n))
        coarse = cv2.resize(rng.random((n // 16, n // 16)), (n, n), interpolation=cv2.INTER_CUBIC)
        _texture_cache[seed] = (0.6 * fine + 0.4 * coarse).astype(np.float32)
    return _texture_cache[seed]


def _value_noise(n: np.ndarray, e: np.ndarray) -> np.ndarray:
    tex = _texture()
    size = tex.shape[0]
    gx, gy = n / _TEXTURE_CELL, e / _TEXTURE_CELL
    x0, y0 = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    fx, fy = gx - x0, gy - y0
    x0 %= size
    y0 %= size
    x1, y1 = (x0 + 1) % size, (y0 + 1) % size
    return ((tex[x0, y0] * (1 - fx) + tex[x1, y0] * fx) * (1 - fy) + (tex[x0, y1] * (1 - fx) + tex[x1, y1] * fx) * fy)


def _distance_to_polyline(n: np.ndarray, e: np.ndarray, track: np.ndarray) -> np.ndarray:
    d = np.full(n.shape, np.inf)
    for (an, ae), (bn, be) in zip(track[:-1], track[1:]):
        vn, ve = bn - an, be - ae
        L2 = vn * vn + ve * ve
        if L2 < 1e-12:
            continue
        t = np.clip(((n - an) * vn + (e - ae) * ve) / L2, 0.0, 1.0)
        d = np.minimum(d, np.hypot(n - (an + t * vn), e - (ae + t * ve)))
    return d


_geometry_cache: dict = {}


def _geometry(camera: PinholeCamera, altitude: float, w: WaterType) -> dict:
    """Pose-independent per-pixel terms (rays, ranges, lamp, attenuation), cached per camera/altitude/water."""
    key = (camera, round(altitude, 6), w)
    if key not in _geometry_cache:
        if len(_geometry_cache) > 32:
            _geometry_cache.clear()
        rays = camera.rays()  # [H, W, 3] body
        down = rays[..., 2]
        hit = down > 1e-3
        t = np.where(hit, altitude / np.where(hit, down, 1.0), 60.0)  # range; open water: a long one
        mount = np.asarray(camera.mount)
        ang = np.arccos(np.clip(rays @ camera.R_body_cam[:, 2], -1, 1))
        light = 0.35 + 0.9 * np.exp(-(ang / 0.6) ** 2) / (1 + 0.15 * t * t)
        z = t[..., None]
        gain = np.where(hit[..., None], light[..., None] * np.exp(-np.asarray(w.beta_d) * z), 0.0)
        veil = np.asarray(w.veiling) * (1 - np.exp(-w.beta_b * z))
        _geometry_cache[key] = {"hit": hit, "fwd": (mount[0] + rays[..., 0] * t).astype(np.float32),
                                "stb": (mount[1] + rays[..., 1] * t).astype(np.float32),
                                "gain": gain.astype(np.float32), "veil": veil.astype(np.float32)}
    return _geometry_cache[key]


def render(pose, altitude: float, track, camera: PinholeCamera = PinholeCamera(), water: str | WaterType = "clear", *,
           pipe_width: float = 0.3, noise: float = 0.01, blur_px: float = 0.8, marine_snow: int = 0,
           rng: np.random.Generator | None = None) -> np.ndarray:
    """One BGR frame ``uint8 [H, W, 3]`` (module docstring). ``pose`` = (north, east, ψ) of the camera's vehicle."""
    if not (math.isfinite(altitude) and altitude > 0):
        raise ValueError(f"altitude must be a positive number of metres, got {altitude!r}")
    w = WATER[water] if isinstance(water, str) else water
    rng = rng if rng is not None else np.random.default_rng(0)
    n0, e0, psi = (float(v) for v in pose)
    g = _geometry(camera, float(altitude), w)
    c, s = math.cos(psi), math.sin(psi)
    gn = n0 + c * g["fwd"] - s * g["stb"]
    ge = e0 + s * g["fwd"] + c * g["stb"]
    albedo = SAND_COLOUR.astype(np.float32)[None, None, :] * (0.7 + 0.45 * _value_noise(gn, ge))[..., None]
    track = np.asarray(track, dtype=float)
    if len(track) >= 2:
        dist = _distance_to_polyline(gn, ge, track)
        on_pipe = (dist < pipe_width / 2) & g["hit"]
        shade = np.sqrt(np.clip(1 - (2 * dist / pipe_width) ** 2, 0, 1))
        pipe = PIPE_COLOUR.astype(np.float32)[None, None, :] * (0.55 + 0.45 * shade)[..., None]
        albedo = np.where(on_pipe[..., None], pipe, albedo)
    img = albedo * g["gain"] + g["veil"]
    if marine_snow:
        ys = rng.integers(0, camera.height, marine_snow)
        xs = rng.integers(0, camera.width, marine_snow)
        for y, x in zip(ys, xs):
            cv2.circle(img, (int(x), int(y)), int(rng.integers(1, 3)), (0.85, 0.9, 0.9), -1)
    if blur_px > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_px)
    if noise > 0:
        img = img + np.float32(noise) * rng.standard_normal(img.shape, dtype=np.float32)
    rgb = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(rgb[..., ::-1])  # BGR


def visible_endpoints(pose, altitude: float, track, camera: PinholeCamera = PinholeCamera(), step: float = 0.005):
    """Ground truth: the visible centre-line's endpoints in the body frame, or None if the pipe is not in view.

    Samples the centre-line every ``step`` m, keeps the longest run of samples
    that project into the image, and returns ``(near, far)`` as body-frame
    ``(forward, starboard)`` (m), near = the one closer to the camera.
    """
    track = np.asarray(track, dtype=float)
    pts = []
    for a, b in zip(track[:-1], track[1:]):
        L = float(np.linalg.norm(b - a))
        k = max(2, int(L / step) + 1)
        pts.append(a + np.linspace(0, 1, k)[:, None] * (b - a))
    pts = np.concatenate(pts)
    n0, e0, psi = (float(v) for v in pose)
    c, s = math.cos(psi), math.sin(psi)
    dn, de = pts[:, 0] - n0, pts[:, 1] - e0
    body = np.stack((c * dn + s * de, -s * dn + c * de, np.full(len(pts), altitude)), -1)
    _, inside = camera.project(body)
    if not inside.any():
        return None
    edges = np.flatnonzero(np.diff(np.concatenate(([0], inside.astype(np.int8), [0]))))
    runs = edges.reshape(-1, 2)
    i0, i1 = max(runs, key=lambda r: r[1] - r[0])
    if i1 - i0 < 5:
        return None
    a, b = body[i0, :2], body[i1 - 1, :2]
    mount = np.asarray(camera.mount[:2])
    return (a, b) if np.linalg.norm(a - mount) <= np.linalg.norm(b - mount) else (b, a)
