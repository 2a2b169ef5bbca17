"""Sweep training settings on a task: time to a success level, and the final deterministic evaluation.

    python benchmarks/train_sweep.py --algo sac --frames 600000 \\
        --grid sac.n_steps=1,5 sac.updates_per_batch=2,4 [--seeds 0,1] [--set env.frame=vectored_6dof ...]
    python benchmarks/train_sweep.py --algo ppo --frames 3000000 --eval-every 262144 \\
        --set env.preset=report --grid ppo.gamma=0.98,0.99

Each combination of the ``--grid`` values (dotted ``TrainConfig`` field
names, as the CLI's flags but with underscores) is one ``torchsub train``
run through :func:`torchsub.policies.train.train`, one after another (runs side by
side on this 2-core machine would time each other), one torch thread, with
a deterministic evaluation every ``--eval-every`` frames on the same 256
goals. For each run it prints one JSON line: the settings, the frames and
training seconds at which that evaluation first reached ``--level``
(None if never), and the final 1000-episode evaluation. It runs exactly
what ``torchsub train ... --eval-every N`` runs (docs/results/waypoint.md's
"Off-policy learning" and "Time-optimal waypoints" rows), for many settings in one command,
for any algorithm (``benchmarks/ppo_sweep.py`` is the earlier PPO-only sweep
that chose the 4-DOF PPO defaults, kept as it was run).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import tempfile
from pathlib import Path

from torchsub.policies.configs import ALGOS, EnvConfig, TrainConfig
from torchsub.policies.train import read_progress, train


def _parse_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def with_setting(cfg: TrainConfig, dotted: str, value) -> TrainConfig:
    """``cfg`` with one (possibly nested, ``sac.n_steps``) field replaced; unknown names are refused."""
    head, _, rest = dotted.partition(".")
    names = {f.name for f in dataclasses.fields(cfg)}
    if head not in names:
        raise SystemExit(f"unknown setting {dotted!r}: {type(cfg).__name__} has no field {head!r}")
    if rest:
        return dataclasses.replace(cfg, **{head: with_setting(getattr(cfg, head), rest, value)})
    return dataclasses.replace(cfg, **{head: value})


def parse_grid(items: list[str]) -> dict[str, list]:
    grid = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not values:
            raise SystemExit(f"--grid/--set: expected NAME=v1,v2,..., got {item!r}")
        grid[name] = [_parse_value(v) for v in values.split(",")]
    return grid


def first_reaching(rows: list[dict], level: float) -> tuple[int | None, float | None]:
    for r in rows:
        s = r.get("eval/success_rate")
        if isinstance(s, float) and s >= level:
            return r["frames"], r["time_s"]
    return None, None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", required=True, choices=list(ALGOS))
    ap.add_argument("--frames", type=int, required=True)
    ap.add_argument("--grid", nargs="*", action="extend", default=[], help="NAME=v1,v2 ... (every combination)")
    ap.add_argument("--set", nargs="*", action="extend", default=[], help="NAME=v ... (fixed for every run)")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--level", type=float, default=0.95)
    ap.add_argument("--eval-every", type=int, default=32_000)
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary directory)")
    args = ap.parse_args()
    base = TrainConfig(algo=args.algo, frames=args.frames, eval_every=args.eval_every, env=EnvConfig(preset="report_code"))
    for name, (value,) in parse_grid(args.set).items():
        base = with_setting(base, name, value)
    grid = parse_grid(args.grid)
    root = args.out or Path(tempfile.mkdtemp(prefix="offpolicy-sweep-"))
    for values in itertools.product(*grid.values()):
        for seed in (int(s) for s in args.seeds.split(",")):
            cfg = dataclasses.replace(base, seed=seed)
            for name, value in zip(grid, values):
                cfg = with_setting(cfg, name, value)
            tag = "-".join(f"{k}={v}" for k, v in zip(grid, values)) or "base"
            run = root / f"{args.algo}-{tag}-seed{seed}"
            metrics = train(cfg, run, progress=False)
            frames, seconds = first_reaching(read_progress(run / "progress.csv"), args.level)
            print(json.dumps({"algo": args.algo, "seed": seed, **dict(zip(grid, values)), "set": args.set,
                              f"frames_to_{args.level:g}": frames, f"train_s_to_{args.level:g}": seconds,
                              "success_rate": metrics["success_rate"], "mean_length": round(metrics["mean_length"], 2),
                              "train_time_s": metrics["train_time_s"], "frames": metrics["frames"], "run": str(run)}),
                  flush=True)


if __name__ == "__main__":
    main()
