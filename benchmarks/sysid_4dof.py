"""The report's 4-DOF identification, reproduced by ``torchsub fit`` from a telemetry log (prints JSON).

1. The MAVLink test vehicle (``deploy.loopback``, NOT ArduSub) runs the report's
   4-DOF model with its identified per-step disturbance, in real time, on UDP.
2. ``fly_plan`` flies the standard frame's dive plan (``torchsub fit --plan``)
   in MANUAL over MAVLink and records the telemetry as a ``.tlog``
   (``SERVO_OUTPUT_RAW``, ``ATTITUDE``, ``LOCAL_POSITION_NED`` at 50 Hz).
3. ``torchsub fit`` (``deploy.fit.fit_logs``, model ``bluerov2_4dof``) fits
   the report's 15 coefficients and the disturbance's mean and covariance,
   from a prior far from them (gains halved, damping doubled, cross terms
   zeroed), and the result is compared with the report's values.

Usage: ``python benchmarks/sysid_4dof.py --out runs/sysid4`` (the flight takes the plan's 3 min;
``--fit-only`` refits an existing ``dive4.tlog``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from torchsub import envs
from torchsub.deploy.diveplan import dive_plan, fly_plan
from torchsub.deploy.fit import fit_logs
from torchsub.deploy.loopback import LoopbackVehicle
from torchsub.envs.vehicles.parameter_file import load_parameter_file, save_parameter_file


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/sysid4"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fit-only", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    tlog = args.out / "dive4.tlog"
    t0 = time.monotonic()
    if not args.fit_only:
        vehicle = LoopbackVehicle(port=0, model="bluerov2_4dof", model_options={"disturbance": True},
                                  params={"JS_GAIN_DEFAULT": 1.0}, seed=args.seed).start()
        try:
            print(f"flying the plan on the test vehicle (udp {vehicle.address[1]}), {tlog} ...", file=sys.stderr)
            flight = fly_plan(f"udpout:127.0.0.1:{vehicle.address[1]}", dive_plan("vectored", args.seed), record=tlog)
        finally:
            vehicle.stop()
    else:
        flight = None
    truth = envs.make_model("bluerov2_4dof").parameter_values()
    prior = dict(truth)
    prior["gain"] = [0.5 * v for v in truth["gain"]]
    prior["lin"] = [2.0 * v for v in truth["lin"]]
    prior["quad"] = [2.0 * v for v in truth["quad"]]
    prior["cross"] = [0.0, 0.0, 0.0]
    prior["dist_mean"] = [0.0] * 4
    prior_path = save_parameter_file(args.out / "prior4.json", "bluerov2_4dof", prior,
                                     "the report's coefficients with gains halved, damping doubled, cross terms 0")
    res = fit_logs([tlog], model="bluerov2_4dof", prior=str(prior_path), out=args.out / "fit4.json",
                   leads=(0.0, 0.05, 0.1))
    fitted = load_parameter_file(args.out / "fit4.json", "bluerov2_4dof")
    rows = []
    for key in ("lin", "quad", "cross", "gain", "dist_mean"):
        for j, (t, f) in enumerate(zip(truth[key], fitted[key])):
            rep = next(r for r in res["report"] if r["name"] == f"{key}[{j}]")
            rows.append({"name": f"{key}[{j}]", "report": t, "fitted": round(f, 5),
                         "rel_error": round(f / t - 1, 4) if abs(t) > 1e-6 else None,
                         "std": round(rep["std_jackknife"], 5), "pinned": rep["pinned"]})
    cov_t = torch.tensor(truth["dist_cov"]).reshape(4, 4)
    cov_f = torch.tensor(fitted["dist_cov"]).reshape(4, 4)
    print(json.dumps({"flight": flight, "input_lead_s": res["input_lead_s"], "chi2_reduced": res["chi2_reduced"],
                      "segments": res["segments"], "coefficients": rows,
                      "disturbance_std": {"report": [round(float(v), 4) for v in cov_t.diagonal().sqrt()],
                                          "fitted": [round(float(v), 4) for v in cov_f.diagonal().sqrt()]},
                      "wall_s": round(time.monotonic() - t0, 1)}, indent=1))


if __name__ == "__main__":
    main()
