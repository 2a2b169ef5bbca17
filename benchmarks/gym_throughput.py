"""Gymnasium and SB3 env steps per second (vehicle-steps, random actions); prints one JSON object.

Also writes benchmarks/results/gym_throughput.json, which docs/results/throughput.md reads.

    python benchmarks/gym_throughput.py [--seconds 1] [--repeats 5] [--threads 1] [--no-compile]

Each figure is the median of ``--repeats`` measurements of ``--seconds``
(``runs`` lists them), one torch thread, episodes ending and resetting as
they do in training:

* ``single``: ``gym.make(id)`` (:class:`torchsub.envs.gym.TorchsubGymEnv`) measured by
  Gymnasium's ``gymnasium.utils.performance.benchmark_step`` (a sampled
  action each step, ``reset()`` when an episode ends); eager and ``compile=True``.
* ``vector``: ``gym.make_vec(id, num_envs=N)`` (:class:`torchsub.envs.gym.TorchsubVectorEnv`)
  measured by Gymnasium's ``benchmark_vector_step`` (which counts, in
  ``next_step`` mode, only the elements that stepped), auto-reset
  ``next_step`` (Gymnasium's default) and ``same_step``, eager and
  ``compile=True``; numpy in and out, ``info`` built every step.
* ``sb3``: :func:`torchsub.envs.sb3.make_vec_env` (``VecMonitor`` over the adapter), and
  SB3's own ``DummyVecEnv`` of 16 single envs, as SB3's ``make_vec_env`` builds
  it; random actions drawn beforehand and cycled.
* ``report_style_loop``: one vehicle in numpy doing the report env's per-step
  work (:func:`env_throughput.report_style_loop`), in the same run.

Compile time is excluded (the first calls warm up) and reported as ``compile_s``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from env_throughput import _median, _rate, report_style_loop  # noqa: E402
from results import write_result  # noqa: E402

IDS = {"4dof": "torchsub/Waypoint-BlueROV2-4DOF-v0", "6dof_heavy": "torchsub/Waypoint-BlueROV2Heavy-6DOF-v0"}


def _actions(n: int, shape, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, shape).astype(np.float32) for _ in range(n)]


def _gymnasium_rates(benchmark, env, seconds: float, repeats: int) -> list[float]:
    # Gymnasium's own benchmarks (gymnasium.utils.performance): actions sampled from the action space every
    # step; the vector one counts, in next_step mode, only the elements that stepped (not the reset steps)
    return [benchmark(env, target_duration=seconds, seed=r) for r in range(repeats)]


def bench_single(env_id: str, seconds: float, repeats: int, compiled: bool) -> dict:
    import gymnasium as gym
    from gymnasium.utils.performance import benchmark_step

    start = time.perf_counter()
    env = gym.make(env_id, compile=compiled)
    env.reset(seed=0)
    env.step(env.action_space.sample())  # compiles here with compile=True
    setup = time.perf_counter() - start
    runs = _gymnasium_rates(benchmark_step, env, seconds, repeats)
    return {"steps_per_s": _median(runs), "runs": [round(r) for r in runs], "compile_s": round(setup, 1)}


def bench_vector(env_id: str, n: int, seconds: float, repeats: int, compiled: bool, mode: str) -> dict:
    import gymnasium as gym
    from gymnasium.utils.performance import benchmark_vector_step

    start = time.perf_counter()
    env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                       compile=compiled)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    setup = time.perf_counter() - start
    runs = _gymnasium_rates(benchmark_vector_step, env, seconds, repeats)
    return {"steps_per_s": _median(runs), "runs": [round(r) for r in runs], "compile_s": round(setup, 1)}


def bench_sb3(env_id: str, n: int, seconds: float, repeats: int, dummy: bool) -> dict:
    if dummy:
        from stable_baselines3.common.env_util import make_vec_env
    else:
        from torchsub.envs.sb3 import make_vec_env
    env = make_vec_env(env_id, n_envs=n, seed=0)
    env.reset()
    acts, i = _actions(16, (n, env.action_space.shape[0])), [0]

    def step():
        i[0] += 1
        env.step(acts[i[0] % 16])

    runs = _rate(step, n, seconds, repeats)
    return {"steps_per_s": _median(runs), "runs": [round(r) for r in runs]}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-compile", action="store_true", help="skip the compile=True figures")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[16, 256, 4096])
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    import warnings

    from torchsub import envs  # noqa: F401  (registers the ids)

    warnings.filterwarnings("ignore", message=".*render_mode.*")  # SB3's make_vec_env asks every env for rgb_array
    compiles = (False,) if args.no_compile else (False, True)
    out = {"benchmark": "gym_throughput", "threads": args.threads, "seconds": args.seconds, "repeats": args.repeats,
           "machine": platform.machine(), "torch": torch.__version__, "single": {}, "vector": {}, "sb3": {}}
    for name, env_id in IDS.items():
        for c in compiles:
            key = f"{name}{'_compiled' if c else ''}"
            out["single"][key] = bench_single(env_id, args.seconds, args.repeats, c)
            print(json.dumps({"single": {key: out["single"][key]}}), file=sys.stderr, flush=True)
    for name, env_id in IDS.items():
        sizes = args.num_envs if name == "4dof" else [max(args.num_envs)]
        for n in sizes:
            for c in compiles:
                for mode in ("next_step", "same_step"):
                    key = f"{name}_{n}_{mode}{'_compiled' if c else ''}"
                    out["vector"][key] = bench_vector(env_id, n, args.seconds, args.repeats, c, mode)
                    print(json.dumps({"vector": {key: out["vector"][key]}}), file=sys.stderr, flush=True)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        out["sb3"] = "stable_baselines3 not installed (pip install 'torchsub[sb3]')"
    else:
        for n in (16, max(args.num_envs)):
            out["sb3"][f"adapter_{n}"] = bench_sb3(IDS["4dof"], n, args.seconds, args.repeats, dummy=False)
        out["sb3"]["dummy_vec_env_16"] = bench_sb3(IDS["4dof"], 16, args.seconds, args.repeats, dummy=True)
    out["report_style_loop"] = _median([report_style_loop(args.seconds) for _ in range(args.repeats)])
    print(json.dumps(out))
    write_result("gym_throughput", out, ["benchmarks/gym_throughput.py", *(sys.argv[1:] if argv is None else argv)])
    return out


if __name__ == "__main__":
    main()
