"""An excitation dive for system identification (``torchsub fit --plan``), and flying it over MAVLink.

The plan is a list of rows ``(t_s, {axis: value})`` at :data:`PLAN_HZ`: pilot
axes in [−1, 1] (forward, lateral, throttle, yaw, and on the Heavy frame roll,
pitch; docs/ardusub.md), flown in MANUAL mode so the log's motor outputs are
the mixer's answer to these sticks and nothing else. Per axis, one after the
other (the others neutral):

* steps of each amplitude of :data:`AMPLITUDES`, positive then negative, each
  held :data:`HOLD_S` (long enough to reach the steady speed where drag
  balances thrust: the damping) with neutral sticks after each (the coast:
  added mass against damping); roll and pitch get doublets instead
  (:data:`DOUBLET_AXES`);
* a linear chirp, 0.2 → 1 Hz over :data:`CHIRP_S` (the dynamics' bandwidth);

then :data:`RANDOM_S` seconds of random steps on forward, lateral, throttle
and yaw at once (each held 0.5-2 s, seeded, :data:`RANDOM_SCALE` of each
axis's largest step), which excite the couplings (Coriolis, Munk moments)
and differ between dives, so a second seed gives a held-out dive. Amplitudes
are kept where the vehicle stays upright in the sim (forward at 0.7 pitches
the Heavy frame over: its Munk moment beats the 1 cm buoyancy lever); a yaw
stick of 0.6 spins it at 3-4 rad/s.

Flying it: :func:`manual_control_fields` gives each row's ``MANUAL_CONTROL``
at joystick gain 1 (set ``JS_GAIN_DEFAULT`` 1 on the vehicle, or the sticks
are halved); :func:`fly_plan` flies it through any pymavlink connection on
the wall clock (a real vehicle or SITL), :func:`fly_plan_sitl` on SITL's own
clock (the harness of :mod:`torchsub.deploy.sitl`).
"""

from __future__ import annotations

import math
import time

import torch

from . import DeployError
from .ardusub import PILOT_AXES, encode_manual_control
from torchsub.envs.vehicles.bluerov2_6dof import DEFAULT_PARAMETERS

__all__ = ["dive_plan", "plan_duration", "plan_json", "read_plan", "fly_plan", "fly_plan_sitl",
           "record_dive_sitl", "start_tlog", "PLAN_HZ", "AMPLITUDES"]

PLAN_HZ = 10.0
#: step amplitudes per axis (pilot-axis units)
AMPLITUDES = {"forward": (0.25, 0.45), "lateral": (0.3, 0.7), "throttle": (0.4, 1.0), "yaw": (0.1, 0.25),
              "roll": (0.1, 0.2), "pitch": (0.1, 0.2)}
#: how long each step is held (s), per axis (roll and pitch: each half of a doublet)
HOLD_S = {"forward": 2.5, "lateral": 2.5, "throttle": 2.5, "yaw": 2.0, "roll": 0.6, "pitch": 0.6}
#: axes excited by doublets (+a then −a, and the reverse) and small chirps: the Heavy frame's roll and pitch are
#: restored by only B·z_b ≈ 1.3 N·m, which a held 0.2 stick exceeds (measured in the sim: it rolls over)
DOUBLET_AXES = ("roll", "pitch")
PAUSE_S = 1.5
CHIRP_S = 8.0
RANDOM_S = 40.0
#: the random section's amplitudes, a fraction of each axis's largest step (roll and pitch stay neutral there)
RANDOM_SCALE = 0.5
FRAME_AXES = {"vectored": ("forward", "lateral", "throttle", "yaw"),
              "vectored_6dof": ("forward", "lateral", "throttle", "yaw", "roll", "pitch")}


