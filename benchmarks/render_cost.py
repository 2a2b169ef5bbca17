"""What ``render_mode="rgb_array"`` costs per frame, per Gymnasium id, and that no render mode costs nothing.

    python benchmarks/render_cost.py [--steps 200] [--repeats 5] [--threads 1]

For each id of :data:`torchsub.envs.gym.GYM_IDS`, one torch thread, a fixed
random action sequence: the median over ``--repeats`` of

* ``step_ms``: ``env.step`` of an env made without a render mode;
* ``step_rgb_array_ms``: ``env.step`` of an env made with ``render_mode="rgb_array"``
  (it also keeps the trail);
* ``frame_ms``: ``env.render()`` after each of those steps (what Gymnasium's
  ``RecordVideo`` calls).

Prints one JSON object and writes it to ``benchmarks/results/render_cost.json``
(:mod:`results`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import write_result  # noqa: E402


def _run(env_id: str, steps: int, render: bool, seed: int) -> tuple[float, float]:
    import gymnasium as gym

    env = gym.make(env_id, render_mode="rgb_array" if render else None)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    t_step = t_frame = 0.0
    for a in actions:
        t0 = time.perf_counter()
        _, _, te, tr, _ = env.step(a)
        t1 = time.perf_counter()
        if render:
            env.render()
        t2 = time.perf_counter()
        t_step, t_frame = t_step + (t1 - t0), t_frame + (t2 - t1)
        if te or tr:
            env.reset()
    return 1e3 * t_step / steps, 1e3 * t_frame / steps


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from torchsub.envs.gym import GYM_IDS

    out = {"steps": args.steps, "repeats": args.repeats, "ids": {}}
    for env_id in GYM_IDS:
        plain = [_run(env_id, args.steps, False, r)[0] for r in range(args.repeats)]
        drawn = [_run(env_id, args.steps, True, r) for r in range(args.repeats)]
        out["ids"][env_id] = {"step_ms": round(statistics.median(plain), 3),
                              "step_rgb_array_ms": round(statistics.median(d[0] for d in drawn), 3),
                              "frame_ms": round(statistics.median(d[1] for d in drawn), 3)}
        print(env_id, out["ids"][env_id], file=sys.stderr, flush=True)
    out["written"] = str(write_result("render_cost", out))
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
