"""Plots people would rather look at than read: evaluation trajectories."""

from __future__ import annotations

import math
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from torchsub.envs.tasks.base import episode_outcomes  # noqa: E402

__all__ = ["plot_waypoint_trajectories", "plot_learning_curve", "plot_tracking", "plot_hydrobatics", "save_figure"]


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` (PNG) atomically, creating its folder; close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_learning_curve(rows: list[dict], path: str | os.PathLike, title: str = "") -> Path:
    """Training success rate, episode return and length vs frames (from progress.csv rows)."""
    path = Path(path)
    frames = [r["frames"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, key, label in zip(axes, ("train/success_rate", "train/episode_return", "train/episode_length"),
                              ("success rate", "episode return (raw reward)", "episode length (steps)")):
        ax.plot(frames, [r.get(key, float("nan")) for r in rows], label="training (exploring)")
        eval_key = {"train/success_rate": "eval/success_rate", "train/episode_length": "eval/mean_length"}.get(key)
        points = [(r["frames"], r[eval_key]) for r in rows if eval_key and _finite(r.get(eval_key))]
        if points:  # the deterministic evaluations during training (--eval-every)
            ax.plot(*zip(*points), "k--o", ms=3, label="deterministic evaluation")
            ax.legend()
        ax.set_xlabel("frames"), ax.set_ylabel(label), ax.grid(alpha=0.3)
    fig.suptitle(title or "learning curve")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_waypoint_trajectories(rollout: TensorDictBase, model, path: str | os.PathLike, max_episodes: int = 12, title: str = "") -> Path:
    """3-D paths (start, goal, final heading) of the first episodes of a ``[B, T]`` rollout.

    Writes a PNG with a 3-D view and a top view (heading arrows at start, goal
    and end). Steps after an episode's first ``done`` are not drawn.
    """
    path = Path(path)
    rollout = rollout.cpu()
    n = min(max_episodes, rollout.shape[0])
    length, success = episode_outcomes(rollout)
    first = length - 1
    states = torch.cat((rollout["state"][:, :1], rollout["next", "state"]), 1)  # [B, T+1, n]
    goal = rollout["goal"][:, 0]
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    colors = plt.cm.tab20.colors
    for i in range(n):
        k = int(first[i]) + 2
        pos = model.position(states[i, :k]).double().numpy()
        yaw = model.yaw(states[i, :k]).double().numpy()
        c = colors[i % len(colors)]
        ls = "-" if bool(success[i]) else "--"
        ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], ls, color=c)
        ax3.scatter(*goal[i, :3].double().numpy(), marker="*", s=80, color=c)
        ax2.plot(pos[:, 0], pos[:, 1], ls, color=c)
        g = goal[i].double().numpy()
        ax2.quiver(g[0], g[1], torch.cos(torch.tensor(g[3])), torch.sin(torch.tensor(g[3])), color=c, scale=18, width=0.004)
        ax2.quiver(pos[-1, 0], pos[-1, 1], torch.cos(torch.tensor(yaw[-1])), torch.sin(torch.tensor(yaw[-1])),
                   color=c, scale=18, width=0.004, alpha=0.5)
    ax3.set_xlabel("x [m]"), ax3.set_ylabel("y [m]"), ax3.set_zlabel(f"z [m] ({model.vertical})")
    ax2.set_xlabel("x [m]"), ax2.set_ylabel("y [m]"), ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_title("top view (solid: success, dashed: failure)\narrows: goal heading and final heading", fontsize=10)
    fig.suptitle(title or f"{n} evaluation episodes on {model.name}")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_tracking(shapes: dict, out: Path, title: str = "") -> Path:
    """Top view and 3-D of each controller's path against the reference, one column per shape.

    ``shapes[name] = {"reference": [N, 3] NED, "paths": {controller: [T, 3] NED}}`` (m).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(shapes)
    fig = plt.figure(figsize=(4.2 * n, 8))
    colours = {"policy": "tab:blue", "los": "tab:orange", "report_pid": "tab:green"}
    for j, (shape, d) in enumerate(shapes.items()):
        ref = d["reference"]
        top = fig.add_subplot(2, n, j + 1)
        top.plot(ref[:, 1], ref[:, 0], "k--", lw=1.5, label="reference")
        for name, p in d["paths"].items():
            top.plot(p[:, 1], p[:, 0], lw=1.1, color=colours.get(name), label=name)
        top.set_aspect("equal", adjustable="datalim")
        top.set_xlabel("east (m)")
        top.set_ylabel("north (m)")
        top.set_title(shape)
        if j == 0:
            top.legend(fontsize=8)
        ax = fig.add_subplot(2, n, n + j + 1, projection="3d")
        ax.plot(ref[:, 1], ref[:, 0], ref[:, 2], "k--", lw=1.2)
        for name, p in d["paths"].items():
            ax.plot(p[:, 1], p[:, 0], p[:, 2], lw=1.0, color=colours.get(name))
        ax.invert_zaxis()
        ax.set_xlabel("east")
        ax.set_ylabel("north")
        ax.set_zlabel("down (m)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return Path(out)


def plot_hydrobatics(manoeuvres: dict, out: Path, title: str = "", limit_m: float = 0.5) -> Path:
    """One row per manoeuvre: revolution, attitude, drift vs time, and a 3-D filmstrip of the policy's attitude.

    ``manoeuvres[name] = {controller: {"t": [T] s, "twist": [T] rad, "reference": [T] rad,
    "tilt": [T] rad, "attitude_error": [T] rad, "drift": [T] m, "rotmat": [T, 3, 3] body->NED}}``.
    The filmstrip draws the body axes (x forward red, y starboard green, z down
    blue) of the first controller every 0.3 s, spaced along the time axis.
    """
    import numpy as np

    n = len(manoeuvres)
    fig = plt.figure(figsize=(20, 3.8 * n))
    grid = fig.add_gridspec(n, 4, width_ratios=[1, 1, 1, 1.6])
    colours = {"policy": "tab:blue", "attitude_pd": "tab:orange"}
    for i, (name, runs) in enumerate(manoeuvres.items()):
        axes = [fig.add_subplot(grid[i, k]) for k in range(3)]
        for ctrl, d in runs.items():
            c = colours.get(ctrl)
            axes[0].plot(d["t"], np.degrees(d["twist"]), color=c, label=ctrl)
            axes[1].plot(d["t"], np.degrees(d["tilt"]), color=c, label=f"{ctrl}: tilt")
            axes[1].plot(d["t"], np.degrees(d["attitude_error"]), color=c, ls=":", label=f"{ctrl}: reference error")
            axes[2].plot(d["t"], d["drift"], color=c, label=ctrl)
        first = next(iter(runs.values()))
        axes[0].plot(first["t"], np.degrees(first["reference"]), "k--", lw=1, label="reference")
        axes[0].set_ylabel(f"{name}: rotation about the axis (°)")
        axes[1].set_ylabel("angle (°)")
        axes[2].axhline(limit_m, color="r", lw=0.8, ls="--", label=f"{limit_m} m limit")
        axes[2].set_ylabel("position drift (m)")
        for ax in axes:
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        film = fig.add_subplot(grid[i, 3], projection="3d")
        d = first
        step = max(1, int(round(0.3 / max(float(d["t"][1] - d["t"][0]), 1e-6)))) if len(d["t"]) > 1 else 1
        for k in range(0, len(d["t"]), step):
            R = d["rotmat"][k]
            origin = np.array([0.0, float(d["t"][k]), 0.0])  # spaced along "east" by time
            for j, col in enumerate(("r", "g", "b")):
                tip = origin + 0.35 * R[:, j]
                film.plot([origin[1], tip[1]], [origin[0], tip[0]], [origin[2], tip[2]], color=col, lw=1.5)
        film.set_xlabel("time (s) →")
        film.set_ylabel("north")
        film.set_zlabel("down")
        film.invert_zaxis()
        film.set_title(f"{next(iter(runs))}: body axes every {step * (float(d['t'][1] - d['t'][0]) if len(d['t']) > 1 else 0):.1f} s",
                       fontsize=8)
        film.set_box_aspect((max(float(d["t"][-1]), 1.0), 0.8, 0.8), zoom=1.25)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, Path(out))
