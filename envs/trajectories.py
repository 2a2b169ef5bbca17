"""Reference trajectories of the report (docs/spec.md §B): helix, lemniscate, square, line, as batched torch.

Each generator returns waypoints ``[N, 4]`` (float64) = ``[north, east, down,
ψ_ref]`` (m, NED from the start point; ψ_ref the path tangent's heading,
rad), sampled every ``spacing`` metres of path length (the last point is the
path's end). Parameters are plain floats here (one path per call; the
tracking issue batches them). The path starts at the origin heading north.

* :func:`helix`: constant ``radius``, ``turns`` turns, descending ``pitch``
  metres per turn (linear in the angle), circling clockwise seen from above.
* :func:`lemniscate`: Gerono figure eight of half-width ``size`` (north
  extent ``±size``, east ``±size/2``), depth linear from 0 to ``depth``.
* :func:`square`: side ``size``, depth ``amplitude·sin(2π s/L)`` over the
  path length L (one period per lap), corners turned to starboard.
* :func:`line`: straight north for ``length`` metres at constant depth.

Curves are drawn densely (``resolution`` points per metre) and resampled
by arc length, so the spacing holds on curves too; heading from the chord
to the next sample (the last repeats the one before).
"""

from __future__ import annotations

import math

import torch

__all__ = ["helix", "lemniscate", "square", "line", "SHAPES", "trajectory", "path_length"]


def _resample(points: torch.Tensor, spacing: float) -> torch.Tensor:
    """Dense ``[M, 3]`` NED points -> ``[N, 4]`` waypoints every ``spacing`` m of arc length, with heading."""
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing!r}")
    seg = (points[1:] - points[:-1]).norm(dim=-1)
    s = torch.cat((torch.zeros(1, dtype=points.dtype), seg.cumsum(0)))
    total = float(s[-1])
    targets = torch.arange(0.0, total, spacing, dtype=points.dtype)
    if total - float(targets[-1]) > 1e-9:
        targets = torch.cat((targets, torch.tensor([total], dtype=points.dtype)))
    idx = torch.searchsorted(s, targets).clamp(1, len(s) - 1)
    w = ((targets - s[idx - 1]) / (s[idx] - s[idx - 1]).clamp_min(1e-12)).unsqueeze(-1)
    pts = points[idx - 1] + w * (points[idx] - points[idx - 1])
    d = pts[1:] - pts[:-1]
    yaw = torch.atan2(d[:, 1], d[:, 0])
    yaw = torch.cat((yaw, yaw[-1:]))
    return torch.cat((pts, yaw.unsqueeze(-1)), -1)


def _dense(fn, n: int, dtype=torch.float64) -> torch.Tensor:
    t = torch.linspace(0.0, 1.0, n, dtype=dtype)
    return fn(t)


def _count(length: float, resolution: float) -> int:
    return max(64, int(length * resolution) + 1)


def helix(radius: float = 2.0, turns: float = 2.0, pitch: float = 1.0, spacing: float = 0.5, resolution: float = 200.0):
    """Helix: centre 1 radius to starboard of the start, clockwise from above, down ``pitch`` m per turn."""
    if radius <= 0 or turns <= 0:
        raise ValueError(f"helix needs radius > 0 and turns > 0, got {radius}, {turns}")
    length = turns * math.hypot(2 * math.pi * radius, pitch)

    def fn(t):
        th = 2 * math.pi * turns * t
        # start at the origin heading north; centre at (0, radius): clockwise circle
        return torch.stack((radius * torch.sin(th), radius * (1 - torch.cos(th)), pitch * turns * t), -1)

    return _resample(_dense(fn, _count(length, resolution)), spacing)


def lemniscate(size: float = 3.0, depth: float = 1.0, spacing: float = 0.5, resolution: float = 200.0):
    """Gerono lemniscate (figure eight) through the origin, depth linear in the curve parameter."""
    if size <= 0:
        raise ValueError(f"lemniscate needs size > 0, got {size}")

    def fn(t):
        th = 2 * math.pi * t
        return torch.stack((size * torch.sin(th), size * torch.sin(th) * torch.cos(th), depth * t), -1)

    return _resample(_dense(fn, _count(7 * size, resolution)), spacing)


def square(size: float = 3.0, amplitude: float = 0.5, spacing: float = 0.5, resolution: float = 200.0):
    """Square of side ``size`` turning to starboard, depth one sine period per lap."""
    if size <= 0:
        raise ValueError(f"square needs size > 0, got {size}")
    corners = torch.tensor([[0.0, 0.0], [size, 0.0], [size, size], [0.0, size], [0.0, 0.0]], dtype=torch.float64)
    n = _count(4 * size, resolution)
    s = torch.linspace(0.0, 4.0, n, dtype=torch.float64)
    k = s.floor().clamp(max=3).long()
    frac = (s - k).unsqueeze(-1)
    ne = corners[k] + frac * (corners[k + 1] - corners[k])
    d = amplitude * torch.sin(2 * math.pi * s / 4.0)
    return _resample(torch.cat((ne, d.unsqueeze(-1)), -1), spacing)


def line(length: float = 10.0, spacing: float = 0.5):
    """Straight north at depth 0."""
    if length <= 0:
        raise ValueError(f"line needs length > 0, got {length}")
    pts = torch.tensor([[0.0, 0.0, 0.0], [length, 0.0, 0.0]], dtype=torch.float64)
    return _resample(pts, spacing)


SHAPES = {"helix": helix, "lemniscate": lemniscate, "square": square, "line": line}


def trajectory(shape: str, spacing: float = 0.5, **kwargs) -> torch.Tensor:
    """Waypoints ``[N, 4]`` of a named shape (keyword options as the generator's)."""
    if shape not in SHAPES:
        raise ValueError(f"unknown trajectory {shape!r}; known: {sorted(SHAPES)}")
    return SHAPES[shape](spacing=spacing, **kwargs)


def path_length(waypoints: torch.Tensor) -> float:
    """Polyline length (m) through the waypoints' positions."""
    return float((waypoints[1:, :3] - waypoints[:-1, :3]).norm(dim=-1).sum())
