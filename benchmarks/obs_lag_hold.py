"""How an exported waypoint policy holds its goals when its observations arrive late; prints one JSON object.

    python benchmarks/obs_lag_hold.py POLICY.pt [--goals 200] [--lags 0 1 2 3] [--hold-s 1.0] [--seconds 8] [--seed 0]
        [--parameters FILE]

The policy's own model (its manifest: model, frame, flight mode) flies
``--goals`` seeded goals (offsets uniform in the ±0.6 m cube, headings in
±1.5 rad, from rest at the origin) for ``--seconds``, with the observation
delayed by each of ``--lags`` decisions (the first one repeated until there
are enough). A goal counts as held when the vehicle stays within the
policy's success thresholds for ``--hold-s`` (``torchsub fly --target sitl``'s
test). Also the late depth error's spread (std over the last half, mean
over goals): a limit cycle shows there first. Why: ArduSub SITL's EKF depth
lags the truth by ~0.2 s (docs/assisted-modes.md). ``--parameters``: fly
a vehicle other than the policy's own (a parameter file or set), the same
test of a policy trained on one model flown on another.
"""

from __future__ import annotations

import argparse
import json

import torch


def hold_test(pol, man, model, lags, goals: int = 200, hold_s: float = 1.0, seconds: float = 8.0, seed: int = 0) -> dict:
    """Per lag (decisions): the share of ``goals`` seeded goals held ``hold_s`` within the policy's success thresholds
    by ``model`` (module docstring), and the late depth error's spread. ``pol``/``man``: :func:`torchsub.deploy.export.load_policy`."""
    from torchsub.envs.tasks.waypoint import observe

    sd, sh = float(man["success_distance_m"]), float(man["success_heading_rad"])
    B = goals
    g = torch.Generator().manual_seed(seed)
    goal = torch.cat(((torch.rand(B, 3, generator=g) * 2 - 1) * 0.6, (torch.rand(B, 1, generator=g) * 2 - 1) * 1.5), -1)
    goal = model.pose_from_ned(goal[:, :3], goal[:, 3])
    params = model.default_params([B])
    steps, hold = int(round(seconds / model.dt)), int(round(hold_s / model.dt))
    out = {}
    for lag in lags:
        state = model.initial_state(torch.zeros(B, 3), torch.zeros(B))
        history, run, held, dz = [], torch.zeros(B), torch.zeros(B, dtype=torch.bool), []
        for _ in range(steps):
            obs, _ = observe(model, state, goal, man.get("offset_frame", "body"))
            history.append(obs)
            with torch.no_grad():
                action = pol(history[max(0, len(history) - 1 - lag)]).clamp(-1, 1)
            state = model.step(state, action, params)
            _, heading = observe(model, state, goal, man.get("offset_frame", "body"))
            inside = ((goal[:, :3] - model.position(state)).norm(dim=-1) < sd) & (heading.abs() < sh)
            run = torch.where(inside, run + 1, torch.zeros_like(run))
            held |= run > hold
            dz.append(model.position(state)[:, 2] - goal[:, 2])
        dz = torch.stack(dz, 1)
        out[str(lag)] = {"lag_s": round(lag * model.dt, 3), "held": round(float(held.float().mean()), 4),
                         "late_depth_error_std_m": round(float(dz[:, steps // 2:].std(1).mean()), 4)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--goals", type=int, default=200)
    ap.add_argument("--lags", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--hold-s", type=float, default=1.0)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parameters", default=None, help="the vehicle flown (default: the policy's own)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from torchsub import envs
    from torchsub.deploy.export import load_policy

    pol, man = load_policy(args.policy)
    opts = dict(man.get("model_options", {}))
    if args.parameters is not None:
        opts["parameters"] = args.parameters
    model = envs.make_model(man["model"], **opts)
    out = {"policy": str(args.policy), "model_options": opts, "goals": args.goals, "hold_s": args.hold_s,
           "lags": hold_test(pol, man, model, args.lags, args.goals, args.hold_s, args.seconds, args.seed)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
