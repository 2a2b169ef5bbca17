"""How short can a 4-DOF waypoint episode be? Minimum-time trajectories by gradient-based optimisation.

    python benchmarks/waypoint_min_time.py [--goals 512] [--preset report_code] [--disturbance] [--shrink 3]

:mod:`benchmarks.waypoint_time_bound` proves a lower bound on the same goals;
this one searches for short episodes over all four axes at once (an upper bound). For each goal of the
``report_code`` preset (drawn by the task env itself, seed 0), and each
horizon N = 1, 2, ..., it optimises an open-loop action sequence
``a = tanh(z)`` ``[N, 4]`` through the differentiable torch model (Adam,
``--iters`` steps, a smooth penalty on the success condition at step N:
distance < 0.1 m and heading error < 0.2 rad), from ``--restarts``
starts (one neutral, the others random). A sequence counts only if it
also avoids the env's failures on the way (moving 0.5 m further than the
start distance, leaving the world). The first N for which it
finds a sequence that meets the condition is that goal's shortest episode
found; ``--shrink`` then tries N − 1 again from that sequence squeezed in time
(a warm start the upward search, starting afresh at each N, does not have). The optimiser knows the goal (and with ``--disturbance`` the whole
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

from torchsub import envs
from torchsub.envs.gnc import ssa


def _optimise(model, s0, g, p, noise, init, iters: int, dist: float, head: float):
    """Adam on open-loop sequences ``a = tanh(z)``, ``z`` from ``init`` ``[R, n, 4]``: (success [R], z [R, n, 4]).

    Success: the condition at step n (distance < ``dist``, heading error < ``head``) and none of the env's
    failures on the way (moving 0.5 m further than the start distance, leaving the world).
    """
    z = init.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=0.2)
    d0 = (model.position(s0) - g[:, :3]).norm(dim=-1)
    n = init.shape[1]
    for it in range(iters + 1):
        s = s0
        failed = torch.zeros(len(s0), dtype=torch.bool)
        for k in range(n):
            s = model.step(s, torch.tanh(z[:, k]), p, None if noise is None else noise[:, k])
            pos = model.position(s).detach()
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
    return ok, z.detach()


def _resample(z: torch.Tensor, n: int) -> torch.Tensor:
    """``z`` ``[R, m, 4]`` stretched or squeezed in time to ``[R, n, 4]`` (linear interpolation)."""
    return torch.nn.functional.interpolate(z.transpose(1, 2), size=n, mode="linear", align_corners=True).transpose(1, 2)


def shortest_episodes(env, iters: int, max_n: int, seed: int, restarts: int = 1, shrink: int = 0) -> torch.Tensor:
    """Per goal, the shortest horizon (steps) for which an action sequence reaching success was found (max_n + 1 if none).

    Upward search: N = 1, 2, ... from ``restarts`` starts each (one neutral, the rest random) until one
    succeeds. Then ``shrink`` rounds: each found sequence, squeezed in time to N − 1 steps, starts one more
    optimisation at N − 1 (with the found one dropping its first, middle or last step as three more
    starts); a success lowers that goal's N and the next round tries again.
    """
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
    best_z: dict[int, torch.Tensor] = {}
    for n in range(1, max_n + 1):
        todo = (best > max_n).nonzero().squeeze(-1)
        if todo.numel() == 0:
            break
        rep = todo.repeat(restarts)  # restart r of goal i at row r·len(todo) + i
        init = torch.randn(len(rep), n, model.action_dim, generator=torch.Generator().manual_seed(seed + n), dtype=torch.float64)
        init[: len(todo)] = 0.0  # the first start: all neutral
        noise = noise_all[rep, :n] if noise_all is not None else None
        ok, z = _optimise(model, state0[rep], goal[rep], params[rep], noise, init, iters, dist, head)
        ok = ok.reshape(restarts, len(todo))
        z = z.reshape(restarts, len(todo), n, -1)
        for j in ok.any(0).nonzero().squeeze(-1).tolist():
            best[todo[j]] = n
            best_z[int(todo[j])] = z[int(ok[:, j].nonzero()[0]), j]
    for _ in range(shrink):
        improved = False
        for n in sorted({int(best[i]) for i in best_z if best[i] > 1}):
            goals = [i for i in best_z if best[i] == n]
            idx = torch.tensor(goals)
            zs = torch.stack([best_z[i] for i in goals])  # [g, n, 4]
            starts = [_resample(zs, n - 1), zs[:, 1:], zs[:, :-1], torch.cat((zs[:, : n // 2], zs[:, n // 2 + 1:]), 1)]
            rep = idx.repeat(len(starts))
            noise = noise_all[rep, : n - 1] if noise_all is not None else None
            ok, z = _optimise(model, state0[rep], goal[rep], params[rep], noise, torch.cat(starts), iters, dist, head)
            ok = ok.reshape(len(starts), len(goals))
            z = z.reshape(len(starts), len(goals), n - 1, -1)
            for j in ok.any(0).nonzero().squeeze(-1).tolist():
                best[goals[j]] = n - 1
                best_z[goals[j]] = z[int(ok[:, j].nonzero()[0]), j]
                improved = True
        if not improved:
            break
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
    ap.add_argument("--shrink", type=int, default=0, help="rounds that try N - 1 from each found sequence (0: off)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    env = envs.make("waypoint", model="bluerov2_4dof", batch_size=[args.goals], preset=args.preset,
                    disturbance=args.disturbance, seed=args.seed)
    best = shortest_episodes(env, args.iters, args.max_steps, args.seed, args.restarts, args.shrink)
    found = best <= args.max_steps
    hist = torch.bincount(best[found], minlength=args.max_steps + 1)
    print(json.dumps({
        "preset": args.preset, "goals": args.goals, "disturbance": args.disturbance, "iters": args.iters,
        "restarts": args.restarts, "shrink": args.shrink,
        "found": int(found.sum()),
        "mean_shortest_steps": round(float(best[found].double().mean()), 2) if found.any() else None,
        "median_shortest_steps": float(best[found].double().median()) if found.any() else None,
        "share_at_most_15_steps": round(float((best <= 15).double().mean()), 4),
        "histogram": {int(k): int(v) for k, v in enumerate(hist.tolist()) if v},
        "wall_time_s": round(time.perf_counter() - start, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
