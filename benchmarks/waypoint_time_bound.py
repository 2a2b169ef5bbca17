"""How short can a 4-DOF waypoint episode be? A proven lower bound, by reachability.

    python benchmarks/waypoint_time_bound.py [--goals 512] [--seed 0] [--max-steps 50]

:mod:`benchmarks.waypoint_min_time` finds short episodes (an upper bound on
each goal's minimum); this script proves a lower bound on the same goals (the
task env's own draw of the ``report_code`` preset, same ``--seed``), on the
report's model without disturbance (a Gaussian disturbance is unbounded, so no
bound holds with it).

The argument (outer reachable sets, started at rest):

1. **Velocity boxes.** The model's velocity update (``envs.vehicles.bluerov2_4dof``,
   explicit Euler) is, per component, a self term ``v + dt (a v + a₂ v|v|)``,
   increasing in ``v`` below ``(1 + dt·a) / (2 dt |a₂|)`` (checked), plus a
   cross product of two other components and ``b·w`` with ``|w| ≤ 1``.
   Interval arithmetic on that update gives boxes ``B_k`` that contain every
   velocity reachable after ``k`` steps by any actions.
2. **Heading intervals.** ``θ_k = Σ_{j<k} ω_j dt`` lies in the sum of the ω intervals.
3. **Progress towards the goal.** For goal direction ``u`` (unit, from the
   start), the world displacement in step ``k`` is ``dt (R(θ_k) v_h + v_z ẑ)``,
   so ``u·Δp_k ≤ dt · max_{θ ∈ Θ_k, v ∈ B_k} u·(R(θ) v_h, v_z)``. The maximum
   of this linear function of ``v`` is at a corner of the box, and for each
   corner the best ``θ`` is the point of ``Θ_k`` nearest the angle that aligns
   it with ``u`` (exact). Success needs ``|p_N − g| < 0.1``, hence
   ``u·p_N > d₀ − 0.1``: ``N_pos`` is the first ``N`` whose summed bound reaches it.
4. **Heading.** Success also needs ``|ssa(ψ_g − θ_N)| < 0.2``: ``N_yaw`` is the
   first ``N`` whose heading interval comes within 0.2 rad of ``ψ_g``.

5. **Both at once.** At horizon ``N`` the heading must end within 0.2 rad of
   ``ψ_g``, so each earlier ``θ_k`` lies within 0.2 rad of ``ψ_g`` less what the
   ω boxes can turn from step k to N; step 3 is redone with those narrower
   intervals, and ``N`` counts only if every one is non-empty and the progress
   bound still reaches ``d₀ − 0.1``.

Each goal then needs at least the first such ``N`` (≥ ``max(N_pos, N_yaw)``, and
≥ 1) steps, whatever the policy. Float64 throughout. The interval
arithmetic is written out here because the model is five lines of Euler
update and an interval library (e.g. ``pyinterval``) would be a dependency
for those five lines. Prints JSON, with means per goal-distance bin.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from torchsub import envs
from torchsub.envs.gnc import ssa

DIST_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)  # m, goal-distance bins of the printed table
HEADING_BINS = (0.0, 0.4, 0.8, 1.2, math.pi / 2 + 1e-9)  # rad, |goal heading| bins (report_code: up to π/2)


def _mul(a_lo, a_hi, b_lo, b_hi):
    """The interval of a·b for a ∈ [a_lo, a_hi], b ∈ [b_lo, b_hi] (tensors, elementwise)."""
    c = torch.stack((a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi))
    return c.min(0).values, c.max(0).values


def velocity_boxes(params, dt: float, steps: int):
    """Outer bounds of the 4-DOF model's reachable velocities from rest.

    ``params``: the model's parameter TensorDict of one vehicle (``lin``, ``quad``, ``cross``,
    ``gain`` ``[4]``/``[3]``, float64). Returns ``lo, hi`` ``[steps + 1, 4]`` (vx, vy, vz m/s, ω rad/s
    after k steps; row 0 is the start, at rest).
    """
    lin, quad, cross, gain = (params[k] for k in ("lin", "quad", "cross", "gain"))
    lo, hi = torch.zeros(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    los, his = [lo], [hi]
    for _ in range(steps):
        vmax = torch.maximum(lo.abs(), hi.abs())
        limit = (1 + dt * lin) / (2 * dt * quad.abs().clamp_min(1e-300))
        if (vmax >= limit).any():
            raise RuntimeError("self term not monotone over the box; the bound does not apply")

        def f(v):
            return v + dt * (lin * v + quad * v * v.abs())

        c_lo, c_hi = torch.zeros(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
        for out, (i, j), k in ((0, (1, 3), 0), (1, (0, 3), 1), (3, (0, 1), 2)):  # vy ω → vx, vx ω → vy, vx vy → ω
            p_lo, p_hi = _mul(lo[i], hi[i], lo[j], hi[j])
            q = torch.stack((cross[k] * p_lo, cross[k] * p_hi))
            c_lo[out], c_hi[out] = q.min(), q.max()
        b = gain.abs()
        lo, hi = f(lo) + dt * (c_lo - b), f(hi) + dt * (c_hi + b)
        los.append(lo)
        his.append(hi)
    return torch.stack(los), torch.stack(his)


def _nearest_distance(angle, lo, hi):
    """Angular distance from ``angle`` to the nearest point of the arc [lo, hi] (rad, elementwise)."""
    half = (hi - lo) / 2
    d = ssa(angle - (lo + hi) / 2).abs()
    return torch.where(half >= math.pi, torch.zeros_like(d), (d - half).clamp_min(0.0))


def _progress_bound(u, lo, hi, th_lo, th_hi, dt: float) -> torch.Tensor:
    """Bound on ``u·Δp_k`` ``[K, G]`` for steps k = 0..K−1 with heading θ_k in [th_lo, th_hi] ``[K, G]`` (step 3)."""
    uh = u[:, :2].norm(dim=-1)
    phi_u = torch.atan2(u[:, 1], u[:, 0])
    K = th_lo.shape[0]
    best = torch.full_like(th_lo, -math.inf)
    for vx in (lo[:K, 0:1], hi[:K, 0:1]):
        for vy in (lo[:K, 1:2], hi[:K, 1:2]):
            off = _nearest_distance(phi_u - torch.atan2(vy, vx), th_lo, th_hi)
            best = torch.maximum(best, uh * torch.hypot(vx, vy) * torch.cos(off))
    vz = torch.where(u[:, 2] >= 0, hi[:K, 2:3], lo[:K, 2:3])
    return dt * (best + u[:, 2] * vz)


def lower_bound_steps(goal, lo, hi, dt: float, dist: float, head: float, max_n: int) -> dict[str, torch.Tensor]:
    """Per goal ``[G, 4]`` (x, y, z, ψ from a start at the origin, heading 0, at rest): proven minimum steps.

    ``lo, hi`` from :func:`velocity_boxes`. Returns, as int64 ``[G]`` (``max_n + 1`` where not reachable
    within ``max_n``): ``position`` (step 3 alone), ``heading`` (step 4 alone) and ``bound``, the first N
    at which both hold *together*: at horizon N the heading must end within ``head`` of ψ_g, so each
    θ_k (k < N) also lies within ``head`` of ψ_g minus what the ω boxes can turn from k to N; step 3 then
    takes that narrower interval. At least 1.
    """
    zero = torch.zeros(1, dtype=torch.float64)
    turn_lo = torch.cat((zero, torch.cumsum(lo[:-1, 3] * dt, 0)))  # θ_k bounds from the start, k = 0..max_n
    turn_hi = torch.cat((zero, torch.cumsum(hi[:-1, 3] * dt, 0)))
    psi = goal[:, 3]
    if float(turn_hi[-1].clamp_min(-turn_lo[-1])) + float(psi.abs().max()) + head >= 2 * math.pi:
        raise RuntimeError("headings a full turn away are reachable: the bound does not handle the wrap")
    d0 = goal[:, :3].norm(dim=-1)
    u = goal[:, :3] / d0.clamp_min(1e-12).unsqueeze(-1)
    need = (d0 - dist).clamp_min(0.0)

    def first(ok):  # ok [max_n + 1, G] for N = 0..max_n
        n = torch.arange(max_n + 1).unsqueeze(-1).expand_as(ok)
        return torch.where(ok, n, max_n + 1).min(0).values

    # the two conditions apart
    free = _progress_bound(u, lo, hi, turn_lo[:max_n].unsqueeze(-1).expand(-1, len(psi)),
                           turn_hi[:max_n].unsqueeze(-1).expand(-1, len(psi)), dt)
    ok_pos = torch.cat((need.eq(0).unsqueeze(0), torch.cumsum(free, 0) > need), 0)
    ok_yaw = torch.stack([_nearest_distance(psi, turn_lo[n], turn_hi[n]) for n in range(max_n + 1)]) < head
    # together: for each horizon N, the heading interval of every step k < N narrowed by the end condition
    ok_both = [need.eq(0) & ok_yaw[0]]
    for n in range(1, max_n + 1):
        left_lo = (turn_lo[n] - turn_lo[:n]).unsqueeze(-1)  # what ω can turn from step k to N, k = 0..N−1
        left_hi = (turn_hi[n] - turn_hi[:n]).unsqueeze(-1)
        th_lo = torch.maximum(turn_lo[:n].unsqueeze(-1), psi - head - left_hi)
        th_hi = torch.minimum(turn_hi[:n].unsqueeze(-1), psi + head - left_lo)
        feasible = (th_lo <= th_hi).all(0) & ok_yaw[n]
        reach = _progress_bound(u, lo, hi, th_lo, torch.maximum(th_lo, th_hi), dt).sum(0)
        ok_both.append(feasible & ((need == 0) | (reach > need)))
    n_pos, n_yaw, n_both = first(ok_pos), first(ok_yaw), first(torch.stack(ok_both))
    return {"position": n_pos, "heading": n_yaw, "bound": torch.maximum(n_both, torch.ones_like(n_both))}


def bin_masks(key: torch.Tensor, bins=DIST_BINS, unit: str = "m") -> dict[str, torch.Tensor]:
    """Label ("lo-hi unit") -> boolean mask of the entries of ``key`` in that bin (default goal distance)."""
    return {f"{a:.2f}-{b:.2f} {unit}": (key >= a) & (key < b) for a, b in zip(bins[:-1], bins[1:])}


def binned(values: torch.Tensor, key: torch.Tensor, bins=DIST_BINS, unit: str = "m") -> dict[str, float]:
    """Mean of ``values`` (NaN entries left out) per bin of ``key`` (:func:`bin_masks`)."""
    keep = ~values.double().isnan()
    return {label: round(float(values[m & keep].double().mean()), 2) if (m & keep).any() else None
            for label, m in bin_masks(key, bins, unit).items()}


def goals_and_bound(goals: int, seed: int, max_steps: int, preset: str = "report_code"):
    """The env's first ``goals`` goals for ``seed`` (as waypoint_min_time draws them) and their bounds."""
    env = envs.make("waypoint", model="bluerov2_4dof", batch_size=[goals], preset=preset, disturbance=False, seed=seed)
    td = env.reset()
    state = td["state"].double()
    if state[:, :3].abs().max() > 0 or state[:, 3].abs().max() > 0 or state[:, 4:].abs().max() > 0:
        raise RuntimeError("the bound assumes a start at the origin, heading 0, at rest (report_code)")
    goal = td["goal"].double()
    params = env.params[0].apply(lambda t: t.double() if t.is_floating_point() else t)
    lo, hi = velocity_boxes(params, env.model.dt, max_steps)
    return goal, lower_bound_steps(goal, lo, hi, env.model.dt, env.success_distance, env.success_heading, max_steps), (lo, hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    goal, b, (lo, hi) = goals_and_bound(args.goals, args.seed, args.max_steps)
    d0 = goal[:, :3].norm(dim=-1)
    top = torch.maximum(lo[-1].abs(), hi[-1].abs())
    print(json.dumps({
        "preset": "report_code", "goals": args.goals, "seed": args.seed,
        "mean_bound_steps": round(float(b["bound"].double().mean()), 2),
        "mean_position_only": round(float(b["position"].double().mean()), 2),
        "mean_heading_only": round(float(b["heading"].double().mean()), 2),
        "bound_by_goal_distance": binned(b["bound"], d0),
        "bound_by_goal_heading": binned(b["bound"], goal[:, 3].abs(), HEADING_BINS, "rad"),
        "speed_bounds_after_max_steps": {"vx": round(float(top[0]), 3), "vy": round(float(top[1]), 3),
                                         "vz": round(float(top[2]), 3), "omega": round(float(top[3]), 3)},
    }, indent=2))


if __name__ == "__main__":
    main()
