"""ArduSub's assisted flight modes (STABILIZE, ALT_HOLD) as a batched torch layer between the pilot's sticks and the mixer.

A pilot of a BlueROV2 rarely flies MANUAL: in STABILIZE ArduSub holds the
vehicle level and turns the yaw stick into a yaw-rate target (holding the
heading when the stick is centred); ALT_HOLD adds depth hold, the throttle
stick becoming a climb-rate target. This module re-implements those loops,
batched, so that a policy trains against the loop it will fly.

Written by hand because no library models an autopilot between a policy and
the thrusters; it follows the firmware's source (ArduPilot, ArduSub
V4.7.0-dev, https://github.com/ArduPilot/ardupilot) function by function:

Sticks (``RC_CHANNELS_OVERRIDE`` PWM ``1500 + 400·a``, what the runner sends)
    * forward, lateral: ``norm_input`` = ``a``, straight to the mixer
      (``ModeStabilize::run``, ``ModeAlthold::run_post``).
    * yaw: ``pwm_to_angle_dz_trim(RC4_DZ·gain)`` × 4500 cdeg × ``ACRO_YAW_P``
      cdeg/s (``Sub::get_pilot_desired_yaw_rate``) with ``gain`` the joystick
      gain at boot (``JS_GAIN_DEFAULT``): full stick 152 °/s.
    * throttle, STABILIZE: straight to the mixer (as MANUAL).
    * throttle, ALT_HOLD: ``control_in = 1000·(pwm − 1130)/770`` (RC3_DZ 30),
      dead band ``±THR_DZ·gain`` around mid stick (480), then
      ``PILOT_SPEED_DN``/``PILOT_SPEED_UP`` (``Sub::get_pilot_desired_climb_rate``;
      the joystick gain scales only the dead band). Checked against SITL's
      log (``PSCD.DVD``): 0.119 m/s for a +0.15 stick on the standard frame
      (``PILOT_SPEED_UP`` 200), 0.186 m/s for −0.25 on the Heavy frame (100).
    * roll, pitch: held level (targets 0).

Attitude (``AC_AttitudeControl``, ``AC_AttitudeControl_Sub``)
    Target roll/pitch shaped by ``input_shaping_angle`` (``ATC_INPUT_TC``,
    ``ATC_ACCEL_*_MAX``); yaw target rate slewed by the yaw accel limit, and
    after 250 ms of centred stick the heading at that instant is held
    (``ATC_SLEW_YAW``). Angle errors -> rate targets through
    ``sqrt_controller`` (``ATC_ANG_*_P``, half the accel limits), plus the
    target's own rates as feed-forward (``ATC_RATE_FF_ENAB``); yaw feedback
    fades out between 30° and 60° of tilt error. Rate PIDs (``AC_PID``:
    target filter ``FLTT``, derivative filter ``FLTD``, integrator clamp
    ``IMAX``) give the roll, pitch and yaw mixer inputs.

Depth (``AC_PosControl``, up axis, in the cm/s units of this firmware's ``PSC_*Z*`` parameters)
    The desired velocity is shaped towards the climb-rate target with jerk
    ``PSC_JERK_Z`` and acceleration ``PILOT_ACCEL_Z`` (``shape_vel_accel``),
    integrated into a desired depth; position P (``PSC_POSZ_P``,
    ``sqrt_controller``, error clamped by the correction limits) -> velocity
    P (``PSC_VELZ_P``, 5 Hz error filter) -> acceleration PID
    (``PSC_ACCZ_*``, 20 Hz error filter, integrator at least the hover
    throttle) -> throttle ``0.5 + 0.001·(PID + FF)``, low-passed at 2 Hz
    (``POSCONTROL_THROTTLE_CUTOFF_FREQ``) before the mixer.

Mixer: ArduSub's (``AP_Motors6DOF``), :func:`torchsub.envs.vehicles.thrusters.mix`,
with all six axes (the standard frame's vertical thrusters take the roll
output; no motor takes pitch there, so pitch is uncontrolled on it).

Differences from the firmware, and why
    * Truth instead of the EKF (attitude, depth, velocity, acceleration as
      the simulated IMU would give them, acceleration filtered at
      ``INS_ACCEL_FILTER``).
    * Euler-angle errors instead of the quaternion thrust-vector/heading
      split (identical at small tilt; the tasks stop at 20-30° of tilt).
    * The loop runs at ``rate_hz`` (default 40 Hz, not 400 Hz) with one
      physics step per tick: chosen by measurement against SITL (docs/results/assisted-modes.md,
      "The layer against ArduSub": 40 Hz matched it as closely as 400 Hz, at a tenth of
      the cost); the filters' coefficients follow the tick length.
    * Not modelled: the surface and bottom detectors (the tasks have no free
      surface or sea floor), SET_ATTITUDE_TARGET, battery limits.

Parameter values: :data:`ARDUSUB_DEFAULTS`, as read from ArduSub V4.7.0-dev
SITL with ArduPilot's ``sub.parm`` (``PARAM_REQUEST_LIST``), and per frame
:data:`FRAME_PARAMS` (:func:`frame_params`): the depth loop's six values that
ArduPilot's ``sub.parm`` sets for the standard frame while ``sub-6dof.parm``
leaves the Heavy frame on the firmware's compiled defaults (read from each
frame's DataFlash ``PARM`` records). Until this split the layer flew the
Heavy frame's depth loop with the standard frame's gains and halved the
standard frame's climb rates (a factor fitted to a Heavy-frame flight).

Shapes: every function works component-first, each quantity a ``[B]``
tensor (the 6-DOF model's integrator layout); the controller's memory is a
``[N_STATE, B]`` block appended to the vehicle state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

__all__ = ["MODES", "ASSISTED_MODES", "ARDUSUB_DEFAULTS", "FRAME_PARAMS", "frame_params", "AutopilotConfig", "N_STATE", "STATE_NAMES",
           "initial_memory", "constants", "tick", "sqrt_controller", "pilot_yaw_rate", "pilot_climb_rate"]

#: flight modes of the layer (``manual``: sticks straight to the mixer, as before)
MODES = ("manual", "stabilize", "alt_hold")
ASSISTED_MODES = ("stabilize", "alt_hold")

#: ArduSub V4.7.0-dev SITL with ``sub.parm``, read back over MAVLink (module docstring). Units as the firmware's.
ARDUSUB_DEFAULTS = {
    "ATC_ANG_RLL_P": 6.0, "ATC_ANG_PIT_P": 6.0, "ATC_ANG_YAW_P": 6.0,
    "ATC_ACCEL_R_MAX": 110000.0, "ATC_ACCEL_P_MAX": 110000.0, "ATC_ACCEL_Y_MAX": 110000.0,  # cdeg/s²
    "ATC_INPUT_TC": 0.15, "ATC_SLEW_YAW": 6000.0, "ATC_RATE_Y_MAX": 180.0,  # s, cdeg/s, deg/s
    "ATC_RAT_RLL_P": 0.135, "ATC_RAT_RLL_I": 0.09, "ATC_RAT_RLL_D": 0.0036, "ATC_RAT_RLL_IMAX": 0.444,
    "ATC_RAT_RLL_FLTT": 30.0, "ATC_RAT_RLL_FLTD": 30.0,
    "ATC_RAT_PIT_P": 0.135, "ATC_RAT_PIT_I": 0.09, "ATC_RAT_PIT_D": 0.0036, "ATC_RAT_PIT_IMAX": 0.444,
    "ATC_RAT_PIT_FLTT": 30.0, "ATC_RAT_PIT_FLTD": 30.0,
    "ATC_RAT_YAW_P": 0.18, "ATC_RAT_YAW_I": 0.018, "ATC_RAT_YAW_D": 0.0, "ATC_RAT_YAW_IMAX": 0.222,
    "ATC_RAT_YAW_FLTT": 5.0, "ATC_RAT_YAW_FLTD": 5.0,
    "ACRO_YAW_P": 3.375, "RC4_DZ": 40.0, "RC3_DZ": 30.0, "THR_DZ": 100.0, "JS_GAIN_DEFAULT": 0.5,
    "PILOT_SPEED_UP": 200.0, "PILOT_SPEED_DN": 0.0, "PILOT_ACCEL_Z": 200.0,  # cm/s, cm/s²
    "PSC_POSZ_P": 3.0, "PSC_VELZ_P": 8.0, "PSC_VELZ_FLTE": 5.0, "PSC_JERK_Z": 8.0,  # m/s³
    "PSC_ACCZ_P": 2.0, "PSC_ACCZ_I": 4.0, "PSC_ACCZ_FF": 0.75, "PSC_ACCZ_IMAX": 100.0, "PSC_ACCZ_FLTE": 20.0,
    "MOT_THST_HOVER": 0.5, "INS_ACCEL_FILTER": 20.0,
}

#: the depth loop's parameters that differ between the frames' SITL defaults (module docstring): ``sub.parm``
#: (standard) sets them, ``sub-6dof.parm`` (Heavy) leaves ArduSub's compiled defaults; both read back from the
#: ``PARM`` records of each frame's ArduSub V4.7.0-dev SITL DataFlash log
FRAME_PARAMS = {
    "vectored": {"PILOT_SPEED_UP": 200.0, "PILOT_ACCEL_Z": 200.0, "PSC_JERK_Z": 8.0,
                 "PSC_ACCZ_P": 2.0, "PSC_ACCZ_I": 4.0, "PSC_ACCZ_FF": 0.75},
    "vectored_6dof": {"PILOT_SPEED_UP": 100.0, "PILOT_ACCEL_Z": 100.0, "PSC_JERK_Z": 50.0,
                      "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 0.1, "PSC_ACCZ_FF": 0.0},
}


def frame_params(frame: str) -> dict:
    """The layer's parameters for one ArduSub frame (:data:`ARDUSUB_DEFAULTS` with :data:`FRAME_PARAMS`)."""
    if frame not in FRAME_PARAMS:
        raise ValueError(f"no autopilot parameters for frame {frame!r}; frames: {sorted(FRAME_PARAMS)}")
    return {**ARDUSUB_DEFAULTS, **FRAME_PARAMS[frame]}


