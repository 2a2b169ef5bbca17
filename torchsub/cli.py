"""``torchsub``: one console command, typed subcommands (tyro).

* ``torchsub envs``: the registry as JSON.
* ``torchsub rollout``: a classic controller (or random/zero actions) on a
  batch of episodes, evaluation JSON.
* ``torchsub train <task> --algo ... --out DIR``: train, write the run
  directory, print the final evaluation JSON with the training wall time.
* ``torchsub eval <run-dir>``: deterministic evaluation (and baselines on the
  same episodes) as JSON.
* ``torchsub plot <run-dir>``: trajectories of evaluation episodes and the
  learning curve as PNG.
"""

from __future__ import annotations

import os

# stdout carries the commands' JSON; TorchRL's own log lines go to stderr
os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")

import json  # noqa: E402
import sys
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Literal, Optional  # noqa: E402

import tyro  # noqa: E402

from policies.configs import EnvConfig, TrainConfig  # noqa: E402


def _threads(n: int) -> None:
    import torch

    if n < 1:
        raise ValueError(f"--threads must be >= 1, got {n}")
    torch.set_num_threads(n)


def envs_cmd() -> None:
    """Print the registry (tasks, models, presets, rewards, Gymnasium ids) as JSON."""
    import envs
    import envs.gym
    from envs.tasks.waypoint import PRESETS, REWARDS

    print(json.dumps({
        "tasks": envs.list_tasks(), "models": envs.list_models(),
        "presets": sorted(PRESETS), "rewards": sorted(REWARDS), "gymnasium_ids": sorted(envs.gym.GYM_IDS),
    }, indent=2))


def _baseline_policy(name: str, env):
    import torch
    from torchrl.envs.utils import RandomPolicy

    from policies import make_baseline

    if name == "random":
        return RandomPolicy(env.action_spec)
    if name == "zero":
        return lambda td: td.set("action", torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype, device=env.device))
    return make_baseline(name, env.model)


def rollout_cmd(
    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = EnvConfig(),
    controller: Literal["report_pid", "random", "zero"] = "report_pid",
    episodes: int = 1000,
    seed: int = 0,
    threads: int = 1,
    plot: Optional[Path] = None,
) -> None:
    """Run a controller for one episode per batch element; print the evaluation JSON.

    Args:
        env: task and vehicle options.
        controller: 'report_pid' (the report's PID baseline), 'random' or 'zero' actions.
        episodes: number of episodes (all run as one batch).
        seed: seed of the env generator (and of the random controller).
        threads: torch CPU threads (set on purpose: the default count is 5-25x slower for small work on 2 cores).
        plot: write a trajectory PNG of the first episodes here.
    """
    import torch

    from policies.evaluate import episode_metrics, run_episodes

    _threads(threads)
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    start = time.perf_counter()
    e = env.make(episodes, seed)
    torch.manual_seed(seed)
    rollout = run_episodes(e, _baseline_policy(controller, e))
    metrics = episode_metrics(rollout)
    metrics.update(controller=controller, task=env.task, model=env.model, preset=env.preset,
                   reward=e.reward_name, seed=seed, wall_time_s=round(time.perf_counter() - start, 3))
    if env.model == "bluerov2_6dof":
        metrics["frame"] = e.model.frame
    else:
        metrics["disturbance"] = e.model.disturbance
    if plot is not None:
        from policies.plots import plot_waypoint_trajectories

        metrics["plot"] = str(plot_waypoint_trajectories(rollout, e.model, plot, title=f"{controller} on {env.model} ({env.preset})"))
    print(json.dumps(metrics, indent=2))


def train_cmd(
    task: tyro.conf.Positional[Literal["waypoint"]],
    out: Path,
    cfg: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig(),
    resume: bool = False,
    quiet: bool = False,
) -> None:
    """Train a policy; write the run directory; print the final evaluation JSON.

    Args:
        task: task name.
        out: run directory (created; must not hold a run unless --resume).
        cfg: the experiment (algorithm, frames, env, network, per-algorithm settings).
        resume: continue the run in --out from its last checkpoint (the saved config is used; --frames may be raised).
        quiet: no progress bar.
    """
    import dataclasses

    from policies.train import train

    start = time.perf_counter()
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, task=task))
    metrics = train(cfg, out, resume=resume, progress=not quiet)
    metrics["run_dir"] = str(out)
    metrics["wall_time_s"] = round(time.perf_counter() - start, 2)  # training + evaluation + set-up
    print(json.dumps(metrics, indent=2))


