"""A small PPO sweep on the waypoint task: time to 98 % training success and the final evaluation.

    python benchmarks/ppo_sweep.py [--frames 655360] [--seeds 0 1 2] [--out /tmp/ppo_sweep]

Each configuration (``CONFIGS``, ``torchsub train`` flags) trains once per
seed through ``policies.train.train`` (one thread, report_code preset,
1000-episode deterministic evaluation at the end); the script prints one
JSON object with, per configuration and seed, the training seconds at which
the batch success rate first reached 98 % (``null``: never), the training
time, and the evaluation's success rate and mean episode length. This is
how the PPO defaults of ``policies.configs.PPOConfig`` were chosen.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

#: name -> PPOConfig overrides (everything else default)
CONFIGS = {
    "32 steps, 4 epochs, gamma 0.99 (the earlier defaults)": dict(steps_per_env=32, epochs=4, gamma=0.99),
    "32 steps, 4 epochs, minibatch 8192": dict(steps_per_env=32, epochs=4, gamma=0.99, minibatch=8192),
    "16 steps, 2 epochs, gamma 0.99": dict(steps_per_env=16, epochs=2, gamma=0.99),
    "16 steps, 2 epochs, gamma 0.98 (the defaults)": dict(steps_per_env=16, epochs=2, gamma=0.98),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=655_360)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("/tmp/ppo_sweep"))
    args = ap.parse_args()

    from torchsub.policies.configs import PPOConfig, TrainConfig
    from torchsub.policies.train import read_progress, train

    results = {}
    for name, overrides in CONFIGS.items():
        results[name] = {}
        for seed in args.seeds:
            run = args.out / f"{len(results)}-{seed}"
            shutil.rmtree(run, ignore_errors=True)
            cfg = TrainConfig(frames=args.frames, seed=seed, ppo=dataclasses.replace(PPOConfig(), **overrides))
            m = train(cfg, run, progress=False)
            rows = read_progress(run / "progress.csv")
            t98 = next((r["time_s"] for r in rows if (r["train/success_rate"] or 0) >= 0.98), None)
            results[name][str(seed)] = {"time_to_98_s": t98, "train_time_s": m["train_time_s"],
                                        "eval_success": m["success_rate"], "eval_mean_length": round(m["mean_length"], 2)}
            print(name, seed, results[name][str(seed)], flush=True)
    print(json.dumps({"frames": args.frames, "threads": 1, "results": results}, indent=2))


if __name__ == "__main__":
    main()