#: the controller's memory, one row each (component-first ``[N_STATE, B]``)
STATE_NAMES = (
    "roll_t", "pitch_t", "yaw_t",  # attitude target (rad)
    "droll_t", "dpitch_t", "dyaw_t",  # its Euler rates (rad/s)
    "yaw_hold", "since_yaw_input",  # heading held (rad), time since the yaw stick was last off centre (s)
    "rate_t_p", "rate_t_q", "rate_t_r",  # rate PIDs: filtered targets (rad/s)
    "err_p", "err_q",  # previous roll/pitch rate errors (for D)
    "d_p", "d_q",  # filtered derivatives
    "i_p", "i_q", "i_r",  # integrators (mixer units)
    "z_d", "vz_d", "az_d",  # depth: desired position, velocity, acceleration (NED, m, m/s, m/s²)
    "vel_err_f", "acc_err_f", "acc_i",  # velocity-error filter (m/s), accel-error filter (m/s²), accel integrator
    "thr_f", "acc_meas_f", "vz_prev",  # filtered throttle (0..1), filtered measured accel (m/s², down), last vz
)
N_STATE = len(STATE_NAMES)
_IX = {n: i for i, n in enumerate(STATE_NAMES)}


@dataclass(frozen=True)
class AutopilotConfig:
    """One mode of the layer and its parameters (firmware names and units, :data:`ARDUSUB_DEFAULTS`)."""

    mode: str = "alt_hold"
    rate_hz: float = 40.0
    params: dict = field(default_factory=lambda: dict(ARDUSUB_DEFAULTS))

    def __post_init__(self):
        if self.mode not in ASSISTED_MODES:
            raise ValueError(f"autopilot mode must be one of {ASSISTED_MODES}, got {self.mode!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 10.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"autopilot rate_hz must be in [10, 1000] Hz, got {self.rate_hz!r}")
        unknown = set(self.params) - set(ARDUSUB_DEFAULTS)
        if unknown:
            raise ValueError(f"unknown autopilot parameter(s) {sorted(unknown)}; known: {sorted(ARDUSUB_DEFAULTS)}")


def sqrt_controller(error: torch.Tensor, p, accel, dt: float) -> torch.Tensor:
    """ArduPilot's ``sqrt_controller``: linear ``p·e`` near zero, ``√(2a(|e| − a/2p²))`` beyond.

    ``p`` and ``accel`` are floats or tensors broadcasting against ``error`` (one per row); ``accel > 0``.
    The firmware also caps the output at ``|e|/dt``; that cap never binds while ``p·dt ≤ 1`` (the
    square-root branch lies below the linear one), which :func:`constants` checks for the tensor gains, so
    it is applied only for a float ``p`` with ``p·dt > 1`` (the Heavy frame's velocity shaping at 40 Hz:
    ``PSC_JERK_Z / PILOT_ACCEL_Z`` = 50/s).
    """
    lin = accel / (p * p)
    mag = error.abs()
    root = torch.sqrt((mag * (2.0 * accel) - accel * lin).clamp_min_(0.0))
    out = torch.where(mag <= lin, p * error, torch.copysign(root, error))
    if isinstance(p, (int, float)) and p * dt > 1.0:
        out = torch.maximum(torch.minimum(out, mag / dt), -mag / dt)
    return out


def _inv_sqrt_controller(v: float, p: float, accel: float) -> float:
    """The error at which :func:`sqrt_controller` gives ``v`` (ArduPilot's ``inv_sqrt_controller``)."""
    if accel <= 0.0:
        return v / p
    if p <= 0.0:
        return v * v / (2.0 * accel)
    if v <= accel / p:
        return v / p
    return accel / (2.0 * p * p) + v * v / (2.0 * accel)


def _alpha(cutoff_hz: float, dt: float) -> float:
    """Low-pass coefficient of ArduPilot's first-order filters (``calc_lowpass_alpha_dt``); 1 = no filter."""
    if cutoff_hz <= 0.0:
        return 1.0
    return dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))