def dive_plan(frame: str = "vectored_6dof", seed: int = 0, random_s: float = RANDOM_S) -> list[tuple[float, dict]]:
    """The excitation plan (module docstring): rows ``(t_s, {axis: value})`` at :data:`PLAN_HZ`."""
    if frame not in FRAME_AXES:
        raise DeployError(f"unknown frame {frame!r}; frames: {sorted(FRAME_AXES)}")
    if not (0.0 <= random_s <= 600.0):
        raise DeployError(f"random_s must be in [0, 600] s, got {random_s}")
    axes = FRAME_AXES[frame]
    dt = 1.0 / PLAN_HZ
    rows: list[dict] = []

    def hold(values: dict, secs: float):
        rows.extend(dict(values) for _ in range(int(round(secs * PLAN_HZ))))  # one dict per row

    neutral = dict.fromkeys(axes, 0.0)
    hold(neutral, 2.0)
    for a in axes:
        for amp in AMPLITUDES[a]:
            for sign in (1.0, -1.0):
                hold({**neutral, a: sign * amp}, HOLD_S[a])
                if a in DOUBLET_AXES:
                    hold({**neutral, a: -sign * amp}, HOLD_S[a])
                hold(neutral, PAUSE_S)
        amp = AMPLITUDES[a][0 if a in DOUBLET_AXES else -1]
        n = int(round(CHIRP_S * PLAN_HZ))
        for k in range(n):  # linear chirp 0.2 -> 1 Hz: phase 2π(f0 t + (f1 − f0) t² / 2T)
            t = k * dt
            rows.append({**neutral, a: round(amp * math.sin(2 * math.pi * (0.2 * t + 0.8 * t * t / (2 * CHIRP_S))), 4)})
        hold(neutral, PAUSE_S)
    g = torch.Generator().manual_seed(int(seed))
    end = len(rows) + int(round(random_s * PLAN_HZ))
    while len(rows) < end:
        secs = 0.5 + 1.5 * float(torch.rand((), generator=g))
        u = torch.rand(len(axes), generator=g) * 2 - 1
        hold({a: 0.0 if a in DOUBLET_AXES else round(float(u[i]) * RANDOM_SCALE * AMPLITUDES[a][-1], 4)
              for i, a in enumerate(axes)}, secs)
    del rows[end:]
    hold(neutral, 2.0)
    return [(round(k * dt, 3), r) for k, r in enumerate(rows)]


def plan_duration(plan) -> float:
    return plan[-1][0] + 1.0 / PLAN_HZ if plan else 0.0


