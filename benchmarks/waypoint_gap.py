"""A trained 4-DOF waypoint policy's episode lengths against the vehicle's limits, binned by goal distance.

    python benchmarks/waypoint_gap.py RUN [RUN ...] [--goals 512] [--seed 0] [--iters 300] [--restarts 4] [--shrink 3] [--plot PNG]

On the same ``--goals`` goals (the ``report_code`` preset as the task env
draws them for ``--seed``, the goals of ``waypoint_min_time.py`` and
``waypoint_time_bound.py`` with the same seed), per goal:

* ``bound``: the proven reachability lower bound (``waypoint_time_bound.py``);
* ``optimiser``: the shortest open-loop episode found by ``waypoint_min_time.py``
  (``--iters``, ``--restarts``), without disturbance;
* ``best found``: the shorter of the optimiser's and each policy's own episode
  flown without disturbance (the policy's actions are a feasible open-loop
  sequence too, so this is also an upper bound on the minimum);
* each run's deterministic episode length **with** the identified disturbance (as
  ``torchsub eval`` measures it) and without.

Prints JSON: the means over all goals, per goal-distance bin and per bin of
the goal heading |ψ_g| (successful episodes only for the policies; their
success rate beside), and with ``--plot`` draws both.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from waypoint_min_time import shortest_episodes
from waypoint_time_bound import HEADING_BINS, bin_masks, binned, goals_and_bound

from torchsub import envs


def policy_lengths(run: Path, goals: int, seed: int, disturbance: bool):
    """(length [G] int64, success [G] bool, goal [G, 4]) of a run's deterministic policy, one episode per goal."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchsub.envs.tasks.base import episode_outcomes
    from torchsub.policies.evaluate import run_episodes
    from torchsub.policies.train import build_env, load_run

    cfg, policy, loc, scale = load_run(run)
    if cfg.env.model != "bluerov2_4dof" or cfg.env.preset != "report_code":
        raise SystemExit(f"{run}: a 4-DOF report_code waypoint run is needed, got {cfg.env.model} {cfg.env.preset}")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, disturbance=disturbance))
    env = build_env(cfg, goals, seed, loc, scale, train=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = run_episodes(env, policy)
    return (*episode_outcomes(rollout), rollout["goal"][:, 0].double())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--goals", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--restarts", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--shrink", type=int, default=0, help="waypoint_min_time.py's --shrink rounds")
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    goal, bound, _ = goals_and_bound(args.goals, args.seed, args.max_steps)
    env = envs.make("waypoint", model="bluerov2_4dof", batch_size=[args.goals], preset="report_code",
                    disturbance=False, seed=args.seed)
    optimiser = shortest_episodes(env, args.iters, args.max_steps, args.seed, args.restarts, args.shrink)
    d0 = goal[:, :3].norm(dim=-1)
    turn = goal[:, 3].abs()

    def by(values):
        return {"by_distance": binned(values, d0), "by_heading": binned(values, turn, HEADING_BINS, "rad")}

    best = optimiser.clone()
    out = {"goals": args.goals, "seed": args.seed, "iters": args.iters, "restarts": args.restarts, "shrink": args.shrink,
           "goals_per_bin": {k: int(m.sum()) for k, m in bin_masks(d0).items()},
           "bound": {"mean": round(float(bound["bound"].double().mean()), 2), **by(bound["bound"])},
           "runs": {}}
    curves = {}
    for run in args.runs:
        row = {}
        for disturbance in (True, False):
            length, success, g = policy_lengths(run, args.goals, args.seed, disturbance)
            if not torch.allclose(g, goal):
                raise RuntimeError("the policy's env drew other goals than the bound's (same seed expected)")
            key = "disturbance" if disturbance else "no_disturbance"
            ok = success.bool()
            row[key] = {"success_rate": round(float(ok.double().mean()), 4),
                        "mean_length_successful": round(float(length[ok].double().mean()), 2),
                        **by(torch.where(ok, length.double(), torch.nan))}
            if disturbance:
                gap = by(torch.where(ok, (length - optimiser).double(), torch.nan))
                row[key].update({f"gap_to_optimiser_{k}": v for k, v in gap.items()})
                curves[str(run)] = row[key]
            else:
                best = torch.where(ok & (length < best), length, best)
        out["runs"][str(run)] = row
    found = optimiser <= args.max_steps
    out["optimiser"] = {"found": int(found.sum()), "mean": round(float(optimiser[found].double().mean()), 2),
                        **by(torch.where(found, optimiser.double(), torch.nan))}
    out["best_found"] = {"mean": round(float(best[found].double().mean()), 2), **by(torch.where(found, best.double(), torch.nan)),
                         "goals_shortened_by_a_policy": int((best < optimiser).sum())}
    out["wall_time_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps(out, indent=2))
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        for ax, key, xlabel in zip(axes, ("by_distance", "by_heading"), ("goal distance", "goal heading |ψ_g|")):
            labels = list(out["bound"][key])
            x = range(len(labels))
            ax.plot(x, list(out["bound"][key].values()), "k--", marker="v", label="proven lower bound")
            ax.plot(x, list(out["best_found"][key].values()), "k-", marker="^", label="shortest found (no disturbance)")
            for name, curve in curves.items():
                ax.plot(x, list(curve[key].values()), marker="o", label=f"{Path(name).name} (disturbance, successful)")
            ax.set_xticks(list(x), labels)
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("episode length (steps of 0.1 s)")
        axes[0].legend(fontsize=8)
        fig.suptitle(f"4-DOF report_code, {args.goals} goals (seed {args.seed})")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        plt.close(fig)


if __name__ == "__main__":
    main()
