"""The classic trackers (LOS, the report's PID on a 1 m carrot) on the four reference shapes.

    python benchmarks/tracking_baselines.py [--model bluerov2_6dof] [--current-max 0.3] [--randomise 0.1] [--episodes 8]

One batch of ``--episodes`` episodes per shape and controller on
:class:`torchsub.envs.tasks.tracking.TrackingEnv` (seed 0). Prints JSON: per shape
and controller, the success rate (path completed), the mean completion
(fraction of the path reached before the episode ended), the cross-track
RMS (m) and the mean episode length (decisions), and writes them to
``benchmarks/results/tracking_baselines-MODEL[-currentC-randomiseR].json``,
which the docs' tracking page reads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch

from torchsub import envs
from torchsub.policies.baselines import make_baseline
from torchsub.envs.tasks.tracking import tracking_metrics

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import write_result  # noqa: E402


def stats(env, policy) -> dict:
    out = tracking_metrics(env.rollout(env.max_steps, policy=policy, break_when_any_done=False), env.ref_len)
    out.pop("per_episode")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="bluerov2_6dof", choices=["bluerov2_4dof", "bluerov2_6dof"])
    ap.add_argument("--current-max", type=float, default=0.0)
    ap.add_argument("--randomise", type=float, default=0.0)
    ap.add_argument("--episodes", type=int, default=8)
    args = ap.parse_args()
    if args.episodes < 1 or not (args.current_max >= 0 and args.randomise >= 0):
        ap.error(f"--episodes must be >= 1 and --current-max, --randomise >= 0 (got {args.episodes}, "
                 f"{args.current_max}, {args.randomise})")
    torch.set_num_threads(1)
    opts = {"disturbance": False} if args.model == "bluerov2_4dof" else {"current_max": args.current_max}
    out = {"model": args.model, "current_max": args.current_max, "randomise": args.randomise, "episodes": args.episodes}
    for shape in ("line", "square", "lemniscate", "helix"):
        env = envs.make("tracking", model=args.model, batch_size=[args.episodes], shapes=shape, seed=0,
                        randomise=args.randomise, **opts)
        out[shape] = {name: stats(env, make_baseline(name, env.model)) for name in ("los", "report_pid")}
    print(json.dumps(out, indent=2))
    disturbed = f"-current{args.current_max:g}-randomise{args.randomise:g}" if args.current_max or args.randomise else ""
    write_result(f"tracking_baselines-{args.model}{disturbed}", out)


if __name__ == "__main__":
    main()
