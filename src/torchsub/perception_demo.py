"""``torchsub perception demo``: a rendered flight along a pipeline with detections, and the filter's plot.

* ``strip.png``: frames of a flight along the ``analysis`` track (the
  heuristic supervisor flying the paper's AUV at ``altitude``), every
  ``every``-th decision side by side; on each the detected endpoints (circles:
  red near, yellow far) and fitted centre-line (green), and the true visible
  endpoints (crosses); ``flight.avi`` (MJPG) holds every frame.
* ``estimate.png``: a 10-minute survey: true path, raw USBL fixes (outliers
  marked) and the EKF estimate, plus the horizontal error over time.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from torchsub.perception.camera import PinholeCamera
from torchsub.perception.pipeline import detect, draw_detection
from torchsub.perception.render import render, visible_endpoints

__all__ = ["flight_strip", "estimate_plot"]


def flight_strip(out_dir: Path, water: str = "clear", altitude: float = 2.0, decisions: int = 20, every: int = 4,
                 seed: int = 0) -> dict:
    """Fly the heuristic along the analysis track, render and detect every decision; write strip.png and flight.avi."""
    import torch

    from torchsub.envs.tasks.pipeline import TRACKS, PipelineEnv

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cam = PinholeCamera()
    track = np.array(TRACKS["analysis"])
    env = PipelineEnv([1], track="analysis", start_noise=0.0, seed=seed, max_steps=decisions, dtype=torch.float64)
    td = env.reset()
    rng = np.random.default_rng(seed)
    frames, errors, found = [], [], 0
    video = cv2.VideoWriter(str(out_dir / "flight.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 2.0, (cam.width, cam.height))
    for k in range(decisions):
        pose = td["state"][0, 0:3].tolist()
        img = render(pose, altitude, track, cam, water, marine_snow=20, rng=rng)
        det = detect(img, altitude, cam)
        gt = visible_endpoints(pose, altitude, track, cam)
        if det.found and gt is not None:
            found += 1
            errors += [float(np.linalg.norm(np.array(det.near_body) - gt[0])), float(np.linalg.norm(np.array(det.far_body) - gt[1]))]
        frame = draw_detection(img, det, gt, cam, altitude, f"t={k} s {water} {altitude:g} m")
        video.write(frame)
        if k % every == 0:
            frames.append(frame)
        td["action"] = td["supervisor_action"] / (math.pi / 2)
        td = env.step(td)["next"]
        if bool(td["done"]):
            break
    video.release()
    h = cam.height // 2
    tiles = [cv2.resize(f, (cam.width // 2, h), interpolation=cv2.INTER_AREA) for f in frames]
    strip = np.concatenate(tiles, 1)
    cv2.imwrite(str(out_dir / "strip.png"), strip)
    return {"strip": str(out_dir / "strip.png"), "video": str(out_dir / "flight.avi"), "frames": k + 1,
            "detected": found, "endpoint_error_median_m": float(np.median(errors)) if errors else None}


def estimate_plot(out_dir: Path, seconds: float = 600.0, seed: int = 0) -> dict:
    """The survey of :func:`torchsub.perception.estimation.lawnmower`: truth, raw USBL, estimate -> estimate.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchsub.perception.estimation import lawnmower, run_estimator, simulate_sensors

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    truth = lawnmower(seconds)
    sensors = simulate_sensors(truth, seed=seed)
    r = run_estimator(truth, sensors)
    fixes = np.array([u[2] for u in sensors["usbl"]])
    outl = np.array([u[4] for u in sensors["usbl"]])
    fig, ax = plt.subplots(1, 2, figsize=(13, 5.5))
    a = ax[0]
    a.plot(fixes[~outl, 1], fixes[~outl, 0], ".", ms=3, color="0.6", label="raw USBL fixes")
    a.plot(fixes[outl, 1], fixes[outl, 0], "rx", ms=7, label="planted 20 m outliers")
    a.plot(truth["pos"][:, 1], truth["pos"][:, 0], "k-", lw=1.5, label="truth")
    a.plot(r["track"]["pos"][:, 1], r["track"]["pos"][:, 0], "-", color="tab:blue", lw=1, label="EKF estimate")
    a.set_xlabel("east (m)")
    a.set_ylabel("north (m)")
    a.set_aspect("equal", adjustable="datalim")
    a.legend(fontsize=8)
    a.set_title(f"survey {seconds:g} s: USBL RMSE {r['usbl_rmse_m']:.2f} m, estimate {r['estimate_rmse_m']:.2f} m")
    a = ax[1]
    t = r["track"]["t"]
    idx = np.clip(np.searchsorted(truth["t"], t), 0, len(truth["t"]) - 1)
    a.plot(t, np.linalg.norm(r["track"]["pos"][:, :2] - truth["pos"][idx, :2], axis=1), lw=0.8, label="estimate error")
    fix_t = np.array([u[1] for u in sensors["usbl"]])
    fidx = np.clip(np.searchsorted(truth["t"], fix_t), 0, len(truth["t"]) - 1)
    a.plot(fix_t, np.linalg.norm(fixes[:, :2] - truth["pos"][fidx, :2], axis=1), ".", ms=2, color="0.6", label="raw fix error")
    a.set_ylim(0, 25)
    a.set_xlabel("time (s)")
    a.set_ylabel("horizontal error (m)")
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "estimate.png", dpi=110)
    plt.close(fig)
    r.pop("track")
    return {"plot": str(out_dir / "estimate.png"), **{k: r[k] for k in ("usbl_rmse_m", "estimate_rmse_m", "outliers", "outliers_rejected")}}
