"""Does the motor outputs' sampling alone bias ``torchsub fit``, and what fixes it? (prints JSON)

The dive plan flown in the sim on the validation's true vehicle
(``benchmarks/sysid/heavy_truth.json``) at 100 Hz, noise-free, with the plan's
rows changing between grid points (at 0.037 s + k·0.1 s, as a pilot's input
does). The record the fit gets is exact in its states; only its inputs are
what a log gives: the outputs sampled at a real DataFlash dive log's own
``RCOU`` time stamps (their intervals: median 0.1 s, up to 0.5 s), or with
``--interval S`` every S seconds (a ``.tlog``'s ``SERVO_OUTPUT_RAW`` stream), then
held onto the 0.1 s grid with each input lead of ``--leads`` (``--mean``: the
hold's mean over each step, :func:`torchsub.deploy.ardulog.held_outputs`). Every fitted
parameter's error against the truth is printed per lead.

Usage: ``python benchmarks/sysid_sampling.py --log runs/sysid/dive0.bin`` (the log whose RCOU timing is
borrowed), ``python benchmarks/sysid_sampling.py --interval 0.02 --mean --leads 0 0.02``; ~1 min per lead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchsub import envs
from torchsub.deploy import ardulog
from torchsub.deploy.diveplan import dive_plan
from torchsub.envs import sysid
from torchsub.envs.vehicles.parameter_file import load_parameter_file

TRUTH = Path(__file__).parent / "sysid" / "heavy_truth.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--log", type=Path, help="a DataFlash dive log whose RCOU time stamps are used")
    src.add_argument("--interval", type=float, help="sample the outputs every this many seconds instead")
    ap.add_argument("--mean", action="store_true", help="each step's input: the hold's mean over the step")
    ap.add_argument("--leads", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    ap.add_argument("--iters", type=int, default=80)
    args = ap.parse_args()
    torch.set_num_threads(1)
    frame, phase = "vectored_6dof", 0.037
    truth = envs.make_model("bluerov2_6dof", frame=frame, parameters=str(TRUTH), dt=0.01, substeps=1,
                            action_mode="thrusters")
    params = truth.default_params([1], dtype=torch.float64)
    pilot = envs.make_model("bluerov2_6dof", frame=frame)
    plan = dive_plan(frame, 0)
    rows = [pilot.thruster_outputs(torch.tensor([[a[k] for k in pilot.action_names]], dtype=torch.float64))[0]
            for _, a in plan]

    def out_at(t: float) -> torch.Tensor:
        if t < phase:
            return torch.zeros_like(rows[0])
        return rows[min(int((t - phase) // 0.1), len(rows) - 1)]

    horizon_s = plan[-1][0] + 0.6
    x = truth.initial_state(torch.tensor([[0.0, 0.0, 10.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states = []
    for i in range(int(horizon_s / 0.01)):
        if i % 10 == 0:
            states.append(x[0].clone())
        x = truth.step(x, out_at(i * 0.01).unsqueeze(0), params)
    states = torch.stack(states)
    n = len(states)
    if args.log is not None:
        log_rows, _ = ardulog._read_messages(args.log, "bin")
        t_rc, _ = ardulog._table(log_rows["RCOU"], ["C1"], str(args.log), "RCOU")
        ts = 0.02 + torch.cumsum((t_rc[1:] - t_rc[:-1]).clamp(max=0.5), 0)
    else:
        if not (0.001 <= args.interval <= 0.5):
            raise SystemExit(f"--interval must be in [0.001, 0.5] s, got {args.interval}")
        ts = 0.005 + args.interval * torch.arange(int(horizon_s / args.interval) + 1, dtype=torch.float64)
    ts = ts[ts < horizon_s].contiguous()
    samples = torch.stack([out_at(float(t)) for t in ts])
    grid = torch.arange(n, dtype=torch.float64) * 0.1
    model = envs.make_model("bluerov2_6dof", frame=frame, action_mode="thrusters")
    tv = load_parameter_file(TRUTH, "bluerov2_6dof")
    out = {"log": str(args.log) if args.log else None, "output_interval_s": round(float((ts[1:] - ts[:-1]).median()), 4),
           "mean": args.mean, "leads": {}}
    for lead in args.leads:
        inputs = ardulog.held_outputs(ts, samples, grid, lead, 0.1 if args.mean else None)
        rec = sysid.Record(states, inputs, torch.ones(n, dtype=torch.bool), 0.1)
        res = sysid.fit(model, [rec], iters=args.iters, blocks=0)
        errs = {}
        for r in res.report:
            key, _, idx = r["name"].partition("[")
            t = tv[key][int(idx[:-1])] if idx else tv[key]
            if t:
                errs[r["name"]] = round(r["value"] / t - 1, 4)
        out["leads"][str(lead)] = {"loss": round(res.loss, 1), "rel_error": errs}
        print(f"lead {lead}: loss {res.loss:.0f}", flush=True)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
