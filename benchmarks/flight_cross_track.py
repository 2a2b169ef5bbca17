"""Cross-track error of a runner flight log against the dense reference path (prints JSON).

    torchsub fly policy.pt ... --trajectory lemniscate --size 3 --spacing 0.5 --log lem.csv > lem.json
    python benchmarks/flight_cross_track.py lem.csv lem.json --shape lemniscate --size 3

The goals are offsets from where the vehicle started flying, so the path is
placed at the summary's ``origin_ned`` (plus ``--origin``, as given to the
runner). Distance: each logged telemetry position to the nearest point of the
path sampled every 5 mm.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from torchsub.deploy.flightlog import read_flight_log
from torchsub.envs.trajectories import trajectory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log", help="the runner's --log CSV")
    ap.add_argument("summary", help="the runner's printed summary JSON (for origin_ned)")
    ap.add_argument("--shape", required=True, choices=["helix", "lemniscate", "square", "line"])
    ap.add_argument("--size", type=float, default=2.0)
    ap.add_argument("--origin", type=float, nargs=3, default=(0.0, 0.0, 0.0))
    args = ap.parse_args()
    text = open(args.summary).read()
    summary = json.loads(text[text.index("{"):])
    _, cycles, _ = read_flight_log(args.log)
    pos = torch.tensor([[float(c["n"]), float(c["e"]), float(c["d"])] for c in cycles if math.isfinite(c["n"])])
    key = {"helix": "radius", "line": "length"}.get(args.shape, "size")
    path = trajectory(args.shape, spacing=0.005, **{key: args.size})[:, :3].float()
    path = path + torch.tensor(summary["origin_ned"]) + torch.tensor(args.origin)
    d = torch.cdist(pos, path).min(1).values
    print(json.dumps({"cycles": len(pos), "cross_track_rms_m": round(float(d.square().mean().sqrt()), 4),
                      "cross_track_max_m": round(float(d.max()), 4),
                      "goals_reached": len(summary["goals_reached"]), "goals": summary["goals"],
                      "last_goal_t_s": summary["goals_reached"][-1]["t_s"] if summary["goals_reached"] else None}))


if __name__ == "__main__":
    main()
