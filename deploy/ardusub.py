"""ArduSub's MAVLink conventions, in one place (docs/ardusub.md).

Both sides of our loopback use these: the runner (:mod:`torchsub.deploy.runner`)
encodes pilot axes into ``RC_CHANNELS_OVERRIDE`` or ``MANUAL_CONTROL``, the
test vehicle (:mod:`torchsub.deploy.loopback`) decodes them as ArduSub does. Sources
(ArduPilot/ardupilot, ArduSub 4.7): ``ArduSub/joystick.cpp``
(``init_joystick``, ``transform_manual_control_to_rc_override``),
``ArduSub/GCS_MAVLink_Sub.cpp`` (pilot input only from ``MAV_GCS_SYSID``),
``ArduSub/mode_manual.cpp`` (``norm_input`` per channel, no dead zone in
MANUAL), ``ArduSub/mode.h`` (mode numbers), ``AP_Motors6DOF`` (axis
meanings), ``ArduSub/failsafe.cpp`` (the pilot-input failsafe is compiled
out of SITL builds).

Joystick gain: ArduSub has **no** ``JS_GAIN`` parameter. The runtime gain
starts at ``JS_GAIN_DEFAULT`` (0.5) limited to ``[JS_GAIN_MIN, JS_GAIN_MAX]``
(0.25, 1.0) at boot, and only the gain buttons change it afterwards. It
scales ``MANUAL_CONTROL`` only; ``RC_CHANNELS_OVERRIDE`` sets the RC PWM
directly, which is why the runner uses it by default (full authority, no
reboot, no button mapping). Both count as pilot input for ArduSub's
failsafe (``failsafe.last_pilot_input_ms``).

Pilot axes (the models' ``pilot`` actions, :mod:`torchsub.envs.vehicles.thrusters`),
each in [-1, 1]: ``forward`` (+ ahead), ``lateral`` (+ starboard),
``throttle`` (+ up), ``yaw`` (+ clockwise from above), ``roll``
(+ starboard down), ``pitch`` (+ nose up).
"""

from __future__ import annotations

import math

__all__ = [
    "GCS_SYSID", "MAV_TYPE_SUBMARINE", "MAV_AUTOPILOT_ARDUPILOTMEGA", "MODES", "MODE_NAMES", "PILOT_AXES", "PILOT_AXIS",
    "NEUTRAL", "encode_manual_control", "decode_manual_control", "RC_CHANNEL", "encode_rc_override", "decode_rc_override",
    "PARAM_ALIASES", "joystick_gain", "PILOT_INPUTS",
]

#: the GCS system id ArduSub accepts pilot input from (``MAV_GCS_SYSID``, was ``SYSID_MYGCS``)
GCS_SYSID = 255
#: our component id: MAV_COMP_ID_ONBOARD_COMPUTER (a companion computer runs the policy)
RUNNER_COMPID = 191
MAV_TYPE_SUBMARINE = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
#: ArduSub custom_mode numbers (``mode.h``); pymavlink 2.4.50's map lacks 20, 21
MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7, "SURFACE": 9,
    "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21,
}
MODE_NAMES = {v: k for k, v in MODES.items()}
PILOT_AXES = ("forward", "lateral", "throttle", "yaw", "roll", "pitch")
#: ArduSub pilot axis driven by each model action axis (the 4-DOF model's heave is throttle, + up)
PILOT_AXIS = {
    "surge": "forward", "sway": "lateral", "heave": "throttle", "yaw": "yaw",
    "forward": "forward", "lateral": "lateral", "throttle": "throttle", "roll": "roll", "pitch": "pitch",
}
#: the neutral pilot command (centred sticks, throttle at its 500 midpoint)
NEUTRAL = {a: 0.0 for a in PILOT_AXES}

#: RC_CHANNELS_OVERRIDE channel (1-based) of each pilot axis (ArduSub's RCMAP defaults)
RC_CHANNEL = {"pitch": 1, "roll": 2, "throttle": 3, "yaw": 4, "forward": 5, "lateral": 6}
#: how the runner sends pilot axes: RC PWM directly, or joystick-scaled MANUAL_CONTROL
PILOT_INPUTS = ("rc_override", "manual_control")
#: parameters renamed in ArduPilot 4.7 (first name) and their 4.1-4.6 names (second)
PARAM_ALIASES = {"MAV_GCS_SYSID": "SYSID_MYGCS", "MAV_SYSID": "SYSID_THISMAV"}
#: RC_CHANNELS_OVERRIDE "leave this channel alone" on channels 1-8
RC_IGNORE = 65535

