"""ArduSub's assisted modes, firmware against our batched layer (``torchsub fly steps --target sitl``).

For one frame, in one SITL session (:class:`torchsub.deploy.sitl.ArduSubSitl`, our
bridge as its physics, true state recorded at 100 Hz of SITL time):

1. Wait for the EKF (``settle_s`` of SITL time), then set STABILIZE, arm, and
   fly :data:`SEQUENCES` ``["stabilize"]``: stick steps on
   ``RC_CHANNELS_OVERRIDE`` (the runner's pilot input), each followed by
   neutral sticks, timed on SITL's clock.
2. Switch to ALT_HOLD and fly :data:`SEQUENCES` ``["alt_hold"]``.
3. In the sim: from the bridge's true state at each mode's entry, the 6-DOF
   model in that mode (:mod:`torchsub.envs.vehicles.autopilot`) flies the same
   sticks, one controller tick per step (``dt = 1/rate_hz``, the sticks
   sampled at each tick), for each rate in ``rates``.
4. Per step (the step and the neutral after it), the RMS difference of
   each response the step drives (:data:`DRIVES`: yaw rate for a yaw step,
   depth for a throttle step, roll and pitch for every step), relative to
   the size of that response on SITL: the largest |yaw rate|, the largest
   depth change (depth compared as the change since the step's start), and for roll and pitch the largest excursion from their
   value at the step's start, at least ``min_angle_deg`` (both axes are held
   level: a step that leaves them within a degree has no size to be
   relative to). The mode's entry (no stick moved) is reported beside it.

Returns a JSON-able dict; :func:`plot_modes` draws the four responses side by side.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import torch

from . import DeployError

__all__ = ["SEQUENCES", "sitl_modes", "plot_modes", "RESPONSES"]

#: stick steps per mode: (axis or None for neutral sticks, amplitude, seconds). STABILIZE's throttle step is −0.2
#: (1420 µs on each vertical thruster): a −0.1 step (1460 µs) sat 12 µs outside the T200's dead band (1472–1528 µs,
#: envs/vehicles/thrusters.py), where the attitude loops' few-µs corrections and the firmware's whole-µs PWM switch
#: thrusters in and out of it, and the depth response measured the dead band's edge (Heavy: 0.087 and 0.107 relative
#: RMS in two flights on one commit). The standard frame's ALT_HOLD sequence (small climb-rate steps, +6 and −3 cm/s)
#: dates from the old 0.12 m pitch arm of its vertical thrusters, which tumbled it at larger ones (docs/spec.md §D1,
#: corrected); it is kept so that frame's figures stay comparable with the earlier ones.
SEQUENCES_VECTORED_ALT_HOLD = ((None, 0.0, 3.0), ("throttle", 0.15, 3.0), (None, 0.0, 4.0), ("throttle", -0.12, 3.0),
                               (None, 0.0, 4.0),
                               ("yaw", 0.5, 3.0), (None, 0.0, 3.0), ("forward", 0.5, 3.0), (None, 0.0, 3.0))
SEQUENCES = {
    "stabilize": ((None, 0.0, 2.0), ("yaw", 0.5, 3.0), (None, 0.0, 3.0), ("yaw", -1.0, 2.0), (None, 0.0, 3.0),
                  ("forward", 0.5, 3.0), (None, 0.0, 3.0), ("lateral", -0.5, 3.0), (None, 0.0, 3.0),
                  ("throttle", -0.2, 2.0), (None, 0.0, 3.0)),
    "alt_hold": ((None, 0.0, 3.0), ("throttle", -0.2, 3.0), (None, 0.0, 4.0), ("throttle", 0.2, 3.0), (None, 0.0, 4.0),
                 ("yaw", 0.5, 3.0), (None, 0.0, 3.0), ("forward", 0.5, 3.0), (None, 0.0, 3.0)),
}
#: the responses compared: name -> (truth column after time: 1-based index into the bridge's rows, unit)
RESPONSES = {"roll": (4, "deg"), "pitch": (5, "deg"), "yaw_rate": (12, "rad/s"), "depth": (3, "m")}
#: the responses each stick step drives (the ones compared for it)
DRIVES = {"yaw": ("roll", "pitch", "yaw_rate"), "throttle": ("roll", "pitch", "depth"),
          "forward": ("roll", "pitch"), "lateral": ("roll", "pitch"), "entry": ("roll", "pitch")}
_MODE_NUMBER = {"stabilize": 0, "alt_hold": 2}
_AXES = ("forward", "lateral", "throttle", "yaw")


def _fly(sitl, settle_s: float, progress: bool) -> list[tuple]:
    """Fly both modes' sequences on SITL; returns marks ``(t_sitl, mode, axis, amplitude)`` (axis None: neutral)."""
    from pymavlink import mavutil

    from .validate import SitlPilot

    L = mavutil.mavlink
    pilot = SitlPilot(sitl)
    m, pump, heard = pilot.m, pilot.pump, pilot.heard

    neutral = dict.fromkeys(_AXES, 0.0)
    marks = []
    try:
        if progress:
            print(f"sitl-modes: {sitl.frame}: waiting {settle_s:g} s of SITL time for the EKF ...", file=sys.stderr, flush=True)
        pump(settle_s, neutral)
        for mode in ("stabilize", "alt_hold"):
            t_command = sitl.bridge.time_s
            m.mav.command_long_send(1, 1, L.MAV_CMD_DO_SET_MODE, 0, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                    _MODE_NUMBER[mode], 0, 0, 0, 0, 0)
            if mode == "stabilize":
                m.mav.command_long_send(1, 1, L.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                pump(1.0, neutral)  # arming and spool-up (MOT_SPOOL_TIME 0.5 s)
            # the heartbeat (1 Hz) confirms mode and arming: wait up to 5 s of SITL time for it
            for _ in range(50):
                if heard.get("mode") == _MODE_NUMBER[mode] and heard.get("armed"):
                    break
                pump(0.1, neutral)
            else:
                raise DeployError(f"SITL did not enter {mode.upper()} armed (heartbeat {heard}): {sitl.log_tail()}")
            # the mode's start: the switch for ALT_HOLD (armed already, its controllers start at once); for
            # STABILIZE the end of the motors' spool-up after arming (which the sim does not model)
            marks.append((t_command if mode == "alt_hold" else sitl.bridge.time_s, mode, "entry", 0.0))
            if progress:
                print(f"sitl-modes: {sitl.frame}: {mode.upper()} ...", file=sys.stderr, flush=True)
            seq = SEQUENCES_VECTORED_ALT_HOLD if (sitl.frame, mode) == ("vectored", "alt_hold") else SEQUENCES[mode]
            for axis, amp, secs in seq:
                marks.append((sitl.bridge.time_s, mode, axis, amp))
                pump(secs, {**neutral, **({axis: amp} if axis else {})})
        marks.append((sitl.bridge.time_s, "end", None, 0.0))
        m.mav.command_long_send(1, 1, L.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        pump(0.3)
    finally:
        m.close()
    return marks


def _sticks_at(marks: list[tuple], t: torch.Tensor) -> torch.Tensor:
    """The sticks ``[len(t), 4]`` in force at SITL times ``t`` (the last mark at or before each)."""
    out = torch.zeros((len(t), 4), dtype=torch.float64)
    starts = torch.tensor([mk[0] for mk in marks], dtype=torch.float64)
    idx = torch.searchsorted(starts, t, right=True) - 1
    for k, i in enumerate(idx.tolist()):
        if i >= 0 and marks[i][2] in _AXES:
            out[k, _AXES.index(marks[i][2])] = marks[i][3]
    return out


def _simulate(frame: str, mode: str, rate_hz: float, start_row: torch.Tensor, marks, t0: float, t1: float) -> torch.Tensor:
    """Rows ``[N, 13]`` like the bridge's truth (t, NED, euler, v NED, body rates) of the sim from ``t0`` to ``t1``."""
    from torchsub import envs

    model = envs.make_model("bluerov2_6dof", frame=frame, mode=mode, autopilot_hz=rate_hz, dt=1.0 / rate_hz)
    params = model.default_params([1], dtype=torch.float64)
    r = start_row.unsqueeze(0)
    state = model.state_from_navigation(r[:, 0:3], r[:, 6:9], r[:, 3:6], r[:, 9:12])
    n = int(math.floor((t1 - t0) * rate_hz))
    ts = t0 + torch.arange(n + 1, dtype=torch.float64) / rate_hz
    sticks = _sticks_at(marks, ts)
    rows = []
    for k in range(n + 1):
        nav = model.navigation(state)
        rows.append(torch.cat((ts[k:k + 1], nav["position_ned"][0], nav["euler"][0], nav["velocity_ned"][0],
                               nav["body_rates"][0])))
        if k < n:
            state = model.step(state, sticks[k:k + 1], params)
    return torch.stack(rows, 0)


def _compare(sitl_rows: torch.Tensor, sim_rows: torch.Tensor, min_angle_deg: float) -> dict:
    """Per response: RMS difference, its size on SITL and their ratio (module docstring)."""
    out = {}
    for name, (col, unit) in RESPONSES.items():
        a, b = sitl_rows[:, col], sim_rows[:, col]
        if unit == "deg":
            a, b = torch.rad2deg(a), torch.rad2deg(b)
            size = max(float((a - a[0]).abs().max()), min_angle_deg)
        elif name == "depth":  # the response: the change from the step's start (a drift before it is no response)
            a, b = a - a[0], b - b[0]
            size = float(a.abs().max())
        else:
            size = float(a.abs().max())
        rms = float((a - b).square().mean().sqrt())
        out[name] = {"rms": round(rms, 4), "size": round(size, 4), "rel": round(rms / max(size, 1e-9), 4), "unit": unit}
    return out


def sitl_modes(frame: str = "vectored_6dof", rates=(40.0, 400.0), start_depth: float = 3.0, settle_s: float = 25.0,
               min_angle_deg: float = 5.0, sitl_options: dict | None = None, progress: bool = True) -> dict:
    """Fly :data:`SEQUENCES` on SITL and in the sim; the comparison (module docstring)."""
    from .sitl import ArduSubSitl

    if frame not in ("vectored", "vectored_6dof"):
        raise DeployError(f"unknown frame {frame!r}; ArduSub SITL frames: ['vectored', 'vectored_6dof']")
    rates = tuple(float(r) for r in rates)
    for r in rates:
        if not (10.0 <= r <= 1000.0):
            raise DeployError(f"rates must be in [10, 1000] Hz, got {r}")
    t_start = time.monotonic()
    with ArduSubSitl(frame, start_position_ned=(0.0, 0.0, start_depth), bridge_options={"record_hz": 100},
                     **(sitl_options or {})) as sitl:
        marks = _fly(sitl, settle_s, progress)
        truth = torch.tensor(sitl.bridge.truth, dtype=torch.float64)
    result = compare(frame, truth, marks, rates, min_angle_deg)
    result["wall_time_s"] = round(time.monotonic() - t_start, 1)
    return result


def compare(frame: str, truth: torch.Tensor, marks: list, rates=(50.0,), min_angle_deg: float = 5.0) -> dict:
    """The sim side and the comparison of a recorded SITL flight (``truth`` rows and stick ``marks`` of :func:`_fly`).

    The result keeps both, so a flight can be compared again offline (other rates, other code):
    ``compare(r["frame"], torch.tensor(r["truth"]), r["marks"], rates)``.
    """
    from .validate import _interp

    truth = torch.as_tensor(truth, dtype=torch.float64)
    marks = [tuple(mk) for mk in marks]
    rates = tuple(float(r) for r in rates)
    result = {"frame": frame, "rates_hz": list(rates), "min_angle_deg": min_angle_deg, "modes": {},
              "truth": [[round(float(v), 6) for v in row] for row in truth], "marks": [list(mk) for mk in marks]}
    for mode in ("stabilize", "alt_hold"):
        entry = next(i for i, mk in enumerate(marks) if mk[1] == mode and mk[2] == "entry")
        end = next(i for i, mk in enumerate(marks) if i > entry and mk[1] != mode)
        t0, t1 = marks[entry][0], marks[end][0]
        steps = [mk for mk in marks[entry + 1:end]]
        start_row = _interp(truth, torch.tensor([t0], dtype=torch.float64))[0]
        sims = {r: _simulate(frame, mode, r, start_row, marks, t0, t1) for r in rates}
        seg_marks = [(t0, "entry", 0.0)] + [(mk[0], mk[2], mk[3]) for mk in steps] + [(t1, None, 0.0)]
        segments = []
        for (ta, axis, amp), (tb, _, _) in zip(seg_marks[:-1], seg_marks[1:]):
            if axis is None:
                continue  # a neutral period belongs to the step before it
            nxt = next((s for s in seg_marks if s[0] > ta and s[1] not in (None,)), (t1,))[0]
            tb = min(nxt, t1)
            seg = {"axis": axis, "amplitude": amp, "t0": round(ta - t0, 3), "seconds": round(tb - ta, 3),
                   "drives": list(DRIVES[axis]), "rates": {}}
            for r, rows in sims.items():
                sel = (rows[:, 0] >= ta) & (rows[:, 0] <= tb)
                if int(sel.sum()) < 2:
                    raise DeployError(f"{mode} segment {axis} at {ta - t0:.2f} s is shorter than two controller ticks")
                sim_rows = rows[sel]
                sitl_rows = _interp(truth, sim_rows[:, 0])
                seg["rates"][str(int(r))] = _compare(torch.cat((sim_rows[:, :1], sitl_rows), 1), sim_rows, min_angle_deg)
            segments.append(seg)
        worst = {str(int(r)): {n: max((s["rates"][str(int(r))][n]["rel"] for s in segments
                                       if n in s["drives"] and s["axis"] != "entry"), default=None) for n in RESPONSES}
                 for r in rates}
        r0 = rates[0]
        rows = sims[r0]
        sitl_rows = _interp(truth, rows[:, 0])
        result["modes"][mode] = {
            "segments": segments, "worst_rel": worst,
            "trace": {"t": [round(float(v - t0), 3) for v in rows[:, 0]],
                      **{f"sitl_{n}": [round(float(v), 4) for v in sitl_rows[:, c - 1]] for n, (c, _) in RESPONSES.items()},
                      **{f"sim_{n}": [round(float(v), 4) for v in rows[:, c]] for n, (c, _) in RESPONSES.items()}},
            "max_abs_roll_deg": {"sitl": round(math.degrees(float(sitl_rows[:, 3].abs().max())), 2),
                                 "sim": round(math.degrees(float(rows[:, 4].abs().max())), 2)},
            "max_abs_pitch_deg": {"sitl": round(math.degrees(float(sitl_rows[:, 4].abs().max())), 2),
                                  "sim": round(math.degrees(float(rows[:, 5].abs().max())), 2)},
        }
    return result


def plot_modes(result: dict, path: Path) -> Path:
    """SITL (solid) and sim (dashed) roll, pitch, yaw rate and depth, one row per mode; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(19, 8), squeeze=False)
    rate = str(int(result["rates_hz"][0]))
    for row, (mode, res) in enumerate(result["modes"].items()):
        tr = res["trace"]
        for col, name in enumerate(RESPONSES):
            ax = axes[row, col]
            a, b = torch.tensor(tr[f"sitl_{name}"]), torch.tensor(tr[f"sim_{name}"])
            if RESPONSES[name][1] == "deg":
                a, b = torch.rad2deg(a), torch.rad2deg(b)
            ax.plot(tr["t"], a, lw=1.6, label="ArduSub SITL")
            ax.plot(tr["t"], b, lw=1.1, ls="--", label=f"batched layer, {rate} Hz")
            for s in res["segments"]:
                ax.axvline(s["t0"], color="0.8", lw=0.8)
            if name == "depth":
                ax.invert_yaxis()
            w = res["worst_rel"][rate][name]
            ax.set_title(f"{mode.upper()}: {name} ({RESPONSES[name][1]})" + (f", worst step rel RMS {w:.3f}" if w is not None
                                                                           else ", no step drives it"), fontsize=9)
            ax.set_xlabel("s since mode entry")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.legend(fontsize=8)
    fig.suptitle(f"sitl-modes, {result['frame']}: ArduSub STABILIZE / ALT_HOLD vs the batched autopilot layer")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