def pilot_yaw_rate(stick: torch.Tensor, P: dict) -> torch.Tensor:
    """Yaw-rate target (rad/s, + clockwise seen from above) of a yaw stick ``a`` in [-1, 1] (PWM ``1500 + 400a``)."""
    dz = P["RC4_DZ"] * P["JS_GAIN_DEFAULT"]  # µs: the dead zone is scaled by the joystick gain
    over = (400.0 * stick.abs() - dz).clamp_min(0.0) / (400.0 - dz)
    return torch.copysign(over, stick) * (4500.0 * P["ACRO_YAW_P"] * math.pi / 18000.0)


def _pilot_speeds(P: dict) -> tuple[float, float]:
    """``(up, down)`` pilot speed limits (cm/s): ``PILOT_SPEED_DN`` 0 means the up speed (``Sub::get_pilot_speed_dn``)."""
    return P["PILOT_SPEED_UP"], P["PILOT_SPEED_DN"] or P["PILOT_SPEED_UP"]


def pilot_climb_rate(stick: torch.Tensor, P: dict) -> torch.Tensor:
    """Climb-rate target (m/s, + up) of a throttle stick ``a`` in [-1, 1] in ALT_HOLD (module docstring)."""
    dz = P["RC3_DZ"]
    low = 1100.0 + dz
    control_in = (1000.0 * (1500.0 + 400.0 * stick - low) / (1900.0 - low)).clamp(0.0, 1000.0)
    mid = 1000.0 * (1500.0 - low) / (1900.0 - low)
    band = P["THR_DZ"] * P["JS_GAIN_DEFAULT"]
    bottom, top = mid - band, mid + band
    up, dn = _pilot_speeds(P)
    rate = torch.where(control_in < bottom, dn * (control_in - bottom) / bottom,
                       torch.where(control_in > top, up * (control_in - top) / (1000.0 - top),
                                   torch.zeros_like(control_in)))
    return rate.clamp(-dn, up) / 100.0  # cm/s -> m/s


