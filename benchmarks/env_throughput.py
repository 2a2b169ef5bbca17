"""Env steps per second with random actions; prints one JSON object and writes benchmarks/results/env_throughput.json.

    python benchmarks/env_throughput.py [--threads 1] [--batch-sizes 1 256 4096 65536] [--seconds 2] [--repeats 5] [--compile]

For each model and batch size three figures (vehicle-steps per second), each
the median of ``--repeats`` measurements (``*_runs`` lists them all, ``*_range``
gives their smallest and largest):

* ``physics``: the pure batched step function alone (``model.step``).
* ``env_step``: ``WaypointEnv.step`` through TorchRL's ``EnvBase`` (specs,
  ``"next"`` nesting), no resets.
* ``env_auto_reset``: ``step_and_maybe_reset`` as a TorchRL collector runs it
  (random actions drawn beforehand and cycled, episodes end and are
  partially reset every few steps; ``report_code`` goals).
* with ``--compile``: ``physics_compiled``, ``torch.compile`` of the model's
  pure step (``model.advance``), and ``env_auto_reset_compiled``, the env
  built with ``compile=True`` (step, reset and auto-reset merge compiled,
  :mod:`torchsub.envs.tasks.base`); ``auto_reset_vs_physics_compiled`` is their
  ratio. Compile time is excluded and reported as ``compile_s``.

Alongside, in the same run, ``report_style_loop``: one vehicle in numpy doing
the per-step work of the report's Gymnasium env (docs/spec.md §B1 dynamics, a fresh
``scipy.stats.multivariate_normal(...).rvs()`` draw every step, a dict
observation, Python bookkeeping for reward and termination). It is written
here from the equations of docs/spec.md §B1 to reproduce that cost, not copied.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import write_result  # noqa: E402


def _rate(fn, batch: int, seconds: float, repeats: int = 1, min_iters: int = 3) -> list[float]:
    """Steps per second of ``fn`` (``batch`` vehicle-steps a call), measured ``repeats`` times after a warm-up."""
    for _ in range(3):
        fn()  # warm up (allocations, caches)
    rates = []
    for _ in range(repeats):
        n, start = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds and n >= min_iters:
                rates.append(batch * n / elapsed)
                break
    return rates


def _median(xs) -> int:
    return round(statistics.median(xs))


def report_style_loop(seconds: float) -> float:
    from scipy import stats

    from torchsub.envs.vehicles.bluerov2_4dof import DISTURBANCE_COV, DISTURBANCE_MEAN, REPORT_COEFFICIENTS as p

    dist = stats.multivariate_normal(mean=DISTURBANCE_MEAN, cov=DISTURBANCE_COV)
    rng = np.random.default_rng(0)
    state = dict(x=0.0, y=0.0, z=0.0, theta=0.0, vx=0.0, vy=0.0, vz=0.0, omega=0.0)
    goal = np.array([1.0, 0.5, -0.3, 0.4])
    dt, steps = 0.1, 0

    def reset():
        state.update(x=0.0, y=0.0, z=0.0, theta=0.0, vx=0.0, vy=0.0, vz=0.0, omega=0.0)

    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(50):
            w = rng.uniform(-1, 1, 4)
            dvx, dvy, dvz, dw = dist.rvs()
            s = state
            x, y, z, th, vx, vy, vz, om = (s[k] for k in ("x", "y", "z", "theta", "vx", "vy", "vz", "omega"))
            s["x"] += (vx * np.cos(th) - vy * np.sin(th)) * dt
            s["y"] += (vx * np.sin(th) + vy * np.cos(th)) * dt
            s["z"] += vz * dt
            s["theta"] += om * dt
            s["vx"] += (p["a_vx"] * vx + p["a_vx2"] * vx * abs(vx) + p["a_vyw"] * vy * om + p["b_vx"] * w[0] + dvx) * dt
            s["vy"] += (p["a_vy"] * vy + p["a_vy2"] * vy * abs(vy) + p["a_vwx"] * vx * om + p["b_vy"] * w[1] + dvy) * dt
            s["vz"] += (p["a_vz"] * vz + p["a_vz2"] * vz * abs(vz) + p["b_vz"] * w[2] + dvz) * dt
            s["omega"] += (p["a_vw"] * om + p["a_vw2"] * om * abs(om) + p["a_vxy"] * vx * vy + p["b_vw"] * w[3] + dw) * dt
            pose = np.array([s["x"], s["y"], s["z"], s["theta"]])
            offset = goal - pose
            obs = {"offset": offset.astype(np.float32), "velocity": np.array([s["vx"], s["vy"], s["vz"], s["omega"]], dtype=np.float32)}
            d = float(np.linalg.norm(offset[:3]))
            reward = math.exp(-d**2) + math.exp(-offset[3] ** 2)
            terminated = d < 0.1 or abs(s["x"]) > 15 or abs(s["y"]) > 15 or abs(s["z"]) > 10
            info = {"distance": d, "reward": reward, "obs": obs}  # noqa: F841 (the per-step info dict the report env builds)
            steps += 1
            if terminated:
                reset()
        reset()
    return steps / (time.perf_counter() - start)


def bench_model(model_name: str, batch: int, seconds: float, repeats: int, compiled: bool = False, **opts) -> dict:
    from torchsub import envs

    env = envs.make("waypoint", model=model_name, batch_size=[batch], seed=0, preset="report_code", compile=compiled, **opts)
    torch.manual_seed(0)
    td = env.reset()
    action = env.action_spec.rand()
    m, params = env.model, env.params
    state = td["state"]
    noise = torch.randn(batch, m.noise_dim) if m.noise_dim else None
    out = {}
    if compiled:
        flags = m.step_flags(params)
        kernel = torch.compile(lambda s, a, p, n: m.advance(s, a, p, n, flags), dynamic=False)
        plain = dict(params.items())
        start = time.perf_counter()
        kernel(state, action, plain, noise)
        out["physics_compiled_runs"] = _rate(lambda: kernel(state, action, plain, noise), batch, seconds, repeats)
    else:
        out["physics_runs"] = _rate(lambda: m.step(state, action, params, noise), batch, seconds, repeats)
        td["action"] = action
        out["env_step_runs"] = _rate(lambda: env.step(td.clone(False)), batch, seconds, repeats)
        start = time.perf_counter()

    carrier = {"td": env.reset(), "i": 0}
    actions = [env.action_spec.rand() for _ in range(16)]  # drawn beforehand: the figure is the env's, not the sampler's

    def auto_reset():
        t = carrier["td"]
        t["action"] = actions[carrier["i"] % len(actions)]
        carrier["i"] += 1
        _, carrier["td"] = env.step_and_maybe_reset(t)

    if compiled:
        for _ in range(3):  # the step, reset and merge graphs compile on their first calls
            auto_reset()
        out["compile_s"] = round(time.perf_counter() - start, 1)
    out[f"env_auto_reset{'_compiled' if compiled else ''}_runs"] = _rate(auto_reset, batch, seconds, repeats)
    for k in [k for k in out if k.endswith("_runs")]:
        out[k[:-5]] = _median(out[k])
        out[k[:-5] + "_range"] = [round(min(out[k])), round(max(out[k]))]
        out[k] = [round(x) for x in out[k]]
    if compiled:
        out["auto_reset_vs_physics_compiled"] = round(out["env_auto_reset_compiled"] / out["physics_compiled"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (set on purpose; default 1)")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 256, 4096, 65536])
    ap.add_argument("--seconds", type=float, default=2.0, help="measuring time per repeat")
    ap.add_argument("--repeats", type=int, default=5, help="measurements per figure (the median is reported)")
    ap.add_argument("--compile", action="store_true", help="also measure with torch.compile (batch sizes >= 256; slow to compile)")
    args = ap.parse_args()
    if args.threads < 1:
        ap.error("--threads must be >= 1")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    torch.set_num_threads(args.threads)

    result = {
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "cpu": platform.processor() or platform.machine()},
        "unit": "vehicle-steps per second",
        "repeats": args.repeats,
        "report_style_loop": _median([report_style_loop(args.seconds) for _ in range(args.repeats)]),
        "models": {},
    }
    for name, opts in (("bluerov2_4dof", {}), ("bluerov2_6dof", {"frame": "vectored"})):
        rows = {str(b): bench_model(name, b, args.seconds, args.repeats, **opts) for b in args.batch_sizes}
        if args.compile:
            for b in args.batch_sizes:
                if b >= 256:
                    rows[str(b)].update(bench_model(name, b, args.seconds, args.repeats, compiled=True, **opts))
        result["models"][name] = rows
    loop = result["report_style_loop"]
    result["speedup_vs_report_style_loop"] = {
        name: {kind: round(max(r.get(kind, 0) for r in rows.values()) / loop, 1)
               for kind in ("physics", "env_step", "env_auto_reset", "physics_compiled", "env_auto_reset_compiled")
               if any(kind in r for r in rows.values())}
        for name, rows in result["models"].items()
    }
    print(json.dumps(result, indent=2))
    write_result("env_throughput", result)  # benchmarks/results/env_throughput.json, which docs/results/throughput.md reads


if __name__ == "__main__":
    main()
