"""Pictures of a task env for people: ``render_mode="rgb_array"`` of every Gymnasium id, and run videos.

A frame (``uint8 [H, W, 3]`` RGB, default 640 × 384) has three panels:

* **chart** (left, square): the vehicle seen from above, north up and east to
  the right (NED ``x`` up the image, ``y`` to the right), its trail since the
  episode's reset, and the task's scene (:meth:`torchsub.envs.tasks.base.TaskEnv.scene`):
  the waypoint and its heading, the reference path, the pipeline, the
  manoeuvre's start point. The scale fits the scene and the trail, with a
  grid at 1, 2, 5, 10, ... m and its spacing written in the corner.
* **state** (right, top): depth, roll, pitch, heading, speed and the task's
  figures (``info``'s: distance, cross-track, twist, ...), and a depth bar.
* **camera** (right, bottom, tasks with a camera): the downward camera's view
  rendered by :func:`torchsub.perception.render.render`, the frame its
  detector sees.

Drawn with OpenCV's primitives on a numpy canvas: a frame costs a few
milliseconds, plus the camera's render where there is one
(``benchmarks/render_cost.py`` measures both, its figures in
``benchmarks/results/render_cost.json``). An env made without a render mode
builds no :class:`Renderer` and records no trail: it pays nothing.

The trail: :meth:`Renderer.record` after every reset and step keeps the NED
positions of the batch (one ``[N, 3]`` host array per step, the steps before
every element's last reset dropped); :meth:`Renderer.trail` gives an
element's ``[T, 3]`` since its reset.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

__all__ = ["Renderer", "Scene", "RENDER_SIZE"]

#: default frame size (width, height) in pixels: multiples of 16, the block size of mp4 codecs
RENDER_SIZE = (640, 384)

_BG = (18, 32, 48)
_GRID = (40, 62, 84)
_TEXT = (225, 232, 238)
_TRAIL = (255, 196, 64)
_VEHICLE = (255, 255, 255)
_GOAL = (96, 224, 96)
_PATH = (240, 120, 200)
_PIPE = (200, 200, 200)


class Scene(dict):
    """What a task draws besides the vehicle (keys optional, all NED metres / radians):

    * ``goal``: ``(north, east, down, yaw)`` of a waypoint;
    * ``path``: ``[K, 2 or 3]`` points of a reference path (north, east[, down]);
    * ``pipe``: ``[K, 2]`` points of a pipeline on the seabed;
    * ``start``: ``(north, east, down)`` of a marker (a manoeuvre's start);
    * ``figures``: ``{name: float}`` written in the state panel;
    * ``camera``: an RGB image ``uint8 [h, w, 3]`` shown in the camera panel.
    """


def _nice_step(span: float) -> float:
    """A grid spacing of 1, 2 or 5 × 10^k m giving about five lines over ``span`` m."""
    raw = max(span, 1e-6) / 5.0
    k = 10.0 ** math.floor(math.log10(raw))
    return next(m * k for m in (1.0, 2.0, 5.0, 10.0) if m * k >= raw)


class Renderer:
    """Frames of the elements of a batched task env (module docstring).

    Args:
        env: a :class:`torchsub.envs.tasks.base.TaskEnv`.
        title: the first line of the state panel (the task's name).
        size: ``(width, height)`` in pixels, each a multiple of 16 in [160, 1920].
    """

    def __init__(self, env, title: str = "", size: tuple[int, int] = RENDER_SIZE):
        w, h = (int(v) for v in size)
        if not all(160 <= v <= 1920 and v % 16 == 0 for v in (w, h)) or w < h:
            raise ValueError(f"render size must be (width, height), multiples of 16 in [160, 1920], width >= height; got {size!r}")
        self.env, self.title, self.size = env, str(title), (w, h)
        self._hist: list[np.ndarray] = []  # NED positions [N, 3] per recorded step
        self._start = np.zeros(int(np.prod(env.batch_size)), np.int64)  # each element's first step in _hist

    def record(self, entries: dict, reset_mask=None) -> None:
        """Keep each element's position after a step; a reset (``reset_mask`` ``[N]`` bool, or every element
        when None) starts that element's trail afresh."""
        with torch.no_grad():
            pos = self.env.model.navigation(entries["state"])["position_ned"]
        self._hist.append(pos.detach().cpu().double().numpy().reshape(-1, 3).copy())
        last = len(self._hist) - 1
        if reset_mask is None:
            self._start[:] = last
        else:
            self._start[np.asarray(reset_mask, bool).reshape(-1)] = last
        first = int(self._start.min())
        if first > 0:  # no element's trail reaches back there
            del self._hist[:first]
            self._start -= first

    def trail(self, index: int) -> np.ndarray:
        """Element ``index``'s NED positions ``[T, 3]`` since its last reset (``[0, 3]`` before any record)."""
        rows = [h[index] for h in self._hist[int(self._start[index]):]]
        return np.stack(rows) if rows else np.zeros((0, 3))

    def frame(self, entries: dict, index: int = 0) -> np.ndarray:
        """The RGB frame ``uint8 [H, W, 3]`` of element ``index`` in its current state."""
        env = self.env
        w, h = self.size
        img = np.empty((h, w, 3), np.uint8)
        img[:] = _BG
        state = entries["state"][index:index + 1]
        with torch.no_grad():
            nav = env.model.navigation(state)
        pos = nav["position_ned"][0].double().cpu().numpy()
        roll, pitch, yaw = (float(v) for v in nav["euler"][0])
        if not env.model.has_roll_pitch:
            roll = pitch = None
        speed = float(torch.linalg.vector_norm(nav["velocity_ned"][0]))
        scene = env.scene(entries, index)
        trail = self.trail(index)
        if len(trail) == 0:
            trail = pos[None]
        self._chart(img[:, :h], pos, yaw, trail, scene)
        cam = scene.get("camera")
        panel_h = h // 2 if cam is not None else h
        lines = [f"{self.title}  t {float(entries['step_count'][index, 0]) * env.model.dt:6.1f} s",
                 f"depth {pos[2]:6.2f} m   speed {speed:4.2f} m/s",
                 f"heading {math.degrees(yaw) % 360.0:5.1f} deg"]
        if roll is not None:
            lines.append(f"roll {math.degrees(roll):6.1f}  pitch {math.degrees(pitch):6.1f} deg")
        lines += [f"{k} {v:.3f}" for k, v in scene.get("figures", {}).items()]
        self._state(img[:panel_h, h:], lines, pos[2])
        if cam is not None:
            ph, pw = h - panel_h, w - h
            cam = np.asarray(cam, np.uint8)
            scale = min(pw / cam.shape[1], ph / cam.shape[0])
            cw, ch = max(1, int(cam.shape[1] * scale)), max(1, int(cam.shape[0] * scale))
            small = cv2.resize(cam, (cw, ch), interpolation=cv2.INTER_AREA)
            y0, x0 = panel_h + (ph - ch) // 2, h + (pw - cw) // 2
            img[y0:y0 + ch, x0:x0 + cw] = small
            cv2.putText(img, "camera", (h + 6, panel_h + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT, 1, cv2.LINE_AA)
        return img

    # ------------------------------------------------------------------ panels
    def _chart(self, img: np.ndarray, pos, yaw: float, trail: np.ndarray, scene: Scene) -> None:
        s = img.shape[0]
        pts = [trail[:, :2], pos[None, :2]]
        for key in ("path", "pipe"):
            if scene.get(key) is not None:
                pts.append(np.asarray(scene[key], float)[:, :2])
        for key in ("goal", "start"):
            if scene.get(key) is not None:
                pts.append(np.asarray(scene[key], float)[None, :2])
        allp = np.concatenate(pts, 0)
        allp = allp[np.isfinite(allp).all(1)]
        lo, hi = allp.min(0), allp.max(0)
        centre, span = (lo + hi) / 2.0, max(float((hi - lo).max()) * 1.15, 4.0)
        px = s / span  # pixels per metre

        def to_px(ne) -> np.ndarray:
            ne = np.asarray(ne, float).reshape(-1, 2)
            col = (ne[:, 1] - centre[1]) * px + s / 2.0
            row = s / 2.0 - (ne[:, 0] - centre[0]) * px
            return np.stack((col, row), 1).round().astype(np.int32)

        step = _nice_step(span)
        for axis in (0, 1):
            first = math.ceil((centre[axis] - span / 2) / step) * step
            for k in range(int(span / step) + 2):
                v = first + k * step
                a = to_px([[v, centre[1]]] if axis == 0 else [[centre[0], v]])[0]
                if axis == 0:
                    cv2.line(img, (0, int(a[1])), (s - 1, int(a[1])), _GRID, 1)
                else:
                    cv2.line(img, (int(a[0]), 0), (int(a[0]), s - 1), _GRID, 1)
        cv2.putText(img, f"grid {step:g} m   N up", (6, s - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT, 1, cv2.LINE_AA)
        if scene.get("pipe") is not None:
            cv2.polylines(img, [to_px(np.asarray(scene["pipe"], float)[:, :2])], False, _PIPE, max(2, int(0.3 * px)), cv2.LINE_AA)
        if scene.get("path") is not None:
            path = np.asarray(scene["path"], float)[:, :2]
            cv2.polylines(img, [to_px(path[np.isfinite(path).all(1)])], False, _PATH, 1, cv2.LINE_AA)
        if scene.get("start") is not None:
            c = to_px(np.asarray(scene["start"], float)[:2])[0]
            cv2.drawMarker(img, (int(c[0]), int(c[1])), _GOAL, cv2.MARKER_CROSS, 12, 1, cv2.LINE_AA)
        if scene.get("goal") is not None:
            g = np.asarray(scene["goal"], float)
            c = to_px(g[:2])[0]
            cv2.circle(img, (int(c[0]), int(c[1])), 6, _GOAL, 1, cv2.LINE_AA)
            if len(g) > 3 and math.isfinite(g[3]):
                tip = to_px(g[:2] + 0.6 * span / 10 * np.array([math.cos(g[3]), math.sin(g[3])]))[0]
                cv2.line(img, (int(c[0]), int(c[1])), (int(tip[0]), int(tip[1])), _GOAL, 1, cv2.LINE_AA)
        if len(trail) > 1:
            cv2.polylines(img, [to_px(trail[:, :2])], False, _TRAIL, 1, cv2.LINE_AA)
        # the vehicle: a triangle pointing along its heading, 0.45 m long (the BlueROV2's length), 10 to 24 px
        c = to_px(pos[:2])[0].astype(float)
        L = min(max(0.45 * px, 10.0), 24.0)
        f = np.array([math.sin(yaw), -math.cos(yaw)])  # heading in image (col, row): north = up
        r = np.array([-f[1], f[0]])
        tri = np.array([c + f * L * 0.6, c - f * L * 0.4 + r * L * 0.35, c - f * L * 0.4 - r * L * 0.35])
        cv2.fillPoly(img, [tri.round().astype(np.int32)], _VEHICLE, cv2.LINE_AA)

    @staticmethod
    def _state(img: np.ndarray, lines: list[str], depth: float) -> None:
        h, w = img.shape[:2]
        for k, line in enumerate(lines):
            cv2.putText(img, line, (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, _TEXT, 1, cv2.LINE_AA)
        # depth bar, 0 to 10 m (the tasks' depths), the vehicle's depth marked
        x0, y0, y1 = w - 18, 12, h - 12
        cv2.rectangle(img, (x0, y0), (x0 + 8, y1), _GRID, 1)
        d = min(max(depth / 10.0, 0.0), 1.0)
        y = int(y0 + d * (y1 - y0))
        cv2.rectangle(img, (x0, y0), (x0 + 8, y), _TRAIL, -1)
        cv2.putText(img, "10 m", (x0 - 30, y1), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _TEXT, 1, cv2.LINE_AA)
