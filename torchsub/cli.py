"""``torchsub``: one console command, typed subcommands (tyro).

``torchsub envs`` lists the registry; ``torchsub rollout`` runs a controller
on a task over a batch of episodes and prints its evaluation as JSON.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro


@dataclasses.dataclass(frozen=True)
class EnvOptions:
    """Task and vehicle options shared by the subcommands."""

    task: Literal["waypoint"] = "waypoint"
    """task name (envs.list_tasks())"""
    model: Literal["bluerov2_4dof", "bluerov2_6dof"] = "bluerov2_4dof"
    """vehicle model (envs.list_models())"""
    preset: Literal["report", "report_code"] = "report_code"
    """goal sampling: 'report' (the report's text) or 'report_code' (its code, where its results table came from)"""
    reward: Optional[Literal["l2", "exponential", "progress", "report_code"]] = None
    """reward function; default the preset's"""
    frame: Optional[Literal["vectored", "vectored_6dof"]] = None
    """6-DOF only: thruster frame, standard 'vectored' (6, default) or Heavy 'vectored_6dof' (8)"""
    disturbance: Optional[bool] = None
    """4-DOF only: draw the identified per-step disturbance (default True)"""
    device: str = "cpu"
    """torch device, e.g. cpu or cuda"""
    threads: int = 1
    """torch CPU threads (set on purpose: the default count is 5-25x slower for small work on 2 cores)"""

    def make(self, batch_size: int, seed: int):
        import torch

        import envs

        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        torch.set_num_threads(self.threads)
        if self.model == "bluerov2_6dof":
            if self.disturbance is not None:
                raise ValueError("--disturbance applies to bluerov2_4dof only (the 6-DOF model takes --current in Python)")
            model_opts = {"frame": self.frame or "vectored"}
        else:
            if self.frame is not None:
                raise ValueError(f"--frame applies to bluerov2_6dof only, not {self.model}")
            model_opts = {"disturbance": True if self.disturbance is None else self.disturbance}
        return envs.make(
            self.task, model=self.model, batch_size=[batch_size], device=self.device,
            preset=self.preset, reward=self.reward, seed=seed, **model_opts,
        )


def envs_cmd() -> None:
    """Print the registry (tasks, models, presets, rewards, Gymnasium ids) as JSON."""
    import envs
    import envs.gym
    from envs.tasks.waypoint import PRESETS, REWARDS

    print(json.dumps({
        "tasks": envs.list_tasks(), "models": envs.list_models(),
        "presets": sorted(PRESETS), "rewards": sorted(REWARDS), "gymnasium_ids": sorted(envs.gym.GYM_IDS),
    }, indent=2))


def rollout_cmd(
    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = EnvOptions(),
    controller: Literal["report_pid", "random", "zero"] = "report_pid",
    episodes: int = 1000,
    seed: int = 0,
    plot: Optional[Path] = None,
) -> None:
    """Run a controller for one episode per batch element; print the evaluation JSON.

    Args:
        env: task and vehicle options.
        controller: 'report_pid' (the report's PID baseline), 'random' or 'zero' actions.
        episodes: number of episodes (all run as one batch).
        seed: seed of the env generator.
        plot: write a trajectory PNG of the first episodes here.
    """
    import torch
    from torchrl.envs.utils import RandomPolicy

    from policies import make_baseline
    from policies.evaluate import episode_metrics, run_episodes

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    start = time.perf_counter()
    e = env.make(episodes, seed)
    if controller == "random":
        torch.manual_seed(seed)
        policy = RandomPolicy(e.action_spec)
    elif controller == "zero":
        def policy(td):
            return td.set("action", torch.zeros(e.action_spec.shape, dtype=e.action_spec.dtype, device=e.device))
    else:
        policy = make_baseline(controller, e.model)
    rollout = run_episodes(e, policy)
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


def main(argv: list[str] | None = None) -> None:
    commands = {
        "envs": envs_cmd,
        "rollout": rollout_cmd,
    }
    try:
        tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="torchsub")
    except ValueError as exc:  # bad option values: one clear line, not a traceback
        print(f"torchsub: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
