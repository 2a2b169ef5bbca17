"""How much of ``torchsub fit``'s error on SITL is the EKF's? The same dives fitted on the simulator's truth.

ArduSub SITL writes its simulator's true state into its own DataFlash log (``SIM2``: position and velocity
NED at the physics rate; our bridge's state). This refits ``torchsub fit``'s dives with the positions taken
from ``SIM2`` instead of the EKF's ``XKF1`` (attitude, gyro and motor outputs as the fit reads them), at the
input lead the fit chose, and prints each parameter against the truth, beside the EKF fit's. A real vehicle
has no ``SIM2``: this separates the estimator's error from the method's, nothing more.

Usage: ``python benchmarks/sysid_truth_states.py runs/sysid/fit01t.json`` (the fit's parameter file: its
logs, lead and values are read from it; about 5 min for two 3-min dives).

``--positions ekf`` refits on the EKF's own positions instead (the fit's data, without its scans, jackknife and
timing refits), and ``--anchor-start`` starts every segment at its first measured position instead of fitting it
(``envs.sysid.fit(start_position=False)``): together, what fitting the start position does to the same dives.
It also prints how the EKF's north position moves in each log (:func:`ekf_north_steps`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchsub.deploy import ardulog
from torchsub.deploy.fit import _model
from torchsub.envs import sysid
from torchsub.envs.sysid import ITERS
from torchsub.envs.vehicles.parameter_file import load_parameter_file

TRUTH = Path(__file__).parent / "sysid" / "heavy_truth.json"


def truth_positions(log: ardulog.DiveLog) -> torch.Tensor:
    """``SIM2`` positions ``[N, 3]`` on the log's grid (the grid's clock: the sources' common start)."""
    from pymavlink import mavutil

    bin_path, tlog = ardulog.split_log_arg(log.path)
    rows, _ = ardulog._read_messages(bin_path, "bin")
    firsts = [float(ardulog._table(rows[k], [c], bin_path, k)[0][0]) for k, c in (("XKF1", "PN"), ("XKQ", "Q1"),
                                                                                    ("IMU", "GyrX"))]
    if tlog is not None:
        trows, _ = ardulog._read_messages(tlog, "tlog")
        firsts.append(float(ardulog._servo_table(trows, tlog)[0][0]))
    else:
        firsts.append(float(ardulog._table(rows["RCOU"], ["C1"], bin_path, "RCOU")[0][0]))
    m = mavutil.mavlink_connection(str(bin_path))
    sim = []
    while (msg := m.recv_match(type="SIM2")) is not None:
        sim.append((msg.TimeUS * 1e-6, {"PN": msg.PN, "PE": msg.PE, "PD": msg.PD}))
    if not sim:
        raise SystemExit(f"{bin_path} has no SIM2 records (not a SITL log)")
    ts, pos = ardulog._table(sim, ["PN", "PE", "PD"], bin_path, "SIM2")
    return ardulog._interp(ts, pos, log.t + max(firsts))


def ekf_north_steps(log: ardulog.DiveLog) -> dict:
    """How the EKF's north position moves, from the raw ``XKF1`` (core 0) of the log's ``.bin``: the share of samples
    that repeat the one before, and the share of the moves that are whole multiples (within 5 % of a step) of the
    GPS's latitude grid, 1e-7° = 1.113 cm (at random: 10 %)."""
    bin_path, _ = ardulog.split_log_arg(log.path)
    rows, _ = ardulog._read_messages(bin_path, "bin")
    _, pn = ardulog._table(rows["XKF1"], ["PN"], bin_path, "XKF1")
    d = torch.diff(pn[:, 0].double())
    moves = d[d.abs() > 1e-6] / 0.011132
    return {"xkf1_north_repeat_share": round(float((d.abs() <= 1e-6).double().mean()), 3),
            "north_moves_on_gps_grid_share": round(float(((moves - moves.round()).abs() < 0.05).double().mean()), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit", type=Path, help="a parameter file written by torchsub fit (its logs and lead are used)")
    ap.add_argument("--truth", type=Path, default=TRUTH)
    ap.add_argument("--iters", type=int, default=ITERS, help="L-BFGS iterations (default: torchsub fit's)")
    ap.add_argument("--positions", choices=("truth", "ekf"), default="truth",
                    help="fit on SITL's SIM2 positions (truth) or on the EKF's XKF1 (the fit's own data)")
    ap.add_argument("--anchor-start", action="store_true",
                    help="start each segment at its first measured position (not fitted)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    doc = json.loads(args.fit.read_text())
    fit = doc["fit"]
    model = _model(doc["model"], fit["frame"], fit["prior"], 0.1)
    lead, mean = float(fit["input_lead_s"]), fit.get("inputs", "mean") == "mean"
    acc_lead = fit.get("accel_lead_s")  # None: a fit without the accelerometer
    records, gaps, steps = [], [], []
    for p in fit["logs"]:
        log = ardulog.read_log(p)
        g = truth_positions(log)
        d = (log.pos_ned - g)[log.valid]
        gaps.append(round(float((d - d.mean(0)).norm(dim=-1).square().mean().sqrt()), 4))
        steps.append(ekf_north_steps(log))
        if args.positions == "truth":
            log.pos_ned = g
        records.append(ardulog.to_record(log, model, lead, mean=mean, accel_lead_s=acc_lead))
    res = sysid.fit(model, records, iters=args.iters, blocks=0, start_position=not args.anchor_start)
    truth = load_parameter_file(args.truth, doc["model"])
    ekf = {r["name"]: r["value"] for r in fit["report"]}
    rows = []
    for r in res.report:
        key, _, idx = r["name"].partition("[")
        t = truth[key][int(idx[:-1])] if idx else truth[key]
        rows.append({"name": r["name"], "truth": t, "refit": round(r["value"], 5),
                     "rel_error": round(r["value"] / t - 1, 4) if t else None,
                     "on_ekf": ekf.get(r["name"]), "ekf_rel_error": round(ekf[r["name"]] / t - 1, 4)
                     if t and r["name"] in ekf else None})
        print(f"{r['name']:<22} truth {t:9.4f}  refit {r['value']:9.4f} "
              + (f"({rows[-1]['rel_error']:+.1%})" if t else "") + f"  the fit {ekf.get(r['name'], float('nan')):9.4f} "
              + (f"({rows[-1]['ekf_rel_error']:+.1%})" if t else ""))
    print(json.dumps({"logs": fit["logs"], "positions": args.positions, "start_position": not args.anchor_start,
                      "iters": args.iters, "input_lead_s": lead, "accel_lead_s": acc_lead, "ekf_position_rms_vs_truth_m": gaps,
                      "ekf_north_steps": steps,
                      "loss_refit": round(res.loss, 1), "loss_on_ekf": fit.get("loss"), "rows": rows}))


if __name__ == "__main__":
    main()
