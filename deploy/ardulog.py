"""ArduSub dive logs read through pymavlink (``mavutil``), resampled onto one clock, for ``torchsub fit``.

Two kinds of log, chosen by the file's suffix:

* **DataFlash** ``.bin`` (the autopilot's own log, ``LOG_BACKEND_TYPE`` 1; SITL
  writes ``logs/NNNNNNNN.BIN`` in its working directory): ``RCOU`` (servo PWM,
  µs), the EKF's attitude ``XKQ`` (quaternion, core 0; else ``ATT`` Euler,
  deg), velocity and position ``XKF1`` (``VN VE VD``, ``PN PE PD``, NED, core
  0; ``NKF1``/``NKQ`` for EKF2 logs) and the gyro ``IMU`` (instance 0, rad/s,
  body), whose accelerometer (``AccX AccY AccZ``, specific force, m/s², body)
  the fit uses too. The clock is ``TimeUS``.
* **Telemetry** ``.tlog`` (what a ground station records): ``SERVO_OUTPUT_RAW``
  (``servoN_raw``), ``ATTITUDE`` (Euler and body rates, rad, rad/s),
  ``LOCAL_POSITION_NED`` (m, m/s); the clock is the vehicle's
  ``time_boot_ms``/``time_usec``. ``SCALED_IMU`` is optional (``ATTITUDE``
  carries the rates); when streamed, its accelerometer (mG) is used.

* **Both**, ``DIVE.bin+DIVE.tlog`` (one argument): the states from the
  DataFlash log, the motor outputs from the ``.tlog``'s ``SERVO_OUTPUT_RAW``
  of the same flight, whose stream can run at 50 Hz (``torchsub fly
  --record``, ``torchsub fly excitation --target sitl``) where the DataFlash log has ``RCOU``
  only at ~10 Hz (ArduSub's ``Sub::ten_hz_logging_loop``). Both carry the
  autopilot's boot clock (``TimeUS``; ``time_usec``, uint32 µs, unwrapped at
  2³² µs and placed in its period by the link's ``time_boot_ms``), so
  they merge without a fitted offset; a ``.tlog`` of another flight, whose
  outputs do not match the ``.bin``'s ``RCOU``, is refused.

Everything is resampled onto a uniform grid of step ``dt`` over the span all
sources cover: states by linear interpolation (quaternions normalised, sign
aligned), motor PWM by zero-order hold (the last output at or before each
grid time, as the thrusters hold it; :meth:`DiveLog.outputs` can instead give
the hold's mean over each step), the accelerometer as its mean over each step
``[t, t + dt)`` (the integral of the samples' linear interpolant, so a
25 Hz ``IMU`` record gives every 0.1 s step its 2-3 samples' worth). A grid point is valid only where every
source has a sample within ``max_gap_s`` on each side, from the first motor
output off neutral on (before it a vehicle may be on deck or held), and
(DataFlash) while armed; gaps are never filled.

What a user gets wrong gets one clear :class:`LogError` naming it: a missing
file, an unknown suffix, a file that is not a log of that kind, a log without
the messages the fit needs (it names them and what they are for), a log
shorter than a few seconds, non-finite values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from . import DeployError

__all__ = ["DiveLog", "LogError", "read_log", "to_record", "held_outputs", "window_mean", "split_log_arg", "NEEDS",
           "OPTIONAL"]

#: what the fit needs, per log kind: role -> accepted message types (the first present is used)
NEEDS = {
    "bin": {"motor outputs": ("RCOU",), "EKF velocity and position": ("XKF1", "NKF1"),
            "attitude": ("XKQ", "NKQ", "ATT"), "gyro": ("IMU",)},
    "tlog": {"motor outputs": ("SERVO_OUTPUT_RAW",), "EKF velocity and position": ("LOCAL_POSITION_NED",),
             "attitude": ("ATTITUDE",), "gyro": ("ATTITUDE",)},
}
#: what the fit uses when the log has it (role -> message types); without it the fit runs on the states alone
OPTIONAL = {"bin": {"accelerometer": ("IMU",)}, "tlog": {"accelerometer": ("SCALED_IMU",)}}
#: an accelerometer window counts only with a sample at most this far outside each of its ends (s)
ACCEL_MAX_GAP_S = 0.1


class LogError(DeployError):
    """A dive log that cannot be read, or lacks what the fit needs (the message says which)."""


@dataclass
class DiveLog:
    """One dive on a uniform clock (all tensors float64, ``N`` grid points).

    Attributes:
        t: ``[N]`` s since the first grid point. pwm: ``[N, 16]`` motor PWM (µs; 0 = not driven).
        quat: ``[N, 4]`` attitude ``[w, x, y, z]`` body->NED. vel_ned: ``[N, 3]`` m/s. pos_ned: ``[N, 3]`` m.
        gyro: ``[N, 3]`` body rates (rad/s). valid: ``[N]`` bool (module docstring). dt: grid step (s).
        path, kind: where it came from; counts: messages read per type.
        accel_times, accel_raw: the accelerometer's samples (s on the grid's clock; ``[K, 3]`` specific force, body,
        m/s²), or None when the log has none (:meth:`accel`).
    """

    t: torch.Tensor
    pwm: torch.Tensor
    quat: torch.Tensor
    vel_ned: torch.Tensor
    pos_ned: torch.Tensor
    gyro: torch.Tensor
    valid: torch.Tensor
    dt: float
    path: str
    kind: str
    counts: dict = field(default_factory=dict)
    pwm_times: torch.Tensor | None = None  # the raw motor-output samples' times (s, on the grid's clock) ...
    pwm_raw: torch.Tensor | None = None  # ... and values [M, 16], for :meth:`outputs` with a lead
    accel_times: torch.Tensor | None = None
    accel_raw: torch.Tensor | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def outputs(self, n: int, lead_s: float = 0.0, jitter: torch.Generator | None = None,
                mean: bool = False) -> torch.Tensor:
        """Motor outputs ``[N, n]`` in [−1, 1] from the first ``n`` channels (``(pwm − 1500)/400``; 0 µs neutral).

        ``lead_s``: each grid point takes the last output logged at or before ``t + lead_s``. The log shows an
        output change only at its first sample after it (``RCOU`` at ~10 Hz), and the logged motion may lag the
        outputs, so the logged outputs trail the thrust; :func:`torchsub.deploy.fit.fit_logs` picks the lead that fits
        the data best (measured on ArduSub SITL: docs/results/system-identification.md,
        "The set-up and the fit"). ``mean``: the held outputs'
        time average over ``[t + lead_s, t + lead_s + dt)`` instead, the step's mean input (:func:`held_outputs`).
        ``jitter``: every sample that shows a change moved anywhere within ± half its interval (seeded), for the
        fit's input-timing uncertainty.
        """
        ts = self.pwm_times
        if ts is None:
            p = self.pwm[:, :n]
            return torch.where(p > 0, (p - 1500.0) / 400.0, torch.zeros_like(p)).clamp(-1.0, 1.0)
        raw = self.pwm_raw[:, :n]
        if jitter is not None:  # each sample that shows a change: anywhere within ± half its interval
            gap = torch.cat((ts[:1] * 0, ts[1:] - ts[:-1]))
            changed = torch.cat((torch.tensor([False]), (raw[1:] != raw[:-1]).any(-1)))
            u = torch.rand(len(ts), generator=jitter, dtype=ts.dtype) - 0.5
            ts = torch.where(changed, ts + u * gap, ts)
            ts = torch.cummax(ts, 0).values  # keep the samples in order
        u = torch.where(raw > 0, (raw - 1500.0) / 400.0, torch.zeros_like(raw)).clamp(-1.0, 1.0)
        return held_outputs(ts.contiguous(), u, self.t, lead_s, self.dt if mean else None)


    def accel(self, lead_s: float = 0.0) -> torch.Tensor | None:
        """``[N, 3]``: the accelerometer's mean specific force over each ``[t + lead_s, t + lead_s + dt)`` (body,
        m/s²; :func:`window_mean`), NaN where no sample lies within :data:`ACCEL_MAX_GAP_S` of both ends; None
        when the log has no accelerometer.

        ``lead_s``: the samples moved this much earlier. The logged ``IMU`` is filtered (``INS_ACCEL_FILTER``,
        20 Hz) and logged behind the motion: on ArduSub SITL it trails the simulator's own specific force by
        about 0.03 s. :func:`torchsub.deploy.fit.fit_logs` finds the lead from the data as it finds the outputs' (on the
        SITL dives: 0.020 s, with the outputs' lead −0.007 s on the same clock).
        """
        if self.accel_times is None:
            return None
        ts, t = self.accel_times, self.t + lead_s
        out = window_mean(ts, self.accel_raw, t, self.dt)
        seen = _covered(ts, t, ACCEL_MAX_GAP_S) & _covered(ts, t + self.dt, ACCEL_MAX_GAP_S)
        # and no gap inside the window longer than the ends may be from a sample (gaps are never filled)
        long = (ts[1:] - ts[:-1]) > 2 * ACCEL_MAX_GAP_S
        if bool(long.any()):
            g0, g1 = ts[:-1][long].contiguous(), ts[1:][long].contiguous()  # each long gap's ends, in order
            j = torch.searchsorted(g1, t, right=True).clamp(max=len(g1) - 1)  # the first gap ending after t
            seen &= ~((g1[j] > t) & (g0[j] < t + self.dt))
        out[~seen] = math.nan
        return out


def held_outputs(ts: torch.Tensor, values: torch.Tensor, t: torch.Tensor, lead_s: float = 0.0,
                 mean_over: float | None = None) -> torch.Tensor:
    """Samples ``values [M, C]`` at sorted times ``ts [M]``, zero-order held, read at ``t [N] + lead_s``.

    ``mean_over``: the hold's time average over ``[t + lead_s, t + lead_s + mean_over)`` instead (exact: the
    hold's integral at both ends); before the first sample the first value holds. Returns ``[N, C]``.
    """
    def at(tau):
        return (torch.searchsorted(ts, tau, right=True) - 1).clamp(min=0)

    a = t + lead_s
    if mean_over is None:
        return values[at(a)]
    steps = (ts[1:] - ts[:-1]).unsqueeze(-1) * values[:-1]
    area = torch.cat((torch.zeros_like(values[:1]), torch.cumsum(steps, 0)))  # the integral up to each sample

    def integral(tau):
        i = at(tau)
        return area[i] + values[i] * (tau - ts[i]).unsqueeze(-1)

    return (integral(a + mean_over) - integral(a)) / mean_over


def window_mean(ts: torch.Tensor, values: torch.Tensor, t: torch.Tensor, width: float) -> torch.Tensor:
    """Mean of the samples' linear interpolant ``values [M, C]`` at sorted times ``ts [M]`` over each
    ``[t, t + width)`` (``t [N]``; exact for the interpolant, the trapezoid rule between samples; outside the samples
    the end value holds). Returns ``[N, C]``."""
    dts = (ts[1:] - ts[:-1]).unsqueeze(-1)
    area = torch.cat((torch.zeros_like(values[:1]), torch.cumsum(0.5 * dts * (values[1:] + values[:-1]), 0)))
    slope = torch.cat(((values[1:] - values[:-1]) / dts.clamp_min(1e-12), torch.zeros_like(values[:1])))

    def integral(tau):  # of the interpolant from ts[0] to tau (tau before ts[0]: negative, the first value held)
        i = (torch.searchsorted(ts, tau, right=True) - 1).clamp(0, len(ts) - 1)
        d = (tau - ts[i]).unsqueeze(-1)
        inside = (tau >= ts[0]) & (tau <= ts[-1])
        lin = values[i] * d + 0.5 * slope[i] * d.square()
        return area[i] + torch.where(inside.unsqueeze(-1), lin, values[i] * d)

    return (integral(t + width) - integral(t)) / width


def split_log_arg(arg) -> tuple[Path, Path | None]:
    """``DIVE.bin+DIVE.tlog`` -> the two paths; a single log (or an existing file whose name has a ``+``) -> ``(path, None)``."""
    text = str(arg)
    if "+" not in text or Path(text).is_file():
        return Path(text), None
    first, second = text.rsplit("+", 1)
    return Path(first), Path(second)


def _euler_to_quat(roll, pitch, yaw):
    from torchsub.envs.gnc import euler_to_quat

    return euler_to_quat(torch.stack((roll, pitch, yaw), -1))


def _read_messages(path: Path, kind: str) -> tuple[dict[str, list], dict]:
    """Rows per role: ``(t_s, values...)``; raises :class:`LogError` for unreadable files."""
    from pymavlink import mavutil

    types = sorted({t for roles in (*NEEDS[kind].values(), *OPTIONAL[kind].values()) for t in roles}
                   | ({"ARM", "EV"} if kind == "bin" else set()))
    try:
        if kind == "bin":
            m = mavutil.mavlink_connection(str(path), zero_time_base=False)
        else:
            m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds for a file that is not a log
        raise LogError(f"{path}: not a readable {'DataFlash' if kind == 'bin' else 'telemetry'} log ({exc})") from None
    rows: dict[str, list] = {t: [] for t in types}
    counts: dict[str, int] = {}
    wraps: dict[str, list] = {}  # per type: [last raw µs, offset] (SERVO_OUTPUT_RAW's time_usec is uint32 µs)
    boot_ms = None  # the latest time_boot_ms heard: which 2³² µs period a type's first time_usec falls in
    while True:
        try:
            msg = m.recv_match(type=types)
        except Exception as exc:  # noqa: BLE001 - a corrupt block deep in the file
            raise LogError(f"{path}: corrupt log after {sum(counts.values())} messages ({type(exc).__name__}: {exc})") from None
        if msg is None:
            break
        name = msg.get_type()
        if name == "BAD_DATA":
            continue
        counts[name] = counts.get(name, 0) + 1
        d = msg.to_dict()
        if kind == "bin":
            if name in ("XKF1", "NKF1", "XKQ", "NKQ") and d.get("C", 0) != 0 or name == "IMU" and d.get("I", 0) != 0:
                continue
            rows[name].append((d["TimeUS"] * 1e-6, d))
        else:
            if msg.get_srcSystem() != 1:
                continue  # the vehicle's own messages only (a GCS's echo, a camera, ...)
            tb = d.get("time_boot_ms")
            if tb is not None:
                ts = tb * 1e-3
                boot_ms = tb
            else:
                us = d.get("time_usec", 0)
                if name not in wraps:  # a recording begun after the first wrap: the period boot time says
                    wraps[name] = [us, 0 if boot_ms is None else round((boot_ms * 1e3 - us) / 2**32) * 2**32]
                w = wraps[name]
                if us < w[0] - 2**31:  # wrapped after 71.6 min of boot time
                    w[1] += 2**32
                w[0] = us
                ts = (us + w[1]) * 1e-6
            rows[name].append((ts, d))
    m.close()
    if not counts:
        raise LogError(f"{path}: no {'DataFlash' if kind == 'bin' else 'MAVLink'} messages in the file "
                       f"(empty, truncated at the start, or not a log)")
    return rows, counts


def _pick(rows: dict, kind: str, path: Path) -> dict[str, str]:
    chosen, missing = {}, []
    for role, types in NEEDS[kind].items():
        have = [t for t in types if len(rows.get(t, ())) >= 2]
        if have:
            chosen[role] = have[0]
        else:
            missing.append(f"{role} ({' or '.join(types)})")
    if missing:
        raise LogError(f"{path}: the log lacks what the fit needs: {'; '.join(missing)}. "
                       + ("Log with LOG_BITMASK including ATTITUDE_MED, RCOUT, IMU and NKF/XKF (ArduSub's default)"
                          if kind == "bin" else "Record telemetry with these streams on (SR0_* / SET_MESSAGE_INTERVAL)"))
    return chosen


def _table(rows: list, columns, path: Path, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    t = torch.tensor([r[0] for r in rows], dtype=torch.float64)
    v = torch.tensor([[float(r[1][c]) for c in columns] for r in rows], dtype=torch.float64)
    order = torch.argsort(t, stable=True)
    t, v = t[order], v[order]
    keep = torch.cat((torch.tensor([True]), t[1:] > t[:-1]))  # one sample per time stamp
    t, v = t[keep], v[keep]
    bad = ~torch.isfinite(v).all(-1)
    if bool(bad.all()):
        raise LogError(f"{path}: every {what} sample is non-finite")
    return t[~bad], v[~bad]  # non-finite samples are dropped, so their time becomes a gap (never a value)


def _optional_table(rows: list, columns, path: Path, what: str):
    """:func:`_table` for a source the fit can do without: ``(None, None)`` where it has no usable sample."""
    try:
        return _table(rows, columns, path, what)
    except (LogError, KeyError):  # every sample non-finite, or an older format without these fields
        return None, None


def _interp(t_src: torch.Tensor, v_src: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    i = torch.searchsorted(t_src, t).clamp(1, len(t_src) - 1)
    t0, t1 = t_src[i - 1], t_src[i]
    w = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0).unsqueeze(-1)
    return v_src[i - 1] + w * (v_src[i] - v_src[i - 1])


def _covered(t_src: torch.Tensor, t: torch.Tensor, max_gap: float) -> torch.Tensor:
    """Grid points with a sample of this source within ``max_gap`` before and after."""
    i = torch.searchsorted(t_src, t)
    before = torch.where(i > 0, t - t_src[(i - 1).clamp(min=0)], torch.full_like(t, math.inf))
    after = torch.where(i < len(t_src), t_src[i.clamp(max=len(t_src) - 1)] - t, torch.full_like(t, math.inf))
    exact = (i < len(t_src)) & (t_src[i.clamp(max=len(t_src) - 1)] == t)
    return exact | ((before <= max_gap) & (after <= max_gap))


#: a ``.tlog``'s outputs belong to a ``.bin``'s flight if at least this fraction of its ``RCOU`` samples equal
#: (within :data:`MATCH_US`) the telemetry's output just before or just after them
MATCH_FRACTION = 0.9
MATCH_US = 2.0


def _servo_table(rows: dict, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    return _table(rows["SERVO_OUTPUT_RAW"], [f"servo{i}_raw" for i in range(1, 17)], path, "SERVO_OUTPUT_RAW")


def _merge_outputs(t_rc, pwm_rc, bin_path: Path, tlog: Path) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """The ``.tlog``'s ``SERVO_OUTPUT_RAW`` as the motor outputs, checked against the ``.bin``'s ``RCOU``."""
    if not tlog.is_file():
        raise LogError(f"telemetry log {tlog} does not exist")
    if tlog.suffix.lower() != ".tlog":
        raise LogError(f"{bin_path}+{tlog}: the motor outputs come from a telemetry .tlog, got {tlog.suffix!r}")
    rows, counts = _read_messages(tlog, "tlog")
    if len(rows["SERVO_OUTPUT_RAW"]) < 2:
        raise LogError(f"{tlog}: no SERVO_OUTPUT_RAW (motor outputs) to merge with {bin_path}; record telemetry with "
                       f"that stream on (SET_MESSAGE_INTERVAL, `torchsub fly --record`)")
    t_s, pwm_s = _servo_table(rows, tlog)
    inside = (t_rc >= t_s[0]) & (t_rc <= t_s[-1])
    if int(inside.sum()) < 10:
        raise LogError(f"{tlog}: its SERVO_OUTPUT_RAW ({float(t_s[0]):.1f}-{float(t_s[-1]):.1f} s of boot time) does "
                       f"not overlap {bin_path}'s RCOU ({float(t_rc[0]):.1f}-{float(t_rc[-1]):.1f} s): another flight?")
    tr, pr = t_rc[inside], pwm_rc[inside, :8]
    i = (torch.searchsorted(t_s, tr, right=True) - 1).clamp(min=0)
    near = lambda j: ((pwm_s[j, :8] - pr).abs() <= MATCH_US).all(-1)  # noqa: E731
    match = float((near(i) | near((i + 1).clamp(max=len(t_s) - 1))).double().mean())
    if match < MATCH_FRACTION:
        raise LogError(f"{tlog}: its SERVO_OUTPUT_RAW matches {bin_path}'s RCOU at only {match:.0%} of the samples "
                       f"(needs {MATCH_FRACTION:.0%}): not the same flight, or not the same boot")
    interval = float((t_s[1:] - t_s[:-1]).median())
    return t_s, pwm_s, {"SERVO_OUTPUT_RAW": counts.get("SERVO_OUTPUT_RAW", 0), "outputs_match_RCOU": round(match, 4),
                        "outputs_interval_s": round(interval, 4)}


def read_log(path, dt: float = 0.1, max_gap_s: float = 0.5, min_duration_s: float = 5.0) -> DiveLog:
    """Read one ``.bin``, ``.tlog`` or ``.bin+.tlog`` dive log onto a grid of step ``dt`` (module docstring)."""
    path, tlog = split_log_arg(path)
    if not path.is_file():
        raise LogError(f"log {path} does not exist")
    suffix = path.suffix.lower()
    if suffix not in (".bin", ".tlog"):
        raise LogError(f"log {path}: unknown kind {path.suffix!r}; give a DataFlash .bin or a telemetry .tlog")
    if tlog is not None and suffix != ".bin":
        raise LogError(f"{path}+{tlog}: a merged log is DIVE.bin+DIVE.tlog (the states from the DataFlash log)")
    if not (0.005 <= dt <= 1.0):
        raise LogError(f"dt must be in [0.005, 1] s, got {dt}")
    kind = suffix[1:]
    rows, counts = _read_messages(path, kind)
    chosen = _pick(rows, kind, path)
    if kind == "bin":
        t_out, pwm = _table(rows["RCOU"], [f"C{i}" for i in range(1, 15)], path, "RCOU")
        pwm = torch.cat((pwm, torch.zeros(len(pwm), 2, dtype=torch.float64)), 1)
        if tlog is not None:
            t_out, pwm, merged = _merge_outputs(t_out, pwm, path, tlog)
            counts.update(merged)
            kind = "bin+tlog"
        kf = chosen["EKF velocity and position"]
        t_v, nav = _table(rows[kf], ["VN", "VE", "VD", "PN", "PE", "PD"], path, kf)
        att = chosen["attitude"]
        if att in ("XKQ", "NKQ"):
            t_q, q = _table(rows[att], ["Q1", "Q2", "Q3", "Q4"], path, att)
        else:
            t_q, e = _table(rows[att], ["Roll", "Pitch", "Yaw"], path, att)
            q = _euler_to_quat(*torch.deg2rad(e).unbind(-1))
        t_g, gyro = _table(rows["IMU"], ["GyrX", "GyrY", "GyrZ"], path, "IMU")
        t_a, acc = _optional_table(rows["IMU"], ["AccX", "AccY", "AccZ"], path, "IMU accelerometer")
        arm_events = sorted([(r[0], bool(r[1]["ArmState"])) for r in rows.get("ARM", [])])
    else:
        t_out, pwm = _servo_table(rows, path)
        t_v, nav = _table(rows["LOCAL_POSITION_NED"], ["vx", "vy", "vz", "x", "y", "z"], path, "LOCAL_POSITION_NED")
        t_q, a = _table(rows["ATTITUDE"], ["roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"], path, "ATTITUDE")
        q = _euler_to_quat(*a[:, :3].unbind(-1))
        t_g, gyro = t_q, a[:, 3:6]
        t_a, acc = None, None
        if len(rows.get("SCALED_IMU", ())) >= 2:  # mG, body
            t_a, acc = _optional_table(rows["SCALED_IMU"], ["xacc", "yacc", "zacc"], path, "SCALED_IMU")
            acc = None if acc is None else acc * (1e-3 * 9.80665)  # mG
        arm_events = []
    q = q / q.norm(dim=-1, keepdim=True)
    # consecutive samples on the same hemisphere, so that interpolating them is interpolating the rotation
    sign = torch.ones(len(q), dtype=q.dtype)
    dots = (q[1:] * q[:-1]).sum(-1)
    sign[1:] = torch.cumprod(torch.where(dots < 0, -1.0, 1.0).to(q.dtype), 0)
    q = q * sign.unsqueeze(-1)
    start = max(float(s[0]) for s in (t_out, t_v, t_q, t_g))
    end = min(float(s[-1]) for s in (t_out, t_v, t_q, t_g))
    if end - start < min_duration_s:
        raise LogError(f"{path}: only {max(end - start, 0.0):.1f} s where motor outputs, velocity, attitude and gyro "
                       f"all overlap; the fit needs at least {min_duration_s:g} s (a truncated log?)")
    t = start + dt * torch.arange(int(math.floor((end - start) / dt)) + 1, dtype=torch.float64)
    i_out = (torch.searchsorted(t_out, t, right=True) - 1).clamp(min=0)
    quat = _interp(t_q, q, t)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    nav_g = _interp(t_v, nav, t)
    valid = _covered(t_v, t, max_gap_s) & _covered(t_q, t, max_gap_s) & _covered(t_g, t, max_gap_s)
    valid &= (t - t_out[i_out]) <= max_gap_s
    # from the first motor output off neutral on: before it the vehicle may be on deck, on a stand or held by a
    # diver (the SITL bridge holds it at its start pose, deploy.sitl_bridge), which no model of free motion fits
    moving = (pwm[:, :8] != 1500) & (pwm[:, :8] > 0)
    if bool(moving.any()):
        valid &= t >= t_out[int(moving.any(-1).nonzero()[0])]
    if arm_events:  # DataFlash: only while armed (a log may begin before arming)
        ev_t = torch.tensor([e[0] for e in arm_events], dtype=torch.float64)
        ev_a = torch.tensor([e[1] for e in arm_events])
        j = torch.searchsorted(ev_t, t, right=True) - 1
        armed = torch.where(j >= 0, ev_a[j.clamp(min=0)], torch.tensor(True))  # logs start at arming by default
        valid &= armed
    has_acc = t_a is not None and acc is not None and len(t_a) >= 2
    return DiveLog(t=t - start, pwm=pwm[i_out], quat=quat, vel_ned=nav_g[:, 0:3], pos_ned=nav_g[:, 3:6],
                   gyro=_interp(t_g, gyro, t), valid=valid, dt=float(dt),
                   path=str(path) if tlog is None else f"{path}+{tlog}", kind=kind,
                   counts={k: counts[k] for k in sorted(counts)}, pwm_times=t_out - start, pwm_raw=pwm,
                   accel_times=(t_a - start).contiguous() if has_acc else None, accel_raw=acc if has_acc else None)


def to_record(log: DiveLog, model, lead_s: float = 0.0, jitter: torch.Generator | None = None, mean: bool = True,
              accel_lead_s: float | None = None):
    """The :class:`torchsub.envs.sysid.Record` of a dive for ``model`` (its state layout and action space).

    ``accel_lead_s``: the 6-DOF record carries the accelerometer with this lead (:meth:`DiveLog.accel`); None: none.

    Each step's input is the logged outputs' mean over the step (``mean``, what the model's zero-order hold
    integrates), or the output at its start (:meth:`DiveLog.outputs`).

    ``bluerov2_6dof`` (``action_mode="thrusters"``): the motor outputs of the frame's thrusters, the state from
    the EKF's position, velocity (rotated into the body frame) and attitude and the gyro. ``bluerov2_4dof``: the
    pilot axes the standard frame's mixer turned into those outputs (least squares over its six motors: exact
    while no motor saturates), the state from the same navigation (:meth:`state_from_navigation`).
    """
    from torchsub.envs.gnc import quat_to_euler
    from torchsub.envs.sysid import Record, body_state_6dof

    if model.name == "bluerov2_6dof":
        n = model.frame_spec.n_thrusters
        state = body_state_6dof(log.pos_ned, log.quat, log.vel_ned, log.gyro)
        return Record(state=state, inputs=log.outputs(n, lead_s, jitter, mean), valid=log.valid, dt=log.dt, name=log.path,
                      accel=None if accel_lead_s is None else log.accel(accel_lead_s))
    if model.name == "bluerov2_4dof":
        from torchsub.envs.vehicles.thrusters import FRAMES

        frame = FRAMES["vectored"]
        A = frame.axis_matrix().to(torch.float64)  # [4 axes, 6 motors]: outputs = axes @ A
        axes = log.outputs(frame.n_thrusters, lead_s, jitter, mean) @ torch.linalg.pinv(A)
        order = [frame.axes.index(a) for a in ("forward", "lateral", "throttle", "yaw")]  # the 4-DOF action order
        state = model.state_from_navigation(log.pos_ned, log.vel_ned, quat_to_euler(log.quat), log.gyro)
        return Record(state=state, inputs=axes[:, order].clamp(-1, 1), valid=log.valid, dt=log.dt, name=log.path)
    raise LogError(f"no dive-log fit for model {model.name!r}")
