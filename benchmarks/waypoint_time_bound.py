"""How short can a 4-DOF waypoint episode be? A rough per-episode bound.

    python benchmarks/waypoint_time_bound.py [--episodes 100000]

For goals drawn as the ``report_code`` preset draws them (uniform in the
1 m ball, goal heading U(−π/2, π/2), success at 0.1 m and 0.2 rad), without
disturbance, each episode needs at least

* ``t_pos``: the steps full surge from rest takes to cover ``d − 0.1`` m
  (the model's fastest single axis, 0.84 m/s top speed), and
* ``t_yaw``: the steps full yaw from rest takes to turn ``|Δψ| − 0.2`` rad,

and the bound is ``max(t_pos, t_yaw)`` (both done at once). This bound is
not a strict one: moving along a combination of surge, sway and heave is
faster than surge alone (up to 1.17 m/s along the one diagonal that uses all
three at full speed). The bound is meant to show the order of the
achievable mean episode length, not to be exact. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from envs.vehicles.bluerov2_4dof import BlueROV2_4DOF


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100_000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = BlueROV2_4DOF(disturbance=False)
    p = model.default_params([2], dtype=torch.float64)
    s = torch.zeros(2, 8, dtype=torch.float64)
    full = torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 1.0]], dtype=torch.float64)
    dist, ang = [0.0], [0.0]
    for _ in range(80):
        s = model.step(s, full, p)
        dist.append(s[0, 0].item())
        ang.append(s[1, 3].item())
    dist, ang = torch.tensor(dist), torch.tensor(ang)
    g = torch.Generator().manual_seed(0)
    n = args.episodes
    r = torch.rand(n, generator=g, dtype=torch.float64) ** (1 / 3)
    dpsi = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * math.pi
    t_pos = torch.searchsorted(dist, (r - 0.1).clamp_min(0))
    t_yaw = torch.searchsorted(ang, (dpsi.abs() - 0.2).clamp_min(0))
    bound = torch.maximum(torch.maximum(t_pos, t_yaw), torch.ones_like(t_pos))
    print(json.dumps({
        "episodes": n,
        "mean_steps_position_only": round(float(t_pos.double().mean()), 2),
        "mean_steps_heading_only": round(float(t_yaw.double().mean()), 2),
        "mean_steps_bound": round(float(bound.double().mean()), 2),
        "steps_full_surge_to_0.9m": int(torch.searchsorted(dist, torch.tensor(0.9, dtype=torch.float64))),
    }, indent=2))


if __name__ == "__main__":
    main()