def _set_mode_and_arm(m, mode: int = 19) -> None:
    from pymavlink import mavutil

    L = mavutil.mavlink
    m.mav.command_long_send(m.target_system or 1, 1, L.MAV_CMD_DO_SET_MODE, 0, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            mode, 0, 0, 0, 0, 0)
    m.mav.command_long_send(m.target_system or 1, 1, L.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


#: the telemetry a .tlog of the dive needs for ``torchsub fit`` (deploy.ardulog.NEEDS): message id per type
TLOG_STREAMS = {"SERVO_OUTPUT_RAW": 36, "ATTITUDE": 30, "LOCAL_POSITION_NED": 32}
#: their requested rate (Hz): the motor outputs at 5x the DataFlash log's ``RCOU`` (ArduSub writes it in its
#: 10 Hz loop), which is what ``torchsub fit BIN+TLOG`` takes them from (deploy.ardulog)
TLOG_HZ = 50.0


def start_tlog(m, path, hz: float = TLOG_HZ):
    """Record everything ``m`` receives from now on to the ``.tlog`` ``path``, ask for :data:`TLOG_STREAMS`.

    The file is the ground-station format (an 8-byte big-endian µs wall-clock stamp before each message, as
    pymavlink's ``mavlogfile`` reads it back). Written from a message hook, by hand: pymavlink's own
    ``mavfile.setup_logfile`` is written only on its stream links' receive path, never by its UDP links
    (``mavudp.recv_msg``), while every link posts each message to ``message_hooks``. The streams are requested
    with ``MAV_CMD_SET_MESSAGE_INTERVAL``. Returns the open file; the caller closes it.
    """
    import struct
    from pathlib import Path

    from pymavlink import mavutil

    if not (1.0 <= hz <= 400.0):
        raise DeployError(f"telemetry rate must be in [1, 400] Hz, got {hz}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "wb")

    def write(_, msg):
        if msg.get_type() != "BAD_DATA" and not f.closed:
            f.write(struct.pack(">Q", int(time.time() * 1e6)) + msg.get_msgbuf())

    m.message_hooks.append(write)
    for msg_id in TLOG_STREAMS.values():
        m.mav.command_long_send(m.target_system or 1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                msg_id, int(1e6 / hz), 0, 0, 0, 0, 0)
    return f


def fly_plan(url: str, plan, telemetry_timeout_s: float = 1.0, connect_timeout_s: float = 30.0,
             record=None) -> dict:
    """Fly ``plan`` in MANUAL through ``url`` (pymavlink) on the wall clock; neutral and disarm at the end.

    ``record``: also write every message received to this ``.tlog`` (:func:`start_tlog`). A lost downlink (no
    message for ``telemetry_timeout_s``) stops the plan: neutral sticks, a disarm command, and a :class:`DeployError`
    saying when. Returns counts.
    """
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(url, source_system=255, source_component=191, dialect="ardupilotmega")
    received = 0
    tlog = None

    def recv():
        nonlocal received
        msg = m.recv_match(blocking=True, timeout=0.01)
        if msg is not None and msg.get_type() != "BAD_DATA":
            received += 1
        return msg

    connected = False
    try:
        deadline = time.monotonic() + connect_timeout_s
        while not connected:  # our heartbeats first: a UDP server endpoint learns its peers from what they send
            if time.monotonic() > deadline:
                raise DeployError(f"no heartbeat from {url} within {connect_timeout_s:g} s")
            m.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            connected = hb is not None and hb.get_srcSystem() != 255
        if record is not None:
            tlog = start_tlog(m, record)
        _set_mode_and_arm(m)
        sent, t0, last_rx = 0, time.monotonic(), time.monotonic()
        neutral = dict.fromkeys(plan[0][1], 0.0)
        for t_row, axes in [(-1.5, neutral)] + list(plan):  # 1.5 s of neutral sticks while the motors spool up
            while time.monotonic() - t0 < t_row + 1.5:
                if recv() is not None:
                    last_rx = time.monotonic()
                if time.monotonic() - last_rx > telemetry_timeout_s:
                    raise DeployError(f"telemetry lost {time.monotonic() - t0 - 1.5:.1f} s into the plan; stopped")
            f = encode_manual_control(axes)
            m.mav.manual_control_send(m.target_system or 1, f["x"], f["y"], f["z"], f["r"], 0, 0,
                                      f["enabled_extensions"], f["s"], f["t"])
            if sent % 10 == 0:
                m.mav.heartbeat_send(6, 8, 0, 0, 0)
            sent += 1
        return {"rows": sent, "received": received, "seconds": round(time.monotonic() - t0, 2),
                **({"tlog": str(record)} if record is not None else {})}
    finally:
        if tlog is not None:
            tlog.close()
        try:
            if connected:  # neutral sticks and a disarm, whatever ended the plan
                f = encode_manual_control(dict.fromkeys(plan[0][1], 0.0))
                m.mav.manual_control_send(m.target_system or 1, f["x"], f["y"], f["z"], f["r"], 0)
                m.mav.command_long_send(m.target_system or 1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                        0, 0, 0, 0, 0, 0)
        finally:
            m.close()


def fly_plan_sitl(sitl, plan, settle_s: float = 20.0, progress: bool = True, record=None) -> dict:
    """Fly ``plan`` in MANUAL on a running :class:`torchsub.deploy.sitl.ArduSubSitl`, timed on SITL's clock.

    Waits ``settle_s`` of SITL time for the EKF, sets MANUAL, arms, flies each row with ``MANUAL_CONTROL``
    (``JS_GAIN_DEFAULT`` should be 1: the harness's ``params``), disarms. ``record``: also keep a ``.tlog`` of
    the pilot's link there (:func:`start_tlog`). Returns the SITL times of the start and end of the plan.
    """
    import sys

    from .validate import SitlPilot

    pilot = SitlPilot(sitl, "manual_control")
    neutral = dict.fromkeys(plan[0][1], 0.0)
    tlog = None
    try:
        if record is not None:
            tlog = start_tlog(pilot.m, record)
        if progress:
            print(f"dive plan: waiting {settle_s:g} s of SITL time for the EKF ...", file=sys.stderr, flush=True)
        pilot.pump(settle_s, neutral)
        _set_mode_and_arm(pilot.m)
        pilot.pump(1.5, neutral)
        if not (pilot.heard.get("armed") and pilot.heard.get("mode") == 19):
            pilot.pump(2.0, neutral)
            if not (pilot.heard.get("armed") and pilot.heard.get("mode") == 19):
                raise DeployError(f"SITL did not arm in MANUAL (heartbeat {pilot.heard}): {sitl.log_tail()}")
        t_start = sitl.bridge.time_s
        dt = 1.0 / PLAN_HZ
        for k, (t_row, axes) in enumerate(plan):
            pilot.pump(max(t_start + t_row + dt - sitl.bridge.time_s, 0.0), axes)
            if progress and k % 300 == 0:
                print(f"dive plan: {t_row:.0f} / {plan_duration(plan):.0f} s", file=sys.stderr, flush=True)
        t_end = sitl.bridge.time_s
        from pymavlink import mavutil

        pilot.m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        pilot.pump(1.0, neutral)
    finally:
        if tlog is not None:
            tlog.close()
        pilot.close()
    return {"t_start_s": round(t_start, 3), "t_end_s": round(t_end, 3)}


def record_dive_sitl(out, frame: str = "vectored_6dof", seed: int = 0, parameters: str = DEFAULT_PARAMETERS,
                     start_depth: float = 15.0, settle_s: float = 20.0, sitl_options: dict | None = None,
                     random_s: float = RANDOM_S, progress: bool = True, tlog: bool = True) -> dict:
    """Fly :func:`dive_plan` on ArduSub SITL (our bridge running ``parameters``) and keep ArduSub's own ``.bin`` log.

    The log is SITL's DataFlash file (``logs/*.BIN`` in its scratch directory: it logs while armed), copied to
    ``out``. ``tlog``: also record the pilot link's telemetry beside it (``out`` with suffix ``.tlog``;
    :func:`start_tlog`), whose ``SERVO_OUTPUT_RAW`` at 50 Hz ``torchsub fit OUT+TLOG`` takes the motor outputs
    from. ``JS_GAIN_DEFAULT`` is set to 1 so the plan's ``MANUAL_CONTROL`` reaches full authority.
    Returns where, how long, and the plan's SITL times.
    """
    import shutil
    import tempfile
    from pathlib import Path

    from .sitl import ArduSubSitl

    plan = dive_plan(frame, seed, random_s=random_s)
    out = Path(out)
    opts = dict(sitl_options or {})
    params = {"JS_GAIN_DEFAULT": 1.0, **opts.pop("params", {})}
    with tempfile.TemporaryDirectory(prefix="torchsub-dive-") as tmp:
        with ArduSubSitl(frame, start_position_ned=(0.0, 0.0, start_depth), params=params, workdir=Path(tmp),
                         bridge_options={"parameters": parameters}, **opts) as sitl:
            times = fly_plan_sitl(sitl, plan, settle_s=settle_s, progress=progress,
                                  record=out.with_suffix(".tlog") if tlog else None)
        logs = sorted((Path(tmp) / "logs").glob("*.BIN"))
        if not logs:
            raise DeployError(f"ArduSub SITL wrote no DataFlash log in {tmp}/logs (LOG_BACKEND_TYPE 0?)")
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(logs[-1], out)
    return {"log": str(out), "bytes": out.stat().st_size, **({"tlog": str(out.with_suffix(".tlog"))} if tlog else {}),
            "frame": frame, "seed": seed, "parameters": parameters,
            "plan_s": round(plan_duration(plan), 1), **times}


def plan_json(frame: str = "vectored_6dof", seed: int = 0) -> dict:
    """The plan as printed by ``torchsub fit --plan``: per row the time, the pilot axes and the ``MANUAL_CONTROL`` fields."""
    plan = dive_plan(frame, seed)
    return {"format": "torchsub-dive-plan/1", "frame": frame, "seed": seed, "hz": PLAN_HZ,
            "seconds": round(plan_duration(plan), 2), "mode": "MANUAL", "js_gain": 1.0,
            "rows": [{"t": t, "axes": axes, "manual_control": encode_manual_control(axes)} for t, axes in plan]}


def read_plan(path) -> list[tuple[float, dict]]:
    """The rows of a plan file written from :func:`plan_json`; :class:`DeployError` for anything else."""
    import json
    from pathlib import Path


    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DeployError(f"dive plan {path}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != "torchsub-dive-plan/1" or not doc.get("rows"):
        raise DeployError(f"dive plan {path}: not a plan from `torchsub fit --plan`")
    rows = []
    for i, row in enumerate(doc["rows"]):
        axes = row.get("axes") if isinstance(row, dict) else None
        if not isinstance(axes, dict) or any(a not in PILOT_AXES for a in axes) or not all(
                isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 1 for v in axes.values()):
            raise DeployError(f"dive plan {path}: row {i} has bad axes {axes!r} (pilot axes in [-1, 1])")
        rows.append((float(row["t"]), {a: float(v) for a, v in axes.items()}))
    return rows
