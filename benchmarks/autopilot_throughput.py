"""Throughput of the 6-DOF env with ArduSub's assisted modes on against MANUAL; prints one JSON object.

    python benchmarks/autopilot_throughput.py [--threads 1] [--batch 4096] [--seconds 2] [--repeats 5] [--compile]
        [--rates 40] [--frames vectored vectored_6dof]

For each frame and mode (``manual``, ``stabilize``, ``alt_hold``; the
assisted ones at each ``--rates`` controller rate) the figures of
``benchmarks/env_throughput.py`` (its ``bench_model``: the physics alone,
TorchRL's ``env.step``, and ``step_and_maybe_reset`` as a collector runs it,
waypoint ``report_code`` goals, random actions), and each assisted figure as
a fraction of MANUAL's (``*_vs_manual``). The assisted modes' tasks end an
episode at 20° of roll or pitch, so their episodes are shorter under random
actions: more resets per step, which ``env_auto_reset`` includes.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import bench_model  # noqa: E402  (the one measurement of env throughput)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (set on purpose; default 1)")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--seconds", type=float, default=2.0, help="measuring time per repeat")
    ap.add_argument("--repeats", type=int, default=5, help="measurements per figure (the median is reported)")
    ap.add_argument("--compile", action="store_true", help="also measure with torch.compile")
    ap.add_argument("--rates", type=float, nargs="+", default=[40.0], help="controller rates of the assisted modes (Hz)")
    ap.add_argument("--frames", nargs="+", default=["vectored", "vectored_6dof"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    result = {"threads": args.threads, "batch": args.batch, "torch": torch.__version__,
              "machine": platform.processor() or platform.machine(), "frames": {}}
    for frame in args.frames:
        rows = {"manual": bench_model("bluerov2_6dof", args.batch, args.seconds, args.repeats, frame=frame)}
        if args.compile:
            rows["manual"].update(bench_model("bluerov2_6dof", args.batch, args.seconds, args.repeats, compiled=True,
                                              frame=frame))
        for mode in ("stabilize", "alt_hold"):
            for hz in args.rates:
                opts = dict(frame=frame, mode=mode, autopilot_hz=hz)
                row = bench_model("bluerov2_6dof", args.batch, args.seconds, args.repeats, **opts)
                if args.compile:
                    row.update(bench_model("bluerov2_6dof", args.batch, args.seconds, args.repeats, compiled=True, **opts))
                for k, v in list(row.items()):
                    if not k.endswith("_runs") and k in rows["manual"] and isinstance(v, (int, float)) and k != "compile_s":
                        row[f"{k}_vs_manual"] = round(v / rows["manual"][k], 3)
                rows[f"{mode}@{hz:g}Hz"] = row
        result["frames"][frame] = rows
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
