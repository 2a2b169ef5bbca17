"""How short can a 4-DOF waypoint episode be? Minimum-time trajectories by gradient-based optimisation.

    python benchmarks/waypoint_min_time.py [--goals 512] [--preset report_code] [--disturbance]

:mod:`benchmarks.waypoint_time_bound` bounds episode length with single-axis
moves; this one searches over all four axes at once. For each goal of the
``report_code`` preset (drawn by the task env itself, seed 0), and each
horizon N = 1, 2, ..., it optimises an open-loop action sequence
``a = tanh(z)`` ``[N, 4]`` through the differentiable torch model (Adam,
``--iters`` steps, a smooth penalty on the success condition at step N:
distance < 0.1 m and heading error < 0.2 rad), from ``--restarts``
starts (one neutral, the others random). A sequence counts only if it
also avoids the env's failures on the way (moving 0.5 m further than the
start distance, leaving the world). The first N for which it
finds a sequence that meets the condition is that goal's shortest episode
found. The optimiser knows the goal (and with ``--disturbance`` the whole
disturbance sequence) in advance, which no policy does: its mean is the
length to compare a trained policy against. Each N found is an upper bound
on that goal's true minimum; a local optimiser can miss a shorter sequence,
so the mean is an estimate of the minimum, not a proof of it. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import envs
from envs.gnc import ssa


def shortest_episodes(env, iters: int, max_n: int, seed: int, restarts: int = 1) -> torch.Tensor:
    """Per goal, the shortest horizon (steps) for which an action sequence reaching success was found (max_n + 1 if none)."""
    td = env.reset()
    model, params = env.model, env.params
    state0, goal = td["state"].double(), td["goal"].double()
    params = params.apply(lambda t: t.double() if t.is_floating_point() else t)
    G = state0.shape[0]
    dist, head = env.success_distance, env.success_heading
    noise_all = None
    if model.noise_dim:
        gen = torch.Generator().manual_seed(seed)
        noise_all = torch.randn(G, max_n, model.noise_dim, generator=gen, dtype=torch.float64)
    best = torch.full((G,), max_n + 1, dtype=torch.int64)
    for n in range(1, max_n + 1):
        todo = (best > max_n).nonzero().squeeze(-1)
        if todo.numel() == 0:
            break
        rep = todo.repeat(restarts)  # restart r of goal i at row r·len(todo) + i
        s0, g, p = state0[rep], goal[rep], params[rep]
        init = torch.randn(len(rep), n, model.action_dim, generator=torch.Generator().manual_seed(seed + n), dtype=torch.float64)
        init[: len(todo)] = 0.0  # the first start: all neutral
        z = init.requires_grad_(True)
        opt = torch.optim.Adam([z], lr=0.2)
        d0 = (model.position(s0) - g[:, :3]).norm(dim=-1)
        for it in range(iters + 1):
            s = s0
            failed = torch.zeros(len(rep), dtype=torch.bool)
            for k in range(n):
                noise = noise_all[rep, k] if noise_all is not None else None
                s = model.step(s, torch.tanh(z[:, k]), p, noise)
                pos = model.position(s).detach()
                # the env's failures on the way: moving away (d > d0 + 0.5 m) or leaving the world
                failed |= ((pos - g[:, :3]).norm(dim=-1) > d0 + 0.5) | (pos[:, :2].abs() > 15).any(-1) | (pos[:, 2].abs() > 10)
            d = (model.position(s) - g[:, :3]).norm(dim=-1)
            e = ssa(model.yaw(s) - g[:, 3]).abs()
            ok = (d < dist) & (e < head) & ~failed
            if it == iters:
                break
            loss = (torch.relu(d - 0.9 * dist) ** 2 + 0.2 * torch.relu(e - 0.9 * head) ** 2).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        ok = ok.reshape(restarts, len(todo)).any(0)
        best[todo[ok]] = n
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=512)
    ap.add_argument("--preset", default="report_code", choices=["report_code", "report"])
    ap.add_argument("--disturbance", action="store_true", help="the identified disturbance on (its sequence known in advance)")
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--restarts", type=int, default=4, help="optimisations per goal and horizon (the first from neutral, the rest random)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    env = envs.make("waypoint", model="bluerov2_4dof", batch_size=[args.goals], preset=args.preset,
                    disturbance=args.disturbance, seed=args.seed)
    best = shortest_episodes(env, args.iters, args.max_steps, args.seed, args.restarts)
    found = best <= args.max_steps
    hist = torch.bincount(best[found], minlength=args.max_steps + 1)
    print(json.dumps({
        "preset": args.preset, "goals": args.goals, "disturbance": args.disturbance, "iters": args.iters,
        "restarts": args.restarts,
        "found": int(found.sum()),
        "mean_shortest_steps": round(float(best[found].double().mean()), 2) if found.any() else None,
        "median_shortest_steps": float(best[found].double().median()) if found.any() else None,
        "share_at_most_15_steps": round(float((best <= 15).double().mean()), 4),
        "histogram": {int(k): int(v) for k, v in enumerate(hist.tolist()) if v},
        "wall_time_s": round(time.perf_counter() - start, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
