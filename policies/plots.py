"""Plots people would rather look at than read: evaluation trajectories."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

__all__ = ["plot_waypoint_trajectories", "plot_learning_curve"]


def _save(fig, path: Path) -> Path:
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
        ax.plot(frames, [r.get(key, float("nan")) for r in rows])
        ax.set_xlabel("frames"), ax.set_ylabel(label), ax.grid(alpha=0.3)
    fig.suptitle(title or "learning curve")
    fig.tight_layout()
    return _save(fig, path)


def plot_waypoint_trajectories(rollout: TensorDictBase, model, path: str | os.PathLike, max_episodes: int = 12, title: str = "") -> Path:
    """3-D paths (start, goal, final heading) of the first episodes of a ``[B, T]`` rollout.

    Writes a PNG with a 3-D view and a top view (heading arrows at start, goal
    and end). Steps after an episode's first ``done`` are not drawn.
    """
    path = Path(path)
    done = rollout["next", "done"].squeeze(-1)
    B, T = done.shape
    n = min(max_episodes, B)
    rollout = rollout.cpu()
    done = done.cpu()
    first = torch.where(done.any(-1), done.float().argmax(-1), torch.full((B,), T - 1))
    states = torch.cat((rollout["state"][:, :1], rollout["next", "state"]), 1)  # [B, T+1, n]
    goal = rollout["goal"][:, 0]
    success = rollout["next", "success"].squeeze(-1).gather(-1, first.unsqueeze(-1)).squeeze(-1)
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
    return _save(fig, path)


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