def initial_memory(euler: torch.Tensor, z: torch.Tensor, vz: torch.Tensor) -> torch.Tensor:
    """The controller's memory at mode entry ``[N_STATE, B]``: targets at the current attitude and depth.

    ``euler [3, B]`` (rad), ``z``, ``vz`` ``[B]`` (NED depth m, m/s). The
    heading is held from the start, the throttle filter sits at neutral.
    """
    mem = euler.new_zeros((N_STATE, *z.shape))
    mem[0:3] = euler
    mem[_IX["yaw_hold"]] = euler[2]
    mem[_IX["since_yaw_input"]] = 1.0
    mem[_IX["z_d"]] = z
    mem[_IX["vz_d"]] = vz
    mem[_IX["thr_f"]] = 0.5
    mem[_IX["vz_prev"]] = vz
    return mem


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """``a`` wrapped to [−π, π] (rad); ``round`` rather than ``remainder``, which measured ~5x slower on CPU."""
    return torch.add(a, torch.round(a * (0.5 / math.pi)), alpha=-2.0 * math.pi)


def constants(cfg: AutopilotConfig, device=None, dtype=torch.float32) -> dict:
    """The per-row gains of :func:`tick` as ``[k, 1]`` tensors (built once per config, device and dtype)."""
    P, dt = cfg.params, 1.0 / cfg.rate_hz
    d2r = math.pi / 18000.0
    acc = (P["ATC_ACCEL_R_MAX"] * d2r, P["ATC_ACCEL_P_MAX"] * d2r, P["ATC_ACCEL_Y_MAX"] * d2r)
    # attitude_controller_run_quat: half the accel limits, within [40, 720] °/s² (roll, pitch), [10, 120] °/s² (yaw)
    acc_fb = (min(max(0.5 * acc[0], math.radians(40.0)), math.radians(720.0)),
              min(max(0.5 * acc[1], math.radians(40.0)), math.radians(720.0)),
              min(max(0.5 * acc[2], math.radians(10.0)), math.radians(120.0)))
    axes = ("RLL", "PIT", "YAW")
    # (the velocity shaping's PSC_JERK_Z / PILOT_ACCEL_Z is not among them: sqrt_controller caps it, see there)
    gains = [1.0 / max(P["ATC_INPUT_TC"], 0.01), P["PSC_POSZ_P"], *(P[f"ATC_ANG_{a}_P"] for a in axes)]
    if max(gains) * dt > 1.0:
        raise ValueError(f"autopilot rate {cfg.rate_hz} Hz is too slow for its gains (p·dt = {max(gains) * dt:.2f} > 1)")

    def col(values):
        return torch.tensor(values, device=device, dtype=dtype).unsqueeze(-1)

    return {
        "acc_rp": col(acc[:2]), "acc_fb": col(acc_fb),
        "ang_p": col([P[f"ATC_ANG_{a}_P"] for a in axes]),
        "err_lim": col([math.pi, math.pi, math.pi / 4]),  # the heading error is clamped to 45°
        "kp": col([P[f"ATC_RAT_{a}_P"] for a in axes]), "ki_dt": col([P[f"ATC_RAT_{a}_I"] * dt for a in axes]),
        "imax": col([P[f"ATC_RAT_{a}_IMAX"] for a in axes]),
        "alpha_t": col([_alpha(P[f"ATC_RAT_{a}_FLTT"], dt) for a in axes]),
        "kd": col([P[f"ATC_RAT_{a}_D"] for a in axes[:2]]),
        "alpha_d": col([_alpha(P[f"ATC_RAT_{a}_FLTD"], dt) for a in axes[:2]]),
    }


