"""A tracking policy against the LOS tracker at matched speed: cross-track RMS against the time to fly each path.

    python benchmarks/tracking_speed.py RUN [--episodes 32] [--seed 12345] [--u-max 0.6 0.8 1.0]

``torchsub eval RUN --trajectory SHAPE`` compares the policy with LOS and the
report's PID at their own speeds, and a policy trained to make progress flies
each path several times faster than LOS at its tuned ``u_max = 0.6``: a lower
cross-track RMS for LOS can be the price of speed, not better tracking. Here,
per shape (the run's env and overrides, the same seeded episodes as that eval):
the policy, the report's PID and LOS at each ``--u-max`` (its forward-stick
limit; ``K_u = 1.6`` so the limit, not the gain, sets the speed), each with its
cross-track RMS (m), completion and mean time (s) per episode. Prints one JSON
object and writes ``benchmarks/results/tracking_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import write_result  # noqa: E402

SHAPES = ("line", "square", "lemniscate", "helix")
KEEP = ("cross_track_rms_m", "cross_track_max_m", "completion", "success_rate", "time_s")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--u-max", type=float, nargs="+", default=[0.6, 0.8, 1.0])
    ap.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=SHAPES)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from torchsub.envs.registry import task_spec
    from torchsub.policies.baselines import LOSTracker
    from torchsub.policies.evaluate import eval_setup, run_episodes
    from torchsub.policies.reports import evaluate_run
    from torchsub.policies.train import load_run

    cfg, _, _, _ = load_run(args.run)
    metrics = task_spec("tracking").metrics
    out = {"run": str(args.run), "episodes": args.episodes, "seed": args.seed, "u_max": args.u_max, "shapes": {}}
    for shape in args.shapes:
        t0 = time.perf_counter()
        ev = evaluate_run(args.run, episodes=args.episodes, seed=args.seed, trajectory=shape)
        row = {name: {k: c[k] for k in KEEP} for name, c in ev["controllers"].items()}
        env_cfg, _ = eval_setup(cfg.env, episodes=args.episodes, trajectory=shape)
        for u_max in args.u_max:
            env = env_cfg.make(args.episodes, args.seed)  # the eval's episodes: same seed, same draws
            m = metrics(run_episodes(env, LOSTracker(env.model, k_u=1.6, u_max=u_max)), env)
            row[f"los_u{u_max:g}"] = {k: m[k] for k in KEEP if k in m}
        out["shapes"][shape] = row
        print(shape, f"{time.perf_counter() - t0:.0f} s",
              {k: (v["cross_track_rms_m"], v["time_s"]) for k, v in row.items()}, file=sys.stderr, flush=True)
    out["written"] = str(write_result("tracking_speed", out))
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
