"""The square of docs/results/deployment.md, flown N times on a fresh test vehicle each, from different start states.

    python benchmarks/square_flights.py runs/main.pt --flights 20 --out runs/square    # about 35 s a flight

Each flight starts ``torchsub serve test-vehicle`` (its own port and disturbance seed), waits 2-6 s (the vehicle drifts
in its identified disturbance meanwhile, so every flight starts elsewhere, and the runner arms it at a different
time after its boot: the pilot-input failsafe's window, docs/results/deployment.md,
"Deployment of the main job's policy"), then flies ``torchsub fly POLICY
--arm --trajectory square --size 2 --spacing 0.5``. Prints one JSON line per flight and a summary: goals reached,
wall time, start offset, how the flight ended.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path


def fly(policy: Path, seed: int, port: int, wait_s: float, out: Path) -> dict:
    vehicle = subprocess.Popen(["torchsub", "serve", "test-vehicle", "--port", str(port), "--seed", str(seed), "--duration", "200"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(wait_s)
        cmd = ["torchsub", "fly", str(policy), "--target", f"udpout:127.0.0.1:{port}", "--arm", "--trajectory",
               "square", "--size", "2", "--spacing", "0.5", "--log", str(out / f"square_{seed}.csv")]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=150)
    finally:
        vehicle.terminate()
        vehicle.wait(timeout=10)
    try:
        s = json.loads(run.stdout)
    except json.JSONDecodeError:
        return {"seed": seed, "error": run.stderr.strip().splitlines()[-1:] or ["no output"]}
    return {"seed": seed, "wait_s": wait_s, "goals": s["goals"], "reached": len(s["goals_reached"]),
            "wall_time_s": s["wall_time_s"], "start_offset_m": round(math.dist(s["origin_ned"], (0, 0, 0)), 3),
            "ended": s.get("ended"), "warnings": s["warnings"], "exit": run.returncode}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", type=Path, help="an exported 4-DOF waypoint policy (.pt), e.g. the main job's")
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--port", type=int, default=14600, help="first UDP port (one per flight)")
    ap.add_argument("--out", type=Path, default=Path("runs/square"), help="folder for the flight logs")
    args = ap.parse_args()
    if not args.policy.is_file():
        ap.error(f"no policy file {args.policy} (torchsub export RUN --out FILE)")
    if not 1 <= args.flights <= 1000:
        ap.error(f"--flights must be in [1, 1000], got {args.flights}")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(1, args.flights + 1):
        row = fly(args.policy, i, args.port + i, 2.0 + i % 5, args.out)
        rows.append(row)
        print(json.dumps(row), flush=True)
    done = [r for r in rows if r.get("reached") == r.get("goals")]
    print(json.dumps({"flights": len(rows), "all_goals_reached": len(done),
                      "wall_time_s": [min(r["wall_time_s"] for r in done), max(r["wall_time_s"] for r in done)] if done else None,
                      "max_start_offset_m": max((r.get("start_offset_m", 0.0) for r in rows), default=None)}))
    sys.exit(0 if len(done) == len(rows) else 1)


if __name__ == "__main__":
    main()