def eval_cmd(
    run: tyro.conf.Positional[Path],
    episodes: int = 1000,
    seed: int = 12345,
    baselines: tuple[Literal["report_pid"], ...] = (),
    preset: Optional[Literal["report", "report_code"]] = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    threads: int = 1,
) -> None:
    """Evaluate a run's deterministic policy over N episodes (one batch); baselines on the same episodes.

    Args:
        run: a run directory written by `torchsub train`.
        episodes: number of evaluation episodes.
        seed: env seed: the same seed gives the same goals (and disturbances) to every controller.
        baselines: classic controllers to evaluate on the same episodes.
        preset: evaluate on another goal preset than the run was trained on.
        json_output: print one JSON object (otherwise a short summary).
        threads: torch CPU threads.
    """
    import dataclasses

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from policies.evaluate import episode_metrics, run_episodes
    from policies.train import RunDirError, build_env, load_run

    _threads(threads)
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if run.is_file():
        raise RunDirError(f"{run} is a file: evaluating exported policy files arrives with the deployment issue; pass a run directory")
    cfg, actor, loc, scale = load_run(run)
    if preset is not None:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, preset=preset))
    start = time.perf_counter()
    env = build_env(cfg, episodes, seed, loc, scale, train=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        result = episode_metrics(run_episodes(env, actor))
    result.update(policy=f"{cfg.algo} ({run})", deterministic=True, model=cfg.env.model, preset=cfg.env.preset, seed=seed,
                  wall_time_s=round(time.perf_counter() - start, 3))
    if baselines:
        result["baselines"] = {}
        for name in baselines:
            benv = cfg.env.make(episodes, seed)  # same seed: same goals and disturbance draws
            result["baselines"][name] = episode_metrics(run_episodes(benv, _baseline_policy(name, benv)))
    if json_output:
        print(json.dumps(result, indent=2))
    else:
        rows = [("policy", result)] + list(result.get("baselines", {}).items())
        for name, m in rows:
            print(f"{name:>10}: success {m['success_rate']:.1%} (position only {m['success_rate_position_only']:.1%}), "
                  f"return {m['mean_return']:.1f} ± {m['std_return']:.1f}, length {m['mean_length']:.2f} ± {m['std_length']:.2f}"
                  f" over {m['episodes']} episodes")


def plot_cmd(run: tyro.conf.Positional[Path], episodes: int = 12, seed: int = 12345) -> None:
    """Render evaluation trajectories (3-D path, goal, heading) and the learning curve of a run as PNG.

    Args:
        run: a run directory written by `torchsub train`.
        episodes: evaluation episodes to draw.
        seed: env seed of those episodes.
    """
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from policies.evaluate import run_episodes
    from policies.plots import plot_learning_curve, plot_waypoint_trajectories
    from policies.train import build_env, load_run, read_progress

    torch.set_num_threads(1)
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    cfg, actor, loc, scale = load_run(run)
    env = build_env(cfg, episodes, seed, loc, scale, train=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = run_episodes(env, actor)
    paths = {"trajectories": str(plot_waypoint_trajectories(rollout, env.base_env.model, run / "trajectories.png",
                                                            max_episodes=episodes, title=f"{cfg.algo} on {cfg.env.model} ({cfg.env.preset})"))}
    rows = read_progress(run / "progress.csv")
    if rows:
        paths["learning_curve"] = str(plot_learning_curve(rows, run / "learning_curve.png", title=f"{cfg.algo} on {cfg.env.model} ({cfg.env.preset})"))
    print(json.dumps(paths, indent=2))


def main(argv: list[str] | None = None) -> None:
    commands = {
        "envs": envs_cmd,
        "rollout": rollout_cmd,
        "train": train_cmd,
        "eval": eval_cmd,
        "plot": plot_cmd,
    }
    try:
        tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="torchsub")
    except (ValueError, FileNotFoundError) as exc:  # bad values, missing runs: one clear line, not a traceback
        print(f"torchsub: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
