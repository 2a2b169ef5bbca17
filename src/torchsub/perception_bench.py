"""``torchsub perception bench``: detector accuracy on rendered frames and the estimator's figures, as one JSON object.

Detector: for each water type and altitude, ``frames`` rendered views of
the three pipeline tracks (a random point along the track, lateral offset
U(±0.4) m, heading along the pipe ± U(25°), marine snow 20 specks, sensor
noise σ 0.01, blur 0.8 px), and ``frames`` views of empty seabed (30 m off
any pipe). Endpoint error: the distance (m, vehicle frame) between each
detected endpoint and the true visible centre-line endpoint (near with
near, far with far), over frames where both the detector and the truth see
a pipe. Detection rate over frames with a pipe in view; false-positive rate
over empty frames. fps: the detector alone on one thread at 640×480.
Estimator: the 10-minute survey of :func:`torchsub.perception.estimation.lawnmower`.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from torchsub.envs.tasks.pipeline import TRACKS

from torchsub.perception.camera import PinholeCamera
from torchsub.perception.estimation import lawnmower, run_estimator, simulate_sensors
from torchsub.perception.pipeline import detect
from torchsub.perception.render import WATER, render, visible_endpoints

__all__ = ["bench", "detector_bench", "estimator_bench", "random_view"]


def random_view(rng: np.random.Generator, track: np.ndarray):
    seg = rng.integers(0, len(track) - 1)
    a, b = track[seg], track[seg + 1]
    d = b - a
    t = rng.uniform(0.0, 1.0)
    heading = math.atan2(d[1], d[0])
    normal = np.array([-math.sin(heading), math.cos(heading)])
    p = a + t * d + rng.uniform(-0.4, 0.4) * normal
    return (float(p[0]), float(p[1]), heading + rng.uniform(-math.radians(25), math.radians(25)))


def detector_bench(frames: int = 20, altitudes=(1.0, 2.0, 3.0), waters=tuple(WATER), seed: int = 0) -> dict:
    cv2.setNumThreads(1)
    cam = PinholeCamera()
    rng = np.random.default_rng(seed)
    tracks = [np.array(TRACKS[k]) for k in ("analysis", "mirror", "validation")]
    per, det_times = {}, []
    for w in waters:
        for alt in altitudes:
            errs, found, seen = [], 0, 0
            for i in range(frames):
                tr = tracks[i % len(tracks)]
                pose = random_view(rng, tr)
                gt = visible_endpoints(pose, alt, tr, cam)
                img = render(pose, alt, tr, cam, w, marine_snow=20, rng=rng)
                t0 = time.perf_counter()
                d = detect(img, alt, cam)
                det_times.append(time.perf_counter() - t0)
                if gt is None:
                    continue
                seen += 1
                if d.found:
                    found += 1
                    errs += [float(np.linalg.norm(np.array(d.near_body) - gt[0])), float(np.linalg.norm(np.array(d.far_body) - gt[1]))]
            per[f"{w}@{alt:g}m"] = {
                "frames_with_pipe": seen, "detection_rate": found / seen if seen else None,
                "endpoint_error_median_m": float(np.median(errs)) if errs else None,
                "endpoint_error_p95_m": float(np.percentile(errs, 95)) if errs else None,
            }
        fp = 0
        for i in range(frames):
            pose = (rng.uniform(-50, 50), 40.0 + rng.uniform(0, 20), rng.uniform(-math.pi, math.pi))
            img = render(pose, float(rng.choice(altitudes)), tracks[0], cam, w, marine_snow=20, rng=rng)
            fp += int(detect(img, 2.0, cam).found)
        per[f"{w}@empty"] = {"false_positive_rate": fp / frames, "frames": frames}
    t = np.array(det_times)
    return {"per_condition": per, "fps": float(1.0 / np.median(t)), "fps_mean": float(len(t) / t.sum()),
            "frames_per_condition": frames}


def estimator_bench(seconds: float = 600.0, seed: int = 0) -> dict:
    truth = lawnmower(seconds)
    r = run_estimator(truth, simulate_sensors(truth, seed=seed))
    r.pop("track")
    return r


def bench(frames: int = 20, seconds: float = 600.0, seed: int = 0) -> dict:
    """``torchsub perception bench``: the detector on rendered frames and the filter's survey, one summary."""
    if frames < 1 or seconds < 60:
        raise ValueError(f"--frames must be >= 1 and --seconds >= 60, got {frames}, {seconds}")
    start = time.perf_counter()
    det = detector_bench(frames=frames, seed=seed)
    est = estimator_bench(seconds=seconds, seed=seed)
    per = det["per_condition"]

    def pooled(key, cond):
        vals = [v[key] for k, v in per.items() if cond(k) and v.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    return {
        "endpoint_error_median_m": per.get("clear@2m", {}).get("endpoint_error_median_m"),
        "endpoint_error_p95_m": per.get("clear@2m", {}).get("endpoint_error_p95_m"),
        "detection_rate": pooled("detection_rate", lambda k: not k.endswith("empty")),
        "false_positive_rate": pooled("false_positive_rate", lambda k: k.endswith("empty")),
        "fps": round(det["fps"], 1),
        "usbl_rmse_m": round(est["usbl_rmse_m"], 3), "estimate_rmse_m": round(est["estimate_rmse_m"], 3),
        "outliers_rejected": est["outliers_rejected"], "outliers": est["outliers"],
        "note": "endpoint errors at top level: clear water, 2 m altitude; detection/false-positive rates: mean over conditions",
        "per_condition": per, "estimator": est, "wall_time_s": round(time.perf_counter() - start, 1),
    }
