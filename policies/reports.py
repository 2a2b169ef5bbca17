"""What a run directory written by ``torchsub train`` gives: its evaluation (:func:`evaluate_run`) and its
pictures (each task's plot, :data:`PLOTS`, and :func:`plot_run`).

Every plot function returns ``{name: path}`` of the PNG files it wrote.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .evaluate import run_episodes

__all__ = ["evaluate_run", "plot_run", "plot_waypoint_run", "plot_tracking_run", "plot_hydrobatics_run", "plot_learning_curve_only"]


def _learning_curve(run: Path, title: str) -> dict:
    from .plots import plot_learning_curve
    from .train import read_progress

    rows = read_progress(run / "progress.csv")
    return {"learning_curve": str(plot_learning_curve(rows, run / "learning_curve.png", title=title))} if rows else {}


def _one_episode(cfg, controller: str, seed: int, actor, loc, scale):
    """One deterministic episode of ``controller`` ('policy' or a baseline name) on ``cfg``'s env: ``(rollout, base env, length)``."""
    from .baselines import make_controller
    from .train import build_env

    if controller == "policy":
        env = build_env(cfg, 1, seed, loc, scale, train=False)
        base, pol = env.base_env, actor
    else:
        env = base = cfg.env.make(1, seed)
        pol = make_controller(controller, env)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        r = run_episodes(env, pol)
    done = r["next", "done"][0, :, 0]
    end = int(done.float().argmax()) + 1 if bool(done.any()) else done.shape[0]
    return r, base, end


def plot_waypoint_run(run: Path, cfg, actor, loc, scale, seed: int, episodes: int) -> dict:
    """``episodes`` evaluation paths (3-D path, goal, heading) -> trajectories.png (+ the learning curve)."""
    from .plots import plot_waypoint_trajectories
    from .train import build_env

    env = build_env(cfg, episodes, seed, loc, scale, train=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = run_episodes(env, actor)
    title = f"{cfg.algo} on {cfg.env.model} ({cfg.env.preset})"
    return {"trajectories": str(plot_waypoint_trajectories(rollout, env.base_env.model, run / "trajectories.png",
                                                            max_episodes=episodes, title=title)),
            **_learning_curve(run, title)}


def plot_tracking_run(run: Path, cfg, actor, loc, scale, seed: int, episodes: int) -> dict:
    """One episode per shape for the policy and both classic trackers -> tracking.png (+ the learning curve)."""
    from .plots import plot_tracking

    shapes = {}
    for shape in ("line", "square", "lemniscate", "helix"):
        c = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, shapes=shape))
        paths = {}
        for name in ("policy", "los", "report_pid"):
            r, base, end = _one_episode(c, name, seed, actor, loc, scale)
            states = torch.cat((r["state"][0, :1], r["next", "state"][0, :end]))
            paths[name] = base.model.navigation(states)["position_ned"].numpy()
        ref = base.ref_ned[0, : int(base.ref_len[0])].numpy()
        shapes[shape] = {"reference": ref, "paths": paths}
    title = (f"{cfg.algo} tracking on {cfg.env.model} (current ±{cfg.env.current_max} m/s, "
             f"±{cfg.env.randomise:.0%} parameters)")
    return {"tracking": str(plot_tracking(shapes, run / "tracking.png", title=title)),
            **_learning_curve(run, f"{cfg.algo} tracking")}


def plot_hydrobatics_run(run: Path, cfg, actor, loc, scale, seed: int, episodes: int) -> dict:
    """One episode per manoeuvre for the policy and the attitude PD (pilot axes only) -> hydrobatics.png."""
    from torchsub.envs.gnc import quat_to_rotmat

    from .plots import plot_hydrobatics

    names = (cfg.env.manoeuvres or "roll,yaw").split(",")
    controllers = ["policy"] + (["attitude_pd"] if (cfg.env.action_mode or "pilot") == "pilot" else [])
    panels = {}
    for name in names:
        c = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, manoeuvres=name))
        panels[name] = {}
        for ctrl in controllers:
            r, base, end = _one_episode(c, ctrl, seed, actor, loc, scale)
            nxt = r["next"][0, :end]
            t = (nxt["step_count"][:, 0].double() * base.model.dt)
            theta, _ = base.reference(t.to(base.dtype_), r["rate"][0, :end, 0])
            panels[name][ctrl] = {"t": t.numpy(), "twist": nxt["twist"][:, 0].numpy(), "reference": theta.numpy(),
                                  "tilt": nxt["tilt"][:, 0].numpy(), "attitude_error": nxt["attitude_error"][:, 0].numpy(),
                                  "drift": nxt["drift"][:, 0].numpy(), "rotmat": quat_to_rotmat(nxt["state"][:, 3:7]).numpy()}
    title = (f"{cfg.algo} hydrobatics, Heavy BlueROV2 ({cfg.env.action_mode or 'pilot'} actions, "
             f"current ±{cfg.env.current_max} m/s, ±{cfg.env.randomise:.0%} parameters)")
    return {"hydrobatics": str(plot_hydrobatics(panels, run / "hydrobatics.png", title=title)),
            **_learning_curve(run, f"{cfg.algo} hydrobatics")}


def plot_learning_curve_only(run: Path, cfg, actor, loc, scale, seed: int, episodes: int) -> dict:
    """The learning curve (pipeline runs: their paths are drawn by ``torchsub paper``)."""
    out = _learning_curve(run, f"{cfg.algo} on {cfg.env.task}")
    if not out:
        raise ValueError(f"{run} has no progress.csv to plot")
    return out


def plot_run(run: Path, episodes: int = 12, seed: int = 12345) -> dict:
    """The registry's plot of a run directory written by ``torchsub train``."""
    from .train import load_run

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    cfg, actor, loc, scale = load_run(run)
    return PLOTS.get(cfg.env.task, plot_learning_curve_only)(Path(run), cfg, actor, loc, scale, seed, episodes)


#: task -> its runs' plot ``(run dir, cfg, actor, loc, scale, seed, episodes) -> {name: png path}``; a task
#: without one gets its learning curve
PLOTS = {"waypoint": plot_waypoint_run, "tracking": plot_tracking_run, "hydrobatics": plot_hydrobatics_run}


def evaluate_run(run, *, episodes: int = 1000, seed: int = 12345, baselines=(), trajectory: str | None = None,
                 **overrides) -> dict:
    """:func:`evaluate_policy` of a run directory written by ``torchsub train`` (overrides: :func:`eval_setup`)."""
    import dataclasses

    from .evaluate import eval_setup, evaluate_policy
    from .train import build_env, load_run

    cfg, policy, loc, scale = load_run(run)
    env_cfg, baselines = eval_setup(cfg.env, episodes=episodes, baselines=baselines, trajectory=trajectory, **overrides)
    cfg = dataclasses.replace(cfg, env=env_cfg)
    env = build_env(cfg, episodes, seed, loc, scale, train=False)
    return evaluate_policy(env, cfg.env, policy, f"{cfg.algo} ({run})", episodes=episodes, seed=seed,
                           baselines=baselines, trajectory=trajectory)