def tick(cfg: AutopilotConfig, k: dict, mem: torch.Tensor, sticks: torch.Tensor, euler: torch.Tensor,
         rates: torch.Tensor, z: torch.Tensor, vz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One autopilot loop of ``1/cfg.rate_hz`` s: ``(mixer axes [6, B], new memory [N_STATE, B])``.

    Args (component-first):
        k: :func:`constants` of ``cfg``.
        mem: the memory ``[N_STATE, B]`` (:data:`STATE_NAMES`).
        sticks: ``[4, B]`` forward, lateral, throttle, yaw in [-1, 1].
        euler: ``[3, B]`` roll, pitch, yaw (rad); rates: ``[3, B]`` body p, q, r (rad/s).
        z, vz: ``[B]`` depth (m, NED down) and its rate (m/s).

    Returns mixer inputs in the order forward, lateral, yaw, throttle, roll,
    pitch (``[6, B]``, :data:`~torchsub.envs.vehicles.thrusters.ROW_AXES`, ArduSub's normalised units, ±1 full). Roll, pitch and
    yaw run as rows of one ``[3, B]`` block (a third of the operations).
    """
    P, dt = cfg.params, 1.0 / cfg.rate_hz
    d2r = math.pi / 18000.0  # centidegrees -> rad
    fwd, lat, thr_stick, yaw_stick = sticks.unbind(0)
    tgt, dtgt = mem[0:3], mem[3:6]
    tc_inv = 1.0 / max(P["ATC_INPUT_TC"], 0.01)
    acc_y = P["ATC_ACCEL_Y_MAX"] * d2r

    # ---- attitude target (input shaping): roll and pitch towards level (input_shaping_angle)
    d_rp = dtgt[0:2]
    want_rp = sqrt_controller(-tgt[0:2], tc_inv, k["acc_rp"], dt)
    step_rp = k["acc_rp"] * dt
    d_rp = torch.minimum(torch.maximum(want_rp, d_rp - step_rp), d_rp + step_rp)
    # yaw: the stick's rate, or (250 ms after it centres) hold the heading it left
    rate_cmd = pilot_yaw_rate(yaw_stick, P)
    since = torch.where(rate_cmd != 0, torch.zeros_like(mem[7]), mem[7] + dt)
    steering = since < 0.25  # the stick is off centre, or was within 250 ms: rate control, heading re-latched
    hold = torch.where(steering, euler[2], mem[6])
    slew = P["ATC_SLEW_YAW"] * d2r
    hold_rate = sqrt_controller(_wrap(hold - tgt[2]), tc_inv, acc_y, dt).clamp(-slew, slew)
    want_y = torch.where(steering, rate_cmd, hold_rate)
    ymax = P["ATC_RATE_Y_MAX"] * math.pi / 180.0
    d_y = torch.minimum(torch.maximum(want_y, dtgt[2] - acc_y * dt), dtgt[2] + acc_y * dt).clamp(-ymax, ymax)
    dtgt = torch.cat((d_rp, d_y.unsqueeze(0)), 0)
    tgt = tgt + dtgt * dt  # update_attitude_target (roll and pitch targets stay within ±π of level; yaw wrapped)
    tgt = torch.cat((tgt[0:2], _wrap(tgt[2:3])), 0)

    # ---- angle errors -> body-rate targets (attitude_controller_run_quat), plus the target's rates as feed-forward
    lim = k["err_lim"]
    err = tgt - euler
    err = torch.cat((err[0:2], _wrap(err[2:3])), 0).clamp(-lim, lim)
    fb = sqrt_controller(err, k["ang_p"], k["acc_fb"], dt)
    # the target's Euler rates as body rates at the *measured* attitude: the firmware rotates the target's angular
    # velocity into the body frame by the attitude error (``attitude_controller_run_quat``), so a yaw-rate target
    # on a pitched vehicle asks for roll rate too, and the vehicle turns about the vertical, not its tilted z axis
    sr, cr = torch.sin(euler[0]), torch.cos(euler[0])
    sp, cp = torch.sin(euler[1]), torch.cos(euler[1])
    ff = torch.stack((dtgt[0] - sp * d_y, cr * dtgt[1] + sr * cp * d_y, cp * cr * d_y - sr * dtgt[1]), 0)
    w_t = fb + ff
    # yaw feedback fades out between 30° and 60° of tilt error (the rate target becomes the measured rate)
    tilt_err = torch.sqrt(err[0] * err[0] + err[1] * err[1])
    fade = (2.0 - tilt_err / math.radians(30.0)).clamp(0.0, 1.0)
    w_y = torch.lerp(rates[2], w_t[2], fade)
    w_t = torch.cat((w_t[0:2], w_y.unsqueeze(0)), 0)

    # ---- rate PIDs (AC_PID::update_all): target filter, P, I (clamped), D on the roll/pitch error (filtered)
    rate_t = torch.lerp(mem[8:11], w_t, k["alpha_t"])
    e = rate_t - rates
    i_term = torch.minimum(torch.maximum(mem[15:18] + k["ki_dt"] * e, -k["imax"]), k["imax"])
    d = torch.lerp(mem[13:15], (e[0:2] - mem[11:13]) / dt, k["alpha_d"])
    u = k["kp"] * e + i_term
    u = torch.cat((u[0:2] + k["kd"] * d, u[2:3]), 0)

    # ---- throttle
    if cfg.mode == "stabilize":
        throttle, depth = thr_stick, mem[18:27]
    else:
        throttle, depth = _depth(P, dt, mem[18:27], thr_stick, z, vz)
    axes = torch.stack((fwd, lat, u[2], throttle, u[0], u[1]), 0)
    mem = torch.cat((tgt, dtgt, hold.unsqueeze(0), since.unsqueeze(0), rate_t, e[0:2], d, i_term, depth), 0)
    return axes, mem


def _depth(P: dict, dt: float, mem: torch.Tensor, thr_stick, z, vz) -> tuple[torch.Tensor, torch.Tensor]:
    """ALT_HOLD's depth loop (AC_PosControl, up axis), in SI units on the down axis.

    ``mem`` is the depth block ``[9, B]`` (``z_d`` .. ``vz_prev`` of :data:`STATE_NAMES`); returns the
    bidirectional throttle ``[B]`` and the new block.
    """
    zd, vd, ad, vf, ef, ai, thr_f, a_f, vz_prev = mem.unbind(0)
    up_cm, dn_cm = _pilot_speeds(P)
    accel_max = P["PILOT_ACCEL_Z"] / 100.0  # m/s²
    jerk = P["PSC_JERK_Z"]  # m/s³
    # desired velocity, down-positive, shaped (shape_vel_accel), then integrated (update_pos_vel_accel)
    v_in = -pilot_climb_rate(thr_stick, P)
    zd = zd + vd * dt + (0.5 * dt * dt) * ad
    vd = vd + ad * dt
    a_star = sqrt_controller(v_in - vd, jerk / accel_max, jerk, dt).clamp(-accel_max, accel_max)
    ad = ad + (a_star - ad).clamp(-jerk * dt, jerk * dt)
    # position P with the correction limits (AC_P_1D: error clamped, sqrt_controller with the pilot accel)
    kp = P["PSC_POSZ_P"]
    e_pos = (zd - z).clamp(-_inv_sqrt_controller(up_cm / 100.0, kp, accel_max), _inv_sqrt_controller(dn_cm / 100.0, kp, accel_max))
    zd = z + e_pos  # the target is dragged to within the limits
    v_t = sqrt_controller(e_pos, kp, accel_max, dt) + vd
    # velocity P (AC_PID_Basic, error filtered)
    vf = torch.lerp(vf, v_t - vz, _alpha(P["PSC_VELZ_FLTE"], dt))
    a_t = P["PSC_VELZ_P"] * vf + ad
    # measured vertical acceleration (down +), the IMU's low-pass
    a_f = torch.lerp(a_f, (vz - vz_prev) / dt, _alpha(P["INS_ACCEL_FILTER"], dt))
    # acceleration PID (cm/s² gains × 0.001 throttle per cm/s² = 0.1 per m/s²), integrator at least the hover throttle
    ef = torch.lerp(ef, a_t - a_f, _alpha(P["PSC_ACCZ_FLTE"], dt))
    imax = max(P["PSC_ACCZ_IMAX"] * 1e-3, P["MOT_THST_HOVER"])
    ai = (ai + (0.1 * P["PSC_ACCZ_I"] * dt) * ef).clamp(-imax, imax)
    u = (0.1 * P["PSC_ACCZ_P"]) * ef + ai + (0.1 * P["PSC_ACCZ_FF"]) * a_t  # throttle fraction, down-positive
    thr = (P["MOT_THST_HOVER"] - u).clamp(0.0, 1.0)
    thr_f = torch.lerp(thr_f, thr, _alpha(2.0, dt))  # set_throttle_out(..., POSCONTROL_THROTTLE_CUTOFF_FREQ 2 Hz)
    throttle = (2.0 * thr_f - 1.0).clamp(-1.0, 1.0)  # get_throttle_bidirectional
    return throttle, torch.stack((zd, vd, ad, vf, ef, ai, thr_f, a_f, vz), 0)