# MANUAL_CONTROL.enabled_extensions bits: 0 -> s (pitch), 1 -> t (roll)
_EXT_PITCH, _EXT_ROLL = 1, 2


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def encode_manual_control(axes: dict[str, float]) -> dict[str, int]:
    """Pilot axes in [-1, 1] -> ``MANUAL_CONTROL`` fields.

    ``x, y, r`` = ``1000·axis`` (−1000..1000), ``z = 500 + 500·throttle``
    (0..1000, 500 neutral), ``s, t`` = ``400·`` pitch, roll: ArduSub adds the
    extension fields to 1500 µs **unscaled by the joystick gain**
    (``transform_manual_control_to_rc_override``: ``s + pitchTrim + 1500``),
    so ±400 is full authority. ``enabled_extensions`` flags them when given
    (ArduSub does not read the flags; MAVLink 2 zero-fills absent fields).
    Every value must be finite (the runner neutralises non-finite actions
    before this).
    """
    for k, v in axes.items():
        if k not in PILOT_AXES:
            raise ValueError(f"unknown pilot axis {k!r}; known: {PILOT_AXES}")
        if not math.isfinite(v):
            raise ValueError(f"pilot axis {k} is not finite ({v})")
    g = {a: _clip(float(axes.get(a, 0.0)), -1.0, 1.0) for a in PILOT_AXES}
    ext = (_EXT_PITCH if "pitch" in axes else 0) | (_EXT_ROLL if "roll" in axes else 0)
    return {
        "x": round(1000 * g["forward"]), "y": round(1000 * g["lateral"]), "z": round(500 + 500 * g["throttle"]),
        "r": round(1000 * g["yaw"]), "s": round(400 * g["pitch"]), "t": round(400 * g["roll"]),
        "enabled_extensions": ext,
    }


def decode_manual_control(x: int, y: int, z: int, r: int, s: int = 0, t: int = 0, enabled_extensions: int = 0,
                          js_gain: float = 0.5, thr_gain: float = 1.0) -> tuple[dict[str, float], dict[str, int]]:
    """``MANUAL_CONTROL`` -> (pilot axes in [-1, 1], RC PWM per channel), as ArduSub 4.7 does.

    ``pwm = 1500 + v·0.4·gain`` on forward, lateral, yaw; throttle
    ``z·0.8·gain·JS_THR_GAIN + 1500 − 500·0.8·gain·JS_THR_GAIN``; pitch, roll
    ``1500 + s``, ``1500 + t`` (not scaled; ``enabled_extensions`` is not
    read); all clamped to 1100–1900 µs (truncated toward zero, as
    ``constrain_int16``); MANUAL mode then reads ``norm_input = (pwm −
    1500)/400``. ``js_gain`` is the runtime gain
    (:func:`joystick_gain`: 0.5 by default), so a full ±1000 stick gives only
    ±0.5 unless the gain is 1.
    """
    rpy = 0.4 * js_gain
    ts = 0.8 * js_gain * thr_gain

    def pwm(v, scale, base=1500.0):
        # constrain_int16 truncates; +1e-3 absorbs the float32 rounding of the firmware's 0.4f*gain (1380, not 1379)
        return int(_clip(math.floor(base + v * scale + 1e-3), 1100, 1900))

    ch = {
        "pitch": pwm(s, 1.0), "roll": pwm(t, 1.0),
        "throttle": pwm(z, ts, 1500.0 - 500.0 * ts),
        "yaw": pwm(r, rpy), "forward": pwm(x, rpy), "lateral": pwm(y, rpy),
    }
    return {a: (ch[a] - 1500) / 400.0 for a in PILOT_AXES}, ch


def joystick_gain(params: dict[str, float]) -> float | None:
    """The joystick gain ArduSub starts with: ``JS_GAIN_DEFAULT`` limited to ``[JS_GAIN_MIN, JS_GAIN_MAX]``.

    ``None`` when ``JS_GAIN_DEFAULT`` is unknown. (Gain buttons pressed since
    boot change the runtime gain; only :func:`torchsub.deploy.runner` 's measurement
    from ``SERVO_OUTPUT_RAW`` sees that.)
    """
    if "JS_GAIN_DEFAULT" not in params:
        return None
    lo, hi = params.get("JS_GAIN_MIN", 0.25), params.get("JS_GAIN_MAX", 1.0)
    return min(max(params["JS_GAIN_DEFAULT"], lo), hi)


def encode_rc_override(axes: dict[str, float]) -> list[int]:
    """Pilot axes in [-1, 1] -> ``RC_CHANNELS_OVERRIDE`` channels 1-8 (µs).

    ``1500 + 400·axis`` on each pilot channel (:data:`RC_CHANNEL`), which MANUAL
    mode reads back as ``norm_input = axis``: full authority, whatever the
    joystick gain. Roll and pitch are sent as 1500 when not given (held
    neutral, never left to another source); channels 7, 8 (camera) are left alone.
    """
    for k, v in axes.items():
        if k not in PILOT_AXES:
            raise ValueError(f"unknown pilot axis {k!r}; known: {PILOT_AXES}")
        if not math.isfinite(v):
            raise ValueError(f"pilot axis {k} is not finite ({v})")
    ch = [RC_IGNORE] * 8
    for a, c in RC_CHANNEL.items():
        ch[c - 1] = round(1500 + 400 * _clip(float(axes.get(a, 0.0)), -1.0, 1.0))
    return ch


def decode_rc_override(channels) -> dict[str, int]:
    """``RC_CHANNELS_OVERRIDE`` channels 1-8 -> PWM per pilot axis for the channels it sets (0 / 65535: left alone)."""
    out = {}
    for a, c in RC_CHANNEL.items():
        v = int(channels[c - 1])
        if v not in (0, RC_IGNORE):
            out[a] = int(_clip(v, 1100, 1900))
    return out
