"""ArduSub's MAVLink conventions, in one place (see ``shared/ARDUSUB.md``).

Both sides of our loopback use these: the runner (:mod:`deploy.runner`)
encodes pilot axes into ``MANUAL_CONTROL``, the test vehicle
(:mod:`deploy.loopback`) decodes them as ArduSub does. Sources: ArduSub 4.x
``joystick.cpp`` (``transform_manual_control_to_rc_override``),
``mode_manual.cpp`` (``norm_input`` per channel, no dead zone in MANUAL),
``mode.h`` (mode numbers), ``AP_Motors6DOF`` (axis meanings).

Pilot axes (the models' ``pilot`` actions, :mod:`envs.vehicles.thrusters`),
each in [-1, 1]: ``forward`` (+ ahead), ``lateral`` (+ starboard),
``throttle`` (+ up), ``yaw`` (+ clockwise from above), ``roll``
(+ starboard down), ``pitch`` (+ nose up).
"""

from __future__ import annotations

import math

__all__ = [
    "GCS_SYSID", "MAV_TYPE_SUBMARINE", "MAV_AUTOPILOT_ARDUPILOTMEGA", "MODES", "MODE_NAMES", "PILOT_AXES", "PILOT_AXIS",
    "NEUTRAL", "encode_manual_control", "decode_manual_control",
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

# MANUAL_CONTROL.enabled_extensions bits: 0 -> s (pitch), 1 -> t (roll)
_EXT_PITCH, _EXT_ROLL = 1, 2


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def encode_manual_control(axes: dict[str, float]) -> dict[str, int]:
    """Pilot axes in [-1, 1] -> ``MANUAL_CONTROL`` fields.

    ``x, y, r`` = ``1000·axis`` (−1000..1000), ``z = 500 + 500·throttle``
    (0..1000, 500 neutral), ``s, t`` = pitch, roll (extension fields, flagged
    in ``enabled_extensions`` only when the axes are given). Every value must
    be finite (the runner neutralises non-finite actions before this).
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
        "r": round(1000 * g["yaw"]), "s": round(1000 * g["pitch"]), "t": round(1000 * g["roll"]),
        "enabled_extensions": ext,
    }


def decode_manual_control(x: int, y: int, z: int, r: int, s: int = 0, t: int = 0, enabled_extensions: int = 0,
                          js_gain: float = 0.5, thr_gain: float = 1.0) -> tuple[dict[str, float], dict[str, int]]:
    """``MANUAL_CONTROL`` -> (pilot axes in [-1, 1], RC PWM per channel), as ArduSub does.

    ``pwm = 1500 + v·0.4·JS_GAIN`` on forward, lateral, yaw (and pitch, roll
    when enabled), throttle ``z·0.8·gain·JS_THR_GAIN + 1500 − 500·0.8·gain·
    JS_THR_GAIN``, all clamped to 1100–1900 µs; MANUAL mode then reads
    ``norm_input = (pwm − 1500)/400``. With the default ``JS_GAIN = 0.5`` a
    full ±1000 stick gives only ±0.5: a policy needs ``JS_GAIN = 1`` for its
    full authority (the runner can set it).
    """
    rpy = 0.4 * js_gain
    ts = 0.8 * js_gain * thr_gain

    def pwm(v, scale, base=1500.0):
        return int(_clip(round(base + v * scale), 1100, 1900))

    ch = {
        "pitch": pwm(s, rpy) if enabled_extensions & _EXT_PITCH else 1500,
        "roll": pwm(t, rpy) if enabled_extensions & _EXT_ROLL else 1500,
        "throttle": pwm(z, ts, 1500.0 - 500.0 * ts),
        "yaw": pwm(r, rpy), "forward": pwm(x, rpy), "lateral": pwm(y, rpy),
    }
    return {a: (ch[a] - 1500) / 400.0 for a in PILOT_AXES}, ch
