"""Classical OpenCV pipeline detector: frame -> centre-line and endpoints, in pixels and in the vehicle frame.

Steps (``detect``), for a BGR ``uint8 [H, W, 3]`` frame:

1. **Cue**: "yellowness" ``(R + G)/2 − B`` (the pipe's coating against sand
   and blue-green water), minus its own heavy blur (a top-hat that removes
   the lamp's uneven lighting and the veiling light's gradient).
2. **Segmentation**: Otsu threshold of the cue, morphological opening, the
   largest connected component, grown by hysteresis through weaker cue
   connected to it (the far, more attenuated part of the pipe). "No pipe" when the frame is flat, the
   component is too small, its contrast (``(mean_in − mean_out) /
   std_out`` of the cue) is below ``min_contrast``, or it covers more
   seabed than a pipe could (``max_area_factor`` × ``pipe_width`` × the
   view's diagonal on the seabed: a lit patch of sand).
3. **Endpoints**: where the pipe crosses the image border, the middles of
   the component's border runs about one pipe wide (``pipe_width`` m seen at
   that range), entry = the run nearest the vehicle, exit = the run farthest
   from the entry; a pipe that ends inside the frame gets the component
   pixel farthest from the other end. **Centre-line**: a straight
   fit (``cv2.fitLine``) through the component.
4. **Vehicle frame**: both endpoints through the camera model onto the
   seabed at the echo sounder's ``altitude``; *near* is the one closer to
   the camera. Returned as ``(forward, starboard)`` m and, for the pipeline
   task, as its ``(x, y)`` = (lateral, forward) convention.

Where it fails (measured by ``torchsub perception bench``): turbid water at
altitude (the pipe's colour is gone into the veiling light), a corner's two
legs are one straight ``fitLine`` (the endpoints are still right), pipes
parallel to and touching an image edge (one long border run), and anything
yellow that is not a pipe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import PinholeCamera

__all__ = ["Detection", "FrameError", "detect", "check_frame", "draw_detection"]


class FrameError(ValueError):
    """A frame that is not an image this detector can read (wrong type, dtype, shape, empty)."""


@dataclass
class Detection:
    found: bool
    confidence: float = 0.0
    reason: str = ""
    near_px: tuple[float, float] | None = None  # (u, v)
    far_px: tuple[float, float] | None = None
    near_body: tuple[float, float] | None = None  # (forward, starboard) m
    far_body: tuple[float, float] | None = None
    line: tuple[float, float, float, float] | None = None  # cv2.fitLine (vx, vy, x0, y0), pixels
    area_px: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def task_state(self) -> tuple[float, float, float] | None:
        """``(x1, y1, x2)`` of the pipeline task: far (lateral, forward), near lateral (m)."""
        if not self.found:
            return None
        return (self.far_body[1], self.far_body[0], self.near_body[1])


def check_frame(frame) -> np.ndarray:
    """Raise :class:`FrameError` unless ``frame`` is a ``uint8 [H, W, 3]`` array with H, W >= 16."""
    if not isinstance(frame, np.ndarray):
        raise FrameError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise FrameError(f"frame must be uint8 (8-bit BGR), got {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise FrameError(f"frame must be [H, W, 3] BGR, got shape {frame.shape}")
    if frame.shape[0] < 16 or frame.shape[1] < 16:
        raise FrameError(f"frame of {frame.shape[1]}×{frame.shape[0]} px is too small (at least 16×16)")
    return np.ascontiguousarray(frame)


def _border_runs(mask: np.ndarray) -> list[tuple[float, float, int]]:
    """Runs of mask pixels along the image border (clockwise): (u, v) centre and length of each."""
    H, W = mask.shape
    coords = ([(x, 0) for x in range(W)] + [(W - 1, y) for y in range(1, H)] + [(x, H - 1) for x in range(W - 2, -1, -1)]
              + [(0, y) for y in range(H - 2, 0, -1)])
    on = np.array([mask[y, x] for x, y in coords], dtype=bool)
    if on.all() or not on.any():
        return []
    start = int(np.flatnonzero(~on)[0])  # rotate so that the sequence starts off the pipe
    on = np.roll(on, -start)
    coords = coords[start:] + coords[:start]
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
    runs = []
    for a, b in edges.reshape(-1, 2):
        pts = np.array(coords[a:b], dtype=float)
        mid = pts[len(pts) // 2]  # the run's middle along the border (corner runs stay on the border)
        runs.append((mid[0] + 0.5, mid[1] + 0.5, int(b - a)))
    return runs


def detect(frame, altitude: float, camera: PinholeCamera = PinholeCamera(), *, min_contrast: float = 2.0,
           min_area_fraction: float = 0.003, hysteresis: float = 0.65, pipe_width: float = 0.3,
           max_area_factor: float = 2.0) -> Detection:
    """Detect the pipeline in ``frame`` (BGR ``uint8``) seen from ``altitude`` m (module docstring)."""
    frame = check_frame(frame)
    try:
        altitude = float(altitude)
    except (TypeError, ValueError):
        raise FrameError(f"altitude must be a positive number of metres, got {altitude!r}") from None
    if not (math.isfinite(altitude) and altitude > 0):
        raise FrameError(f"altitude must be a positive number of metres, got {altitude!r}")
    H, W = frame.shape[:2]
    if (H, W) != (camera.height, camera.width):
        raise FrameError(f"frame is {W}×{H} px but the camera model is {camera.width}×{camera.height}")
    img = frame.astype(np.float32)
    if float(img.std()) < 2.0:
        return Detection(False, reason="flat frame (black, saturated or featureless)")
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    cue = 0.5 * (r + g) - b
    small = cv2.resize(cue, (W // 8, H // 8), interpolation=cv2.INTER_AREA)
    background = cv2.resize(cv2.GaussianBlur(small, (0, 0), 8), (W, H), interpolation=cv2.INTER_LINEAR)
    cue = cue - background
    lo, hi = np.percentile(cue, (1, 99.5))
    if hi - lo < 1e-3:
        return Detection(False, reason="no contrast")
    cue8 = np.clip((cue - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)
    otsu, mask = cv2.threshold(cue8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return Detection(False, reason="no candidate region")
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[k, cv2.CC_STAT_AREA])
    if area < min_area_fraction * H * W:
        return Detection(False, reason=f"largest region {area} px is below {min_area_fraction:.1%} of the frame", area_px=area)
    # hysteresis (as Canny's): grow the region through weaker cue that touches it, so the pipe's far,
    # more attenuated part is kept; the weak threshold is between the background and Otsu's
    bg_level = float(np.median(cue8))
    weak = cv2.morphologyEx((cue8 > bg_level + hysteresis * (otsu - bg_level)).astype(np.uint8), cv2.MORPH_OPEN, kernel)
    _, weak_labels = cv2.connectedComponents(weak, connectivity=8)
    grown = np.unique(weak_labels[(labels == k) & (weak > 0)])
    comp = np.isin(weak_labels, grown[grown > 0]) | (labels == k)
    area = int(comp.sum())
    inside, outside = cue[comp], cue[~comp]
    contrast = float((inside.mean() - outside.mean()) / (outside.std() + 1e-6))
    if contrast < min_contrast:
        return Detection(False, reason=f"contrast {contrast:.2f} below {min_contrast}", area_px=area)
    ys, xs = np.nonzero(comp)
    pts = np.stack((xs, ys), -1).astype(np.float32) + 0.5
    # A pipe covers at most about its width times the longest line through the view (twice that for a corner's two
    # legs) of seabed. A region that covers more is a lit or coloured patch of seabed, not the pipe (measured: with no
    # pipe in view, the lamp-lit middle of the frame, 4.9 m² at 2 m altitude, 3.2 times a pipe's width times the view's
    # diagonal, passed the contrast test at 2.2; 36 rendered views of pipes and corners covered at most 1.0 times it)
    rays = camera.pixel_rays(pts)
    down = rays[:, 2]
    if bool((down > 1e-3).all()):
        rng_m = float(altitude) / down
        # each pixel's footprint on the seabed: its solid angle cos³α / fx² (α off the optical axis) times r² / cos of
        # the incidence (the ray's down component); over a whole frame at 2 m it gives the footprint's 12.8 m²
        off = ((pts - np.array([W / 2, H / 2])) / camera.fx) ** 2
        solid = (1.0 + off.sum(-1)) ** -1.5 / camera.fx**2
        ground = float(np.sum(rng_m * rng_m * solid / down))  # m²
        corners, ok = camera.unproject_to_seabed(np.array([[0.0, H], [W, 0.0]]), float(altitude))
        if ok.all():
            limit = max_area_factor * pipe_width * float(np.linalg.norm(corners[0, :2] - corners[1, :2]))
            if ground > limit:
                return Detection(False, reason=f"region covers {ground:.1f} m² of seabed, more than a {pipe_width:g} m pipe "
                                 f"can in this view ({limit:.1f} m²)", area_px=area)
    runs = []
    for ru, rv, length in _border_runs(comp):  # keep runs about one pipe wide (others are blobs or snow)
        g, ok = camera.unproject_to_seabed(np.array([[ru, rv]]), float(altitude))
        rng_m = float(np.linalg.norm(g[0] - np.asarray(camera.mount))) if ok[0] else math.inf
        expected = camera.fx * pipe_width / max(rng_m, 1e-6)
        if 0.35 * expected <= length <= 6.0 * expected + 8:
            runs.append((ru, rv, length))
    if len(runs) >= 2:
        g, _ = camera.unproject_to_seabed(np.array([r[:2] for r in runs]), float(altitude))
        d_cam = np.linalg.norm(g[:, :2] - np.asarray(camera.mount[:2]), axis=1)
        i = int(np.argmin(d_cam))  # entry: the run nearest the vehicle; exit: the one farthest from it
        j = int(np.argmax(np.linalg.norm(g[:, :2] - g[i, :2], axis=1)))
        ends = [runs[i][:2], runs[j][:2]]
    elif len(runs) == 1:
        a = np.array(runs[0][:2])
        far = pts[int(np.argmax(((pts - a) ** 2).sum(-1)))]
        ends = [tuple(a), tuple(far)]
    else:
        mean = pts.mean(0)
        _, vecs = np.linalg.eigh(np.cov((pts - mean).T))
        proj = (pts - mean) @ vecs[:, -1]
        ends = [tuple(pts[int(np.argmin(proj))]), tuple(pts[int(np.argmax(proj))])]
    ground, valid = camera.unproject_to_seabed(np.array(ends), float(altitude))
    if not valid.all():
        return Detection(False, reason="an endpoint lies above the horizon", area_px=area)
    mount = np.asarray(camera.mount[:2])
    dist = np.linalg.norm(ground[:, :2] - mount, axis=1)
    i_near = int(np.argmin(dist))
    near, far = ends[i_near], ends[1 - i_near]
    line = cv2.fitLine(pts, cv2.DIST_L2, 0, 0.01, 0.01).reshape(-1)
    confidence = float(1.0 - math.exp(-(contrast - min_contrast + 0.5)))
    return Detection(True, confidence=max(0.0, min(1.0, confidence)), near_px=tuple(map(float, near)), far_px=tuple(map(float, far)),
                     near_body=(float(ground[i_near, 0]), float(ground[i_near, 1])),
                     far_body=(float(ground[1 - i_near, 0]), float(ground[1 - i_near, 1])),
                     line=tuple(float(v) for v in line), area_px=area, extra={"contrast": contrast, "border_runs": len(runs)})


def draw_detection(img: np.ndarray, det: Detection, gt, cam: PinholeCamera, altitude: float, label: str) -> np.ndarray:
    """``img`` with ``det`` drawn on it (circles: red near, yellow far; green: the fitted centre-line), the true
    visible endpoints ``gt`` (body (forward, starboard) pairs, or None) as white crosses, and ``label``."""
    out = img.copy()
    if det.found:
        vx, vy, x0, y0 = det.line
        cv2.line(out, (int(x0 - 800 * vx), int(y0 - 800 * vy)), (int(x0 + 800 * vx), int(y0 + 800 * vy)), (0, 200, 0), 1)
        cv2.circle(out, tuple(int(v) for v in det.near_px), 10, (0, 0, 255), 2)
        cv2.circle(out, tuple(int(v) for v in det.far_px), 10, (0, 255, 255), 2)
    if gt is not None:
        for g in gt:
            px, _ = cam.project(np.array([[g[0], g[1], altitude]]))  # on the border: clip into the frame
            u, v = (int(np.clip(px[0, 0], 0, cam.width - 1)), int(np.clip(px[0, 1], 0, cam.height - 1)))
            cv2.drawMarker(out, (u, v), (255, 255, 255), cv2.MARKER_CROSS, 22, 2)
    text = label + ("" if det.found else f" none: {det.reason[:40]}")
    cv2.putText(out, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out
