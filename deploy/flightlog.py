"""The runner's per-cycle flight log (CSV) and its plot.

File layout: line 1 is ``# `` + a JSON object (format, policy model, task,
observation names, action axes, goals as NED offsets (m) from the start
with yaw in rad: the ``origin`` event gives the start, NED); then a CSV with
one row per control cycle (``kind = cycle``) and one per event (``kind =
event``: origin, goal reached, warnings). Columns: time since start (s),
cycle, flag (``stale``, ``stale_disarm``, ``nonfinite``, ``clamped``,
``arrived`` (the last goal reached; neutral sent), ``timeout`` (the last goal
given up) or empty), armed, mode, goal index, telemetry (NED position m,
Euler rad, NED velocity m/s, body rates rad/s, age of the position fix s),
the observation, the action, the pilot command as ``MANUAL_CONTROL`` fields
(what was sent, or its equivalent when the runner sends
``RC_CHANNELS_OVERRIDE``), and the cycle's compute time (ms). Every row is
flushed as written, so an interrupted run keeps its log.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

__all__ = ["FlightLog", "read_flight_log", "plot_flight_log", "FORMAT"]

FORMAT = "torchsub.flightlog/1"
_TEL = ("n", "e", "d", "roll", "pitch", "yaw", "vn", "ve", "vd", "p", "q", "r")


class FlightLog:
    def __init__(self, path: Path, manifest: dict, goals_ned):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.obs_names = list(manifest["observation"]["names"])
        self.act_names = list(manifest["action"]["axes"])
        meta = {"format": FORMAT, "model": manifest["model"], "task": manifest["task"], "preset": manifest.get("preset"),
                "observation": self.obs_names, "action": self.act_names, "goals_ned": [list(g) for g in goals_ned],
                "goals_relative_to_start": True,
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.columns = (["kind", "t_s", "cycle", "flag", "armed", "mode", "goal", *_TEL, "position_age_s"]
                        + [f"obs_{n}" for n in self.obs_names] + [f"act_{a}" for a in self.act_names]
                        + ["mc_x", "mc_y", "mc_z", "mc_r", "compute_ms", "detail"])
        self.f = self.path.open("w", newline="", buffering=1)
        self.f.write("# " + json.dumps(meta) + "\n")
        self.w = csv.DictWriter(self.f, fieldnames=self.columns, restval="")
        self.w.writeheader()

    def cycle(self, t, cycle, tel, goal, obs, action, fields, flag, compute_s):
        row = {"kind": "cycle", "t_s": f"{t:.4f}", "cycle": cycle, "flag": flag, "armed": int(bool(tel.get("armed"))),
               "mode": tel.get("mode", ""), "goal": goal,
               "position_age_s": f"{time.monotonic() - tel['t_position']:.4f}" if "t_position" in tel else "",
               "mc_x": fields["x"], "mc_y": fields["y"], "mc_z": fields["z"], "mc_r": fields["r"],
               "compute_ms": f"{compute_s * 1e3:.3f}"}
        vals = list(tel.get("position", [""] * 3)) + list(tel.get("euler", [""] * 3)) + list(tel.get("velocity", [""] * 3)) + list(tel.get("rates", [""] * 3))
        row.update({k: (f"{v:.5f}" if isinstance(v, float) else v) for k, v in zip(_TEL, vals)})
        if obs is not None:
            row.update({f"obs_{n}": f"{float(v):.5f}" for n, v in zip(self.obs_names, obs.reshape(-1).tolist())})
        if action is not None:
            row.update({f"act_{a}": f"{v:.5f}" for a, v in zip(self.act_names, action)})
        self.w.writerow(row)

    def event(self, t, kind, detail=""):
        self.w.writerow({"kind": "event", "t_s": f"{t:.4f}", "flag": kind, "detail": detail})

    def close(self):
        self.f.close()


def read_flight_log(path: Path) -> tuple[dict, list[dict], list[dict]]:
    """``(meta, cycles, events)`` of a flight log; numbers parsed, empty cells ``nan``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"flight log {path} does not exist")
    with path.open() as f:
        first = f.readline()
        try:
            meta = json.loads(first[2:]) if first.startswith("# ") else None
        except ValueError:
            meta = None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a torchsub flight log (first line must be '# {{\"format\": \"{FORMAT}\", ...}}')")
        rows = list(csv.DictReader(f))

    def num(v):
        if v in ("", None):
            return math.nan
        try:
            return float(v)
        except ValueError:
            return v

    cycles = [{k: (v if k in ("kind", "flag", "detail") else num(v)) for k, v in r.items()} for r in rows if r["kind"] == "cycle"]
    events = [r for r in rows if r["kind"] == "event"]
    return meta, cycles, events


def plot_flight_log(path: Path, out: Path | None = None) -> Path:
    """Top view (path, goals), depth, actions and loop period of a flight log, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta, cyc, events = read_flight_log(path)
    if not cyc:
        raise ValueError(f"{path} has no control cycles to plot")
    out = Path(out) if out is not None else Path(path).with_suffix(".png")
    t = [r["t_s"] for r in cyc]
    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    a = ax[0, 0]
    a.plot([r["e"] for r in cyc], [r["n"] for r in cyc], "-", lw=1.2, label="vehicle")
    origin = next(([float(v) for v in e["detail"].split()] for e in events if e["flag"] == "origin"), [0.0, 0.0, 0.0])
    shift = origin if meta.get("goals_relative_to_start") else [0.0, 0.0, 0.0]
    goals = [[g[0] + shift[0], g[1] + shift[1], g[2] + shift[2]] for g in meta["goals_ned"]]
    a.plot([g[1] for g in goals], [g[0] for g in goals], "r*", ms=12, label="goals")
    for i, g in enumerate(goals):
        a.annotate(str(i), (g[1], g[0]), textcoords="offset points", xytext=(4, 4))
    a.set_xlabel("east (m)")
    a.set_ylabel("north (m)")
    a.set_aspect("equal", adjustable="datalim")
    a.set_title("top view (NED)")
    a.legend(loc="best")
    a = ax[0, 1]
    a.plot(t, [r["d"] for r in cyc], label="depth (m)")
    a.plot(t, [r["yaw"] for r in cyc], label="yaw (rad)")
    a.set_xlabel("time (s)")
    a.set_title("depth (m, down +) and yaw (rad)")
    a.legend(loc="best")
    a = ax[1, 0]
    for name in meta["action"]:
        a.plot(t, [r.get(f"act_{name}", math.nan) for r in cyc], label=name, lw=1)
    stale = [r["t_s"] for r in cyc if str(r["flag"]).startswith("stale")]
    if stale:
        a.plot(stale, [0] * len(stale), "kx", ms=4, label="stale: neutral")
    a.set_ylim(-1.05, 1.05)
    a.set_xlabel("time (s)")
    a.set_title("policy action")
    a.legend(loc="best", fontsize=8)
    a = ax[1, 1]
    periods = [(b - a_) * 1e3 for a_, b in zip(t, t[1:])]
    a.plot(t[1:], periods, lw=0.8)
    a.set_xlabel("time (s)")
    a.set_ylabel("ms")
    a.set_title("control period")
    fig.suptitle(f"{meta['model']} {meta['task']} flight ({len(cyc)} cycles, {len(events)} events)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
