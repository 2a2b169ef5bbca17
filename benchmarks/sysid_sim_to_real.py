"""Sim-to-real for ``torchsub fit``: waypoint policies trained on the default, the true and the fitted vehicle,
flown on the true one (prints JSON; docs/results/system-identification.md, "Sim-to-real").

For every seed and every vehicle the policy is trained on, exactly that section's commands, run here as
subprocesses so the figures are theirs:

* ``torchsub train waypoint --algo ppo --model bluerov2_6dof --frame vectored_6dof [--parameters P] --seed S``
* ``torchsub eval R --parameters TRUTH --json``: 1000 episodes in the sim on the true vehicle (success and mean
  length in decisions of 0.1 s);
* with ``--sitl`` (inside ``netns-run``, ``ARDUSUB_SITL`` set): ``torchsub export R --out R.pt`` and
  ``torchsub fly R.pt --target sitl --bridge-parameters TRUTH --no-steps --instance I``: 20 chained goals on ArduSub
  SITL whose bridge runs the true vehicle (success, mean time to goal, path RMS against the policy's own sim).

Then per vehicle the mean and spread over the seeds. Usage:
``python benchmarks/sysid_sim_to_real.py --fit runs/sysid/fit01t.json --seeds 0 1 2 --out runs/sysid/s2r [--sitl]``
(about 40 s of training per policy; a SITL flight about 2 min). A policy already trained in ``--out`` on the same
parameters, and its flight already flown (its ``.sitl.json``), are reused: an interrupted run resumes. A policy there
trained on other parameters stops the run with an error.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

TRUTH = Path(__file__).parent / "sysid" / "heavy_truth.json"


def run(args: list[str]) -> str:
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", type=Path, required=True, help="the fitted parameter file (torchsub fit --out)")
    ap.add_argument("--truth", type=Path, default=TRUTH, help="the true vehicle (the SITL bridge's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("runs/sysid/s2r"))
    ap.add_argument("--sitl", action="store_true", help="also fly each policy on ArduSub SITL (inside netns-run)")
    ap.add_argument("--instance", type=int, default=3)
    args = ap.parse_args()
    for p in (args.fit, args.truth):
        if not p.is_file():
            raise SystemExit(f"{p} does not exist")
    exe = str(Path(sys.executable).with_name("torchsub"))
    vehicles = {"default": None, "truth": str(args.truth.resolve()), "fitted": str(args.fit.resolve())}
    rows = []
    for seed in args.seeds:
        for name, params in vehicles.items():
            rd = args.out / f"{name}-s{seed}"
            trained = False
            if (rd / "config.json").is_file():  # trained before: only if on these parameters (else a stale result)
                was = json.loads((rd / "config.json").read_text())["env"].get("parameters")
                if was != params:
                    raise SystemExit(f"{rd} was trained on parameters {was}, not {params}: give another --out")
            else:
                run([exe, "train", "waypoint", "--algo", "ppo", "--model", "bluerov2_6dof", "--frame", "vectored_6dof",
                     "--seed", str(seed), "--out", str(rd)] + (["--parameters", params] if params else []))
                trained = True
            ev = json.loads(run([exe, "eval", str(rd), "--parameters", str(args.truth), "--json"]))
            row = {"trained_on": name, "seed": seed, "sim_success_on_truth": ev["success_rate"],
                   "sim_mean_length_on_truth": round(ev["mean_length"], 3)}
            if args.sitl:
                pt = args.out / f"{name}-s{seed}.pt"
                js = args.out / f"{name}-s{seed}.sitl.json"
                if trained or not js.is_file():  # a flight of this very policy, already flown, is read (a resumed run)
                    run([exe, "export", str(rd), "--out", str(pt), "--no-onnx"])
                    run([exe, "fly", str(pt), "--target", "sitl", "--bridge-parameters", str(args.truth), "--no-steps",
                         "--instance", str(args.instance), "--out", str(js)])
                o = json.loads(js.read_text())["overall"]
                row.update(sitl_success=o["sitl_success_rate"], sitl_mean_time_s=o["sitl_mean_time_s"],
                           own_sim_mean_time_s=o["sim_mean_time_s"], path_rms_m_mean=o.get("path_rms_m_mean"))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    summary = {}
    for name in vehicles:
        mine = [r for r in rows if r["trained_on"] == name]
        summary[name] = {}
        for key in mine[0]:
            vals = [r[key] for r in mine if r.get(key) is not None]  # a flight with no goal held has no time
            if key in ("trained_on", "seed") or not vals:
                continue
            summary[name][key] = {"mean": round(statistics.fmean(vals), 4), "min": min(vals), "max": max(vals),
                                  "n": len(vals)}
    print(json.dumps({"truth": str(args.truth), "fit": str(args.fit), "seeds": args.seeds, "rows": rows,
                      "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
