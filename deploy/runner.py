"""Fly an exported policy on ArduSub over MAVLink (``torchsub fly``).

The runner is a MAVLink GCS (system id 255, component 191 = onboard
computer; ArduSub ignores pilot input from any other system id):

1. connects (any pymavlink URL: ``udpout:HOST:PORT``, ``udpin:0.0.0.0:14550``,
   ``tcp:HOST:5760``, ``/dev/ttyACM0``), sends its heartbeat at 1 Hz and
   waits for a submarine's heartbeat (type 12, ArduPilot); refuses others;
2. asks for ``ATTITUDE``, ``LOCAL_POSITION_NED`` and ``SERVO_OUTPUT_RAW``
   at ``telemetry_hz`` (``MAV_CMD_SET_MESSAGE_INTERVAL``), reads the GCS
   sysid, ``FRAME_CONFIG`` and the joystick gain parameters (4.7 names, or
   the 4.1-4.6 ones of :data:`torchsub.deploy.ardusub.PARAM_ALIASES`; a missing one is
   a warning that names it), sets the mode (default MANUAL: pilot axes
   straight to the mixer, what the policy was trained on) and arms on request;
3. runs the policy at its control rate, paced on the **autopilot's clock**
   (``ATTITUDE.time_boot_ms``; ``clock="vehicle"``): SITL's lockstep physics
   can run slower than real time, and the policy was trained on 0.1 s of
   vehicle time. Each cycle drains telemetry, builds the model state from the
   navigation solution
   (:meth:`torchsub.envs.vehicles.base.VehicleModel.state_from_navigation`), the
   observation with the task's own function
   (:func:`torchsub.envs.tasks.waypoint.observe`), runs the policy, and sends the pilot
   axes: ``RC_CHANNELS_OVERRIDE`` at ``1500 + 400·axis`` µs by default (full
   authority whatever ArduSub's joystick gain; :mod:`torchsub.deploy.ardusub`), or
   ``MANUAL_CONTROL`` (``pilot_input="manual_control"``, scaled by that gain);
4. advances to the next goal when the current one is reached (the task's
   success thresholds), logs every cycle to a CSV (:mod:`torchsub.deploy.flightlog`);
5. measures the gain in effect: it fits ``SERVO_OUTPUT_RAW`` against ArduSub's
   mixer (:func:`torchsub.envs.vehicles.thrusters.mix`) of the axes it sent, in MANUAL
   mode, and writes it in the summary (``gain_in_effect``).

Goals: north, east, down (m) are **offsets from the vehicle's position when
the runner starts flying**, in NED axes; yaw is the absolute heading (rad
from north). ArduSub zeroes its depth sensor at boot, so its
``LOCAL_POSITION_NED.z`` is depth below the boot depth, and a goal relative
to the start is the one frame the vehicle and every start depth agree on.
The summary gives the start (``origin_ned``) and the goals flown, absolute.

Failsafes (all tested against :class:`torchsub.deploy.loopback.LoopbackVehicle`):

* telemetry older than ``telemetry_timeout_s`` (either message) or no vehicle
  heartbeat for ``heartbeat_timeout_s`` -> the *next* cycle sends neutral
  (so within one control period of the timeout); still stale after
  ``disarm_after_s`` -> disarm command, repeated each second;
* a telemetry message with a non-finite field is dropped and counted (it
  never reaches the policy); malformed bytes are counted and skipped;
* a non-finite policy output -> neutral for that cycle; out of [-1, 1] ->
  clamped; both counted and flagged in the log;
* a policy/manifest that does not fit (task, action mode, axes, obs size),
  a vehicle that is not a submarine or takes pilot input from another GCS
  sysid, a mode or arm request the vehicle refuses -> :class:`DeployError`
  at start; no pilot command (and no disarm) is sent unless the runner arms
  the vehicle (neutral from just before the arm command) or had started flying;
* the vehicle disarming itself while flown (a failsafe of its own, its pilot; not the runner's disarm) -> the
  flight ends with a warning naming the vehicle's last message and ``"ended": "vehicle_disarmed"``; with
  ``--arm`` the runner sends neutral pilot input from just before arming until its first command, so that
  ArduSub's pilot-input failsafe (``FS_PILOT_TIMEOUT`` from boot) cannot disarm it in between;
* Ctrl-C (and :meth:`Runner.stop`) -> neutral, disarm, close.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from . import DeployError
from .ardusub import (
    GCS_SYSID, MAV_TYPE_SUBMARINE, MODES, PARAM_ALIASES, PILOT_AXES, PILOT_INPUTS, PILOT_AXIS, RUNNER_COMPID,
    encode_manual_control, encode_rc_override, joystick_gain,
)
from .export import PolicyFileError, load_policy
from .flightlog import FlightLog

__all__ = ["Runner", "RunnerConfig", "LinkOptions", "NavOptions", "CameraOptions", "DeployError", "safe_action", "read_goals"]


def _period_stats(periods: list[float], nominal: float, scale: float = 1.0) -> dict | None:
    """Median, min, max, jitter (median, p99) and the fraction within 5 % of ``nominal`` (all × ``scale``)."""
    if not periods:
        return None
    p = sorted(x * scale for x in periods)
    nom = nominal * scale
    jit = sorted(abs(x - nom) for x in p)

    def q(v, f):
        return v[min(len(v) - 1, max(0, math.ceil(f * len(v)) - 1))]

    return {"nominal": round(nom, 3), "median": round(q(p, 0.5), 3), "min": round(p[0], 3), "max": round(p[-1], 3),
            "jitter_median": round(q(jit, 0.5), 3), "jitter_p99": round(q(jit, 0.99), 3),
            "within_5pct": round(sum(j <= 0.05 * nom for j in jit) / len(jit), 4), "n": len(p)}


@dataclass
class LinkOptions:
    """The MAVLink link to the vehicle: connection, pacing, arming and the failsafes (every flight)."""

    target: str = "udpout:127.0.0.1:14550"
    """the vehicle: a pymavlink connection URL (udpout:HOST:PORT, tcp:HOST:PORT, udpin:0.0.0.0:PORT, a serial device)"""
    rate_hz: float | None = None
    """control rate; default the policy's (its training control period)"""
    mode: str | None = None
    """ArduSub mode to set; default the policy's (the flight mode it trained through: MANUAL unless its manifest names
    STABILIZE or ALT_HOLD); another mode than the policy's is refused"""
    pilot_input: str = "rc_override"
    """rc_override (RC PWM 1500+400*axis: full authority) or manual_control (scaled by ArduSub's joystick gain)"""
    clock: str = "vehicle"
    """pace the control loop on the autopilot's time_boot_ms (vehicle) or on this computer's clock (wall)"""
    arm: bool = False
    """arm the vehicle before flying (otherwise wait, up to connect_timeout_s, for its pilot to arm it)"""
    disarm_on_exit: bool = True
    """send disarm when the run ends (Ctrl-C, duration, last goal with exit_on_arrival)"""
    telemetry_hz: float = 50.0
    """rate asked for ATTITUDE, LOCAL_POSITION_NED and SERVO_OUTPUT_RAW (vehicle time)"""
    telemetry_timeout_s: float = 0.3
    """older telemetry is stale: neutral command"""
    heartbeat_timeout_s: float = 3.0
    """no vehicle heartbeat this long: neutral command"""
    disarm_after_s: float = 2.0
    """stale this long: disarm"""
    connect_timeout_s: float = 30.0
    """wait this long for the vehicle heartbeat, acks and the first telemetry"""
    duration_s: float | None = None
    """stop after this long (default: until the last goal is reached, or Ctrl-C)"""
    log: Path | None = None
    """CSV flight log (every cycle); default none"""


@dataclass
class NavOptions:
    """The position source, and this package's navigation filter when it is the source (waypoint flights)."""

    navigation: str = "autopilot"
    """position source: autopilot (its LOCAL_POSITION_NED: an EKF with a position source) or filter (this package's
    navigation filter on the autopilot's IMU, depth and attitude plus USBL fixes over UDP; deploy.onboard_nav)"""
    usbl: str = "0.0.0.0:27000"
    """navigation filter: host:port the USBL's fixes arrive on (deploy.usbl's $PTSUB sentences)"""
    depth_message: str = "SCALED_PRESSURE2"
    """navigation filter: the depth sensor's message (a BlueROV2's Bar30 is the second barometer; SITL's water
    pressure is SCALED_PRESSURE)"""
    surface_pressure_pa: float = 101325.0
    """navigation filter: absolute pressure at the surface (Pa): depth = (p - this) / (water_density g)"""
    start_depth_m: float | None = None
    """navigation filter: the vehicle's known depth at the first depth reading (m; 0 at the surface): the surface
    pressure is calibrated from it, as ArduSub zeroes its depth at boot (default: surface_pressure_pa)"""
    water_density: float = 1025.0
    """navigation filter: kg/m³ (sea water 1025, fresh 997)"""
    fix_timeout_s: float = 5.0
    """navigation filter: no fused USBL fix this long (vehicle s) -> neutral sticks"""
    accel_walk: float = 0.05
    """navigation filter: acceleration random-walk density (m/s²/√Hz) for what the IMU path misses (the sim's filter's
    value; deploy.onboard_nav)"""
    nav_hold_after_s: float = 2.0
    """navigation filter: still without a fix this long after going neutral -> ALT_HOLD (the autopilot holds depth
    and heading) until fixes are fused again, then back to the policy's mode"""


@dataclass
class CameraOptions:
    """The camera's frames and the lost-pipe stages (pipeline flights)."""

    camera: str = "0.0.0.0:27100"
    """pipeline policies: host:port the camera's frames arrive on (deploy.camera's datagrams)"""
    frame_timeout_s: float = 1.0
    """pipeline policies: no camera frame newer than this (vehicle s) -> the lost-pipe stages (deploy.pipefollow)"""
    neutral_s: float = 2.0
    """pipeline policies: after the search, sticks centred this long (s) before ALT_HOLD holds the vehicle"""


@dataclass
class RunnerConfig(CameraOptions, NavOptions, LinkOptions):
    """Options of :class:`Runner`: the link, navigation and camera groups (shared by every ``torchsub fly``), and
    the flight's own: its goals' behaviour and the reference a tracking or hydrobatics policy flies."""

    exit_on_arrival: bool = True
    """stop when the last goal is reached"""
    hold_s: float = 0.0
    """stay at each goal this long (s, on the loop's clock) before advancing"""
    goal_timeout_s: float | None = None
    """give up a goal not reached after this long (s, on the loop's clock) and go on to the next; default never"""
    fixed_legs: bool = False
    """fly each goal for exactly ``goal_timeout_s``, then the next, never judging arrival on the position source:
    the sim's episode, for a validator that scores the legs on the truth (``torchsub fly --target sitl --navigation filter``)"""
    track: str | None = None
    """tracking policies: the reference shape to fly from the start pose (default: the first it trained on;
    deploy.pathtrack)"""
    manoeuvre: str | None = None
    """hydrobatics policies: roll (barrel roll), pitch (loop) or yaw (spin), from the start pose (default: the first
    it trained on; deploy.manoeuvre)"""
    manoeuvre_rate: float | None = None
    """hydrobatics policies: the manoeuvre's peak rate (rad/s; default: the middle of its trained range)"""
    manoeuvre_direction: int = 1
    """hydrobatics policies: +1 or -1, the revolution's sign about the body axis"""

    def validate(self) -> "RunnerConfig":
        for name, lo, hi in (("telemetry_hz", 0.2, 400.0), ("telemetry_timeout_s", 0.01, 60.0),
                             ("heartbeat_timeout_s", 0.1, 60.0), ("disarm_after_s", 0.0, 600.0),
                             ("connect_timeout_s", 0.1, 3600.0), ("hold_s", 0.0, 3600.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise DeployError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and 0.5 <= self.rate_hz <= 200):
            raise DeployError(f"rate_hz must be in [0.5, 200], got {self.rate_hz!r}")
        if self.pilot_input not in PILOT_INPUTS:
            raise DeployError(f"pilot_input must be one of {PILOT_INPUTS}, got {self.pilot_input!r}")
        if self.clock not in ("vehicle", "wall"):
            raise DeployError(f"clock must be 'vehicle' or 'wall', got {self.clock!r}")
        if self.goal_timeout_s is not None and not (math.isfinite(self.goal_timeout_s) and self.goal_timeout_s > 0):
            raise DeployError(f"goal_timeout_s must be positive, got {self.goal_timeout_s!r}")
        if self.fixed_legs and self.goal_timeout_s is None:
            raise DeployError("fixed_legs flies each goal for goal_timeout_s: give goal_timeout_s")
        if self.fixed_legs and (self.track is not None or self.manoeuvre is not None or self.hold_s):
            raise DeployError("fixed_legs applies to waypoint goals without hold_s (each goal is flown for "
                              "goal_timeout_s), not to --shapes or --manoeuvres")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise DeployError(f"duration_s must be positive, got {self.duration_s!r}")
        if self.telemetry_timeout_s < 2.0 / self.telemetry_hz:
            raise DeployError(f"telemetry_timeout_s {self.telemetry_timeout_s} is shorter than two telemetry periods at "
                              f"{self.telemetry_hz} Hz: every gap would read as stale (raise it or the rate)")
        if self.navigation not in ("autopilot", "filter"):
            raise DeployError(f"navigation must be 'autopilot' or 'filter', got {self.navigation!r}")
        if self.start_depth_m is not None and not (math.isfinite(self.start_depth_m) and 0 <= self.start_depth_m <= 1e4):
            raise DeployError(f"start_depth_m must be a depth in [0, 10000] m, got {self.start_depth_m!r}")
        for name, lo, hi in (("surface_pressure_pa", 5e4, 2e5), ("water_density", 900.0, 1100.0),
                             ("fix_timeout_s", 0.5, 600.0), ("nav_hold_after_s", 0.0, 600.0), ("accel_walk", 1e-3, 10.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise DeployError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if self.depth_message not in ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"):
            raise DeployError(f"depth_message must be SCALED_PRESSURE, SCALED_PRESSURE2 or SCALED_PRESSURE3, got "
                              f"{self.depth_message!r}")
        host, _, port = self.usbl.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise DeployError(f"usbl must be HOST:PORT, got {self.usbl!r}")
        for name, lo, hi in (("frame_timeout_s", 0.05, 60.0), ("neutral_s", 0.0, 600.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise DeployError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        host, _, port = self.camera.rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise DeployError(f"camera must be HOST:PORT, got {self.camera!r}")
        if self.manoeuvre_direction not in (1, -1):
            raise DeployError(f"manoeuvre_direction must be 1 or -1, got {self.manoeuvre_direction!r}")
        if self.mode is not None and self.mode.upper() not in MODES:
            raise DeployError(f"unknown mode {self.mode!r}; ArduSub modes: {sorted(MODES)}")
        return self


def safe_action(raw: torch.Tensor) -> tuple[list[float], str]:
    """The policy output made safe to send: ``(values, flag)``.

    Non-finite anywhere -> all neutral (0), flag ``"nonfinite"``; outside
    [-1, 1] -> clamped, flag ``"clamped"``; otherwise flag ``""``.
    """
    values = [float(v) for v in raw.reshape(-1).tolist()]
    if not all(math.isfinite(v) for v in values):
        return [0.0] * len(values), "nonfinite"
    if any(abs(v) > 1.0 for v in values):
        return [min(max(v, -1.0), 1.0) for v in values], "clamped"
    return values, ""


def read_goals(path: Path) -> list[tuple[float, float, float, float]]:
    """Goals from a text file: one ``north east down yaw`` (m, m, m, rad) per line.

    Blank lines and ``#`` comments are skipped; commas count as spaces.
    """
    path = Path(path)
    if not path.is_file():
        raise DeployError(f"waypoint file {path} does not exist")
    goals = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise DeployError(f"{path}:{i}: expected 'north east down yaw' numbers, got {line!r}") from None
        if len(vals) not in (3, 4) or not all(math.isfinite(v) for v in vals):
            raise DeployError(f"{path}:{i}: expected 3 or 4 finite numbers (north east down [yaw]), got {line!r}")
        goals.append(tuple(vals + [0.0] * (4 - len(vals))))
    if not goals:
        raise DeployError(f"{path} holds no waypoints")
    return goals


class Runner:
    """Fly ``policy`` (an exported ``.pt`` or its ``.json``) through ``goals``.

    Each goal is ``(north, east, down, yaw)``: metres from the vehicle's
    position when flying starts (NED axes), absolute heading in rad (module
    docstring).

    ``run()`` blocks until done and returns a summary dict; ``stop()`` (from
    another thread) or Ctrl-C ends it safely.
    """

    def __init__(self, policy: Path | str, goals: Sequence[Sequence[float]], cfg: RunnerConfig = RunnerConfig()):
        from torchsub import envs
        from torchsub.envs.tasks.waypoint import PRESETS, observe

        self.cfg = cfg.validate()
        try:
            self.policy, self.manifest = load_policy(Path(policy))
        except PolicyFileError as exc:
            raise DeployError(str(exc)) from None
        man = self.manifest
        self.task = man.get("task")
        if self.task not in ("waypoint", "tracking", "hydrobatics", "pipeline_rov"):
            raise DeployError(f"policy was trained for task {self.task!r}; the runner flies 'waypoint', 'tracking', "
                              f"'hydrobatics' and 'pipeline_rov' policies")
        if self.cfg.track is not None and self.task != "tracking":
            raise DeployError(f"--shapes flies a tracking policy's reference path; this is a {self.task!r} policy "
                              f"(give it goals, or --trajectory to chain a path's points as goals)")
        if (self.cfg.manoeuvre is not None or self.cfg.manoeuvre_rate is not None) and self.task != "hydrobatics":
            raise DeployError(f"--manoeuvres and --rate fly a hydrobatics policy; this is a {self.task!r} policy")
        if man.get("action_mode", "pilot") != "pilot":
            raise DeployError("policy commands raw thrusters (action_mode 'thrusters'); MANUAL_CONTROL carries pilot "
                              "axes only: fly it through the SITL bridge's servo path instead")
        try:
            self.model = envs.make_model(man["model"], **man.get("model_options", {}))
        except (ValueError, TypeError, KeyError) as exc:
            raise DeployError(f"policy manifest names a model this install cannot build: {exc}") from None
        axes = man["action"]["axes"]
        if list(axes) != list(self.model.action_names):
            raise DeployError(f"manifest action axes {axes} are not model {self.model.name}'s {list(self.model.action_names)}")
        unknown = [a for a in axes if a not in PILOT_AXIS]
        if unknown:
            raise DeployError(f"action axes {unknown} have no ArduSub pilot axis")
        self.pilot_axes = [PILOT_AXIS[a] for a in axes]
        # neutral on the four basic axes plus the policy's own (roll/pitch only when it commands them)
        self.neutral = {**{a: 0.0 for a in ("forward", "lateral", "throttle", "yaw")}, **{a: 0.0 for a in self.pilot_axes}}
        # the flight mode the policy trained through (envs.vehicles.autopilot): the runner sets it, and no other
        self.mode_name = getattr(self.model, "mode", "manual").upper()
        if self.cfg.mode is not None and self.cfg.mode.upper() != self.mode_name:
            raise DeployError(f"the policy was trained through ArduSub's {self.mode_name} (its manifest); flying it in "
                              f"{self.cfg.mode.upper()} would put other controllers between it and the thrusters "
                              f"(drop --mode, or train with --mode {self.cfg.mode.lower()})")
        if {"roll", "pitch"} & set(self.pilot_axes) and self.mode_name != "MANUAL":
            raise DeployError("a policy with roll/pitch axes needs MANUAL mode (in STABILIZE those sticks are attitude targets)")
        self._observe = observe
        self.offset_frame = man.get("offset_frame", "body")
        # a tracking or hydrobatics policy flies one episode of its task (deploy.pathtrack, deploy.manoeuvre)
        self.episode = None
        if self.task == "tracking":
            from .pathtrack import PathTracker

            if goals:
                raise DeployError("a tracking policy follows its reference path (--shapes SHAPE), not goals")
            self.episode = PathTracker(self.model, man, self.cfg.track)
        elif self.task == "hydrobatics":
            from .manoeuvre import ManoeuvreFlight

            if self.cfg.navigation == "filter":
                raise DeployError("a hydrobatics policy cannot fly on the navigation filter: it takes roll, pitch and "
                                  "heading from ATTITUDE's Euler angles and holds the vehicle near level (use "
                                  "--navigation autopilot)")

            if goals:
                raise DeployError("a hydrobatics policy flies a manoeuvre where it starts (--manoeuvres NAME), not goals")
            self.episode = ManoeuvreFlight(self.model, man, self.cfg.manoeuvre, self.cfg.manoeuvre_rate,
                                           self.cfg.manoeuvre_direction)
        elif self.task == "pipeline_rov":
            from .pipefollow import PipelineFlight

            if goals:
                raise DeployError("a pipeline policy follows the pipe its camera sees (--camera HOST:PORT), not goals")
            self.episode = PipelineFlight(self.model, man, self.cfg.camera, self.cfg.frame_timeout_s, self.cfg.neutral_s)
            self.episode.open()  # the camera's port now: one in use is refused before anything is armed
        if self.episode is not None:
            goals = []
        else:
            probe = self.model.initial_state(torch.zeros(1, 3), torch.zeros(1))
            n_obs = observe(self.model, probe, torch.zeros(1, 4), self.offset_frame)[0].shape[-1]
            if n_obs != man["observation"]["size"]:
                raise DeployError(f"policy expects {man['observation']['size']} observations, the task gives {n_obs} "
                                  f"for {self.model.name}")
            if not goals:
                raise DeployError("no goals: pass one of --goal N E D YAW, --waypoints FILE or --trajectory SHAPE "
                                  "(a waypoint policy)")
        self.goal_offsets = [tuple(float(v) for v in g) for g in goals]
        for g in self.goal_offsets:
            if len(g) != 4 or not all(math.isfinite(v) for v in g):
                raise DeployError(f"a goal is 4 finite numbers (north, east, down m from the start; yaw rad), got {g}")
        self.goals_ned = list(self.goal_offsets)  # absolute once the start is known (_fly)
        self.rate_hz = self.cfg.rate_hz or float(man["control_rate_hz"])
        self.success_distance = float(man["success_distance_m"])
        self.success_heading = float(man["success_heading_rad"]) if self.episode is None else math.inf
        preset = PRESETS.get(man.get("preset", ""))
        self.max_goal_step = preset.max_goal_distance if preset else math.inf
        self._stop = threading.Event()
        self.warnings: list[str] = []
        self.reached: list[dict] = []
        self.mav = None

    # ------------------------------------------------------------ helpers
    def stop(self) -> None:
        """Ask the loop to end (safe shutdown follows)."""
        self._stop.set()

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        if self.log is not None:
            self.log.event(time.monotonic() - self.t0, "warning", text)

    # ------------------------------------------------------------ MAVLink
    def _connect(self):
        from pymavlink import mavutil

        try:
            self.mav = mavutil.mavlink_connection(self.cfg.target, source_system=GCS_SYSID, source_component=RUNNER_COMPID,
                                                  dialect="ardupilotmega", autoreconnect=True)
        except Exception as exc:  # pymavlink raises many kinds for a bad URL or device
            raise DeployError(f"cannot open MAVLink connection {self.cfg.target!r}: {exc}") from None
        self.mav.robust_parsing = True
        if hasattr(self.mav, "mav"):
            self.mav.mav.robust_parsing = True

    def _send_heartbeat(self) -> None:
        from pymavlink import mavutil

        self.mav.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._last_hb_sent = time.monotonic()

    def _recv_all(self) -> None:
        """Drain every pending message into the telemetry state (and the USBL's fixes into the filter)."""
        for _ in range(1000):
            try:
                msg = self.mav.recv_match(blocking=False)
            except Exception:  # corrupt input pymavlink could not resynchronise on
                self.counts["bad_data"] += 1
                continue
            if msg is None:
                break
            self._on_message(msg)
        if self.nav is not None:
            self._update_nav()

    def _update_nav(self) -> None:
        """Fuse the USBL fixes that arrived; publish the filter's position while it has fresh fixes."""
        t_now = self.tel.get("t_vehicle_ms")
        for t_meas, fix, sigma in self.usbl.poll():
            if t_now is None:
                self.nav.counts["usbl_early"] += 1
                continue
            self.nav.on_usbl(t_now / 1e3, t_meas, fix, sigma)
        self.counts["usbl_bad"] = self.usbl.bad
        if t_now is not None and self.nav.status(t_now / 1e3) == "ok":
            est = self.nav.estimate()
            self.tel["position"], self.tel["velocity"] = est["position_ned"], est["velocity_ned"]
            self.tel["t_position"], self.tel["nav_sigma_m"] = time.monotonic(), est["sigma_horizontal_m"]

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            # SITL prints its boot banner as text on the MAVLink port before the first frame: not a bad link
            self.counts["bad_data" if self._heard_mavlink else "text_before_mavlink"] += 1
            return
        self._heard_mavlink = True
        src = msg.get_srcSystem()
        now = time.monotonic()
        if kind == "HEARTBEAT":
            if msg.type == 6 and (src, msg.get_srcComponent()) != (GCS_SYSID, RUNNER_COMPID):  # MAV_TYPE_GCS
                key = f"another GCS on the link (sysid {src}, component {msg.get_srcComponent()})"
                if key not in self.warnings:
                    self._warn(key)
                return
            if self.target is None:
                if msg.type == MAV_TYPE_SUBMARINE and msg.autopilot == 3:
                    self.target = (src, msg.get_srcComponent())
                else:  # cameras, gimbals, other vehicles: remembered for the error message, never flown
                    self.non_sub.add(f"type {int(msg.type)} autopilot {int(msg.autopilot)} (sysid {src})")
                    return
            if src != self.target[0] or msg.type != MAV_TYPE_SUBMARINE:
                return
            self.tel["t_heartbeat"] = now
            self.tel["armed"] = bool(msg.base_mode & 128)
            self.tel["mode"] = int(msg.custom_mode)
            return
        if self.target is None or (src, msg.get_srcComponent()) != self.target:
            return  # another component of the vehicle (a camera, a gimbal) has its own clock and data
        if kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
            fields = ((msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed) if kind == "ATTITUDE"
                      else (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
            if not all(math.isfinite(v) for v in fields):
                self.counts["nonfinite_telemetry"] += 1
                return
            if kind == "ATTITUDE":
                self.tel["euler"], self.tel["rates"], self.tel["t_attitude"] = list(fields[:3]), list(fields[3:]), now
                self.tel["t_vehicle_ms"] = int(msg.time_boot_ms)
                if self.nav is not None:
                    self.nav.on_attitude(msg.time_boot_ms / 1e3, *fields[:3])
            elif self.nav is None:
                self.tel["position"], self.tel["velocity"], self.tel["t_position"] = list(fields[:3]), list(fields[3:]), now
            else:  # the autopilot's own estimate, kept beside the filter's for comparison
                self.tel["autopilot_position"] = list(fields[:3])
        elif kind == "SCALED_IMU" and self.nav is not None:
            g = 9.80665e-3  # mG -> m/s²
            self.nav.on_imu(msg.time_boot_ms / 1e3, [msg.xacc * g, msg.yacc * g, msg.zacc * g],
                            [msg.xgyro * 1e-3, msg.ygyro * 1e-3, msg.zgyro * 1e-3])
        elif kind == self.cfg.depth_message and self.nav is not None:
            rho_g = self.cfg.water_density * 9.80665
            if not math.isfinite(msg.press_abs):
                self.counts["nonfinite_telemetry"] += 1
                return
            if self._surface_pa is None:  # calibrated at the first reading from the known start depth, or given
                self._surface_pa = (self.cfg.surface_pressure_pa if self.cfg.start_depth_m is None
                                    else msg.press_abs * 100.0 - rho_g * self.cfg.start_depth_m)
            self.nav.on_depth(msg.time_boot_ms / 1e3, (msg.press_abs * 100.0 - self._surface_pa) / rho_g)
        elif kind == "SERVO_OUTPUT_RAW":
            # time_usec is uint32 (wraps every 71.6 min): unwrap it next to the latest ATTITUDE.time_boot_ms
            t_ms = msg.time_usec / 1e3
            ref = self.tel.get("t_vehicle_ms")
            if ref is not None:
                t_ms += round((ref - t_ms) / 4294967.296) * 4294967.296
            self._servo_samples.append((t_ms, [getattr(msg, f"servo{i}_raw") for i in range(1, 9)]))
            del self._servo_samples[:-5000]  # the fit uses the latest 100 s at 50 Hz: bounded memory
        elif kind == "STATUSTEXT":
            self.vehicle_text.append((self.tel.get("t_vehicle_ms"), str(msg.text)))
            del self.vehicle_text[:-200]
        elif kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)
        elif kind == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            if math.isfinite(msg.param_value):
                self.params[name.rstrip("\x00")] = float(msg.param_value)
            else:
                self.counts["nonfinite_telemetry"] += 1

    def _wait(self, what: str, cond, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or self.cfg.connect_timeout_s)
        while not cond():
            if time.monotonic() > deadline:
                raise DeployError(f"timed out after {timeout or self.cfg.connect_timeout_s:.1f} s waiting for {what}")
            self._keep_link()

    def _pause(self, seconds: float) -> None:
        """Wait ``seconds`` with the link kept alive (heartbeat, telemetry)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._keep_link()

    def _keep_link(self) -> None:
        if self._stop.is_set():
            raise KeyboardInterrupt
        if time.monotonic() - self._last_hb_sent >= 1.0:
            self._send_heartbeat()
        if self._neutral_until_flying and time.monotonic() - self._last_neutral_sent >= 0.1:
            self._last_neutral_sent = time.monotonic()
            self._send_pilot(dict(self.neutral))
        self._recv_all()
        time.sleep(0.005)

    def _command(self, command: int, *params: float, what: str) -> None:
        self.acks.pop(command, None)
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.mav.command_long_send(self.target[0], self.target[1], command, 0, *p)
        self._wait(f"COMMAND_ACK of {what}", lambda: command in self.acks, timeout=min(5.0, self.cfg.connect_timeout_s))
        if self.acks[command] != 0:  # MAV_RESULT_ACCEPTED
            raise DeployError(f"vehicle refused {what} (MAV_RESULT {self.acks[command]})")

    def _param(self, name: str) -> float | None:
        """A parameter by its ArduPilot 4.7 name, or its 4.1-4.6 name (:data:`PARAM_ALIASES`)."""
        return self.params.get(name, self.params.get(PARAM_ALIASES.get(name, "")))

    def _read_params(self, names: list[str], timeout: float = 2.0) -> None:
        """Ask for each parameter (and its old name); wait up to ``timeout`` s for the answers (silence = missing)."""
        ask = names + [PARAM_ALIASES[n] for n in names if n in PARAM_ALIASES]
        for name in ask:
            self.mav.mav.param_request_read_send(self.target[0], self.target[1], name.encode(), -1)
        try:
            self._wait("parameters", lambda: all(self._param(n) is not None for n in names),
                       timeout=min(timeout, self.cfg.connect_timeout_s))
        except DeployError:
            pass  # ArduPilot stays silent for a parameter it does not have: the caller names what is missing

    def _send_pilot(self, axes: dict) -> dict:
        """Send pilot axes the configured way; returns the ``MANUAL_CONTROL``-equivalent fields (for the log)."""
        fields = encode_manual_control(axes)
        self._commanded = True
        if self.cfg.pilot_input == "rc_override":
            self.mav.mav.rc_channels_override_send(self.target[0], self.target[1], *encode_rc_override(axes))
        else:
            self.mav.mav.manual_control_send(self.target[0], fields["x"], fields["y"], fields["z"], fields["r"], 0, 0,
                                             fields["enabled_extensions"], fields["s"], fields["t"])
        self._sent.append((self.tel.get("t_vehicle_ms", -math.inf), {a: float(axes.get(a, 0.0)) for a in PILOT_AXES},
                           self.tel.get("mode")))
        del self._sent[:-2000]
        return fields

    def _disarm(self) -> None:
        from pymavlink import mavutil

        self.mav.mav.command_long_send(self.target[0], self.target[1], mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                       0, 0, 0, 0, 0, 0, 0, 0)

    def _set_mode(self, name: str, why: str) -> bool:
        """Switch ArduSub to mode ``name`` mid-flight (``why`` logged); False, with a warning, if it refuses."""
        from pymavlink import mavutil

        L = mavutil.mavlink
        try:
            self._command(L.MAV_CMD_DO_SET_MODE, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODES[name], what=f"mode {name}")
        except DeployError as exc:
            text = f"{why}: {exc}"
            if text not in self.warnings:  # retried once a second: one warning
                self._warn(text)
            return False
        if self.log is not None:
            self.log.event(time.monotonic() - self.t0, "mode", f"{name}: {why}")
        self.mode_changes.append({"t_vehicle_s": self.tel.get("t_vehicle_ms", 0) / 1e3, "mode": name, "why": why})
        return True

    # ------------------------------------------------------------ set-up
    def _setup(self) -> None:
        from pymavlink import mavutil

        L = mavutil.mavlink
        try:
            self._wait("a vehicle heartbeat", lambda: self.target is not None)
        except DeployError:
            if self.non_sub:
                raise DeployError(f"no ArduSub heartbeat (type 12, autopilot 3) at {self.cfg.target}; heard only "
                                  f"{', '.join(sorted(self.non_sub))}: not a submarine") from None
            raise
        # on the vehicle clock a cycle starts at an ATTITUDE report: ask for a whole multiple of the control rate
        self.telemetry_hz = self.rate_hz * max(1, math.ceil(self.cfg.telemetry_hz / self.rate_hz - 1e-9))
        interval = int(round(1e6 / self.telemetry_hz))
        streams = [(L.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE", interval), (L.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "SERVO_OUTPUT_RAW", interval),
                   (L.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED", interval)]
        if self.nav is not None:  # the filter's inputs: the IMU at the filter's rate, the depth sensor at 10 Hz
            streams += [(L.MAVLINK_MSG_ID_SCALED_IMU, "SCALED_IMU", int(round(1e6 / self.nav.spec.imu_hz))),
                        (getattr(L, f"MAVLINK_MSG_ID_{self.cfg.depth_message}"), self.cfg.depth_message, 100_000)]
        for msg_id, name, every_us in streams:
            try:
                self._command(L.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, every_us, what=f"{name} at {1e6 / every_us:g} Hz")
            except DeployError as exc:
                # ArduSub's default POSITION stream is 3 Hz: allow three of its periods before calling it stale
                self.telemetry_timeout_s = max(self.telemetry_timeout_s, 1.0)
                self._warn(f"{exc}; flying on the default stream rate, telemetry timeout raised to {self.telemetry_timeout_s} s")
        wanted = ["MAV_GCS_SYSID", "FRAME_CONFIG", "JS_GAIN_DEFAULT", "JS_GAIN_MIN", "JS_GAIN_MAX", "JS_THR_GAIN",
                  "MOT_SPOOL_TIME"]
        self._read_params(wanted)
        missing = [n for n in wanted if self._param(n) is None]
        if missing:
            self._warn("vehicle did not report " + ", ".join(f"{n} (or {PARAM_ALIASES[n]})" if n in PARAM_ALIASES else n
                                                             for n in missing))
        self.frame_config = self._param("FRAME_CONFIG")
        want = {"vectored": 1, "vectored_6dof": 2}.get(self.manifest.get("model_options", {}).get("frame", ""))
        if want is not None and self.frame_config is not None and int(self.frame_config) != want:
            raise DeployError(f"the vehicle's FRAME_CONFIG is {int(self.frame_config)}, the policy was trained on frame "
                              f"{self.manifest['model_options']['frame']!r} (FRAME_CONFIG {want}): its axes would drive "
                              "other motors")
        js = joystick_gain(self.params)
        self.expected_gain = 1.0 if self.cfg.pilot_input == "rc_override" else js
        if self.cfg.pilot_input == "manual_control" and js is not None and js < 0.999:
            self._warn(f"MANUAL_CONTROL with ArduSub's joystick gain {js:g} (JS_GAIN_DEFAULT at boot, unless the gain "
                       f"buttons changed it): a full policy command gives {js:.0%} of the thrust it was trained with; "
                       "use --pilot-input rc_override for full authority")
        gcs = self._param("MAV_GCS_SYSID")
        if gcs is not None and int(gcs) != GCS_SYSID:
            raise DeployError(f"the vehicle takes pilot input only from GCS sysid {int(gcs)}, the runner is {GCS_SYSID}: "
                              f"set MAV_GCS_SYSID (SYSID_MYGCS before 4.7) to {GCS_SYSID}")
        if self.nav is None:
            self._wait("ATTITUDE and LOCAL_POSITION_NED telemetry (LOCAL_POSITION_NED needs the vehicle's position "
                       "estimate: an EKF origin and a position source such as USBL/UGPS)",
                       lambda: "t_position" in self.tel and "t_attitude" in self.tel)
        else:
            self._wait(f"ATTITUDE, SCALED_IMU and a first USBL fix on {self.cfg.usbl} (the navigation filter starts "
                       f"at it)", lambda: "t_position" in self.tel and "t_attitude" in self.tel)
        # the mode after the position estimate: ArduSub refuses ALT_HOLD (MAV_RESULT_FAILED) until its EKF has a
        # height (measured on SITL: refused a few seconds after boot); one retry per second until connect_timeout_s
        mode = MODES[self.mode_name]
        deadline = time.monotonic() + self.cfg.connect_timeout_s
        while True:
            try:
                self._command(L.MAV_CMD_DO_SET_MODE, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, what=f"mode {self.mode_name}")
                break
            except DeployError:
                if time.monotonic() > deadline:
                    raise
                self._pause(1.0)
        self._wait(f"heartbeat in mode {self.mode_name}", lambda: self.tel.get("mode") == mode, timeout=5.0)
        if self.cfg.arm:
            # neutral pilot input from now until the loop's first command: ArduSub's pilot-input failsafe counts
            # FS_PILOT_TIMEOUT (3 s) from boot or the last input, and on a vehicle that booted about that long ago
            # it fired just after our arming and disarmed it (one of 20 flights of the square in
            # docs/results/deployment.md, "Deployment of the main job's policy")
            self._neutral_until_flying = True
            self._keep_link()
            self._command(L.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
            self._wait("an armed heartbeat", lambda: self.tel.get("armed") is True, timeout=5.0)
            self._armed_by_us = True
            # ArduSub holds the motors at 1500 µs while they spool up (MOT_SPOOL_TIME, 0.5 s; measured on SITL):
            # the policy's first commands would be lost, so wait that long on the autopilot's clock
            spool = self._param("MOT_SPOOL_TIME")
            spool = 0.5 if spool is None or not (0.0 <= spool <= 5.0) else spool
            t_arm = self.tel.get("t_vehicle_ms", 0)
            self._wait("the motors to spool up", lambda: self.tel.get("t_vehicle_ms", 0) >= t_arm + 1e3 * spool + 100,
                       timeout=max(5.0, 10 * spool))
        elif not self.tel.get("armed"):
            self._wait("the vehicle to be armed (by its pilot; or pass --arm)", lambda: self.tel.get("armed") is True)

    # ------------------------------------------------------------ loop
    def _state(self) -> torch.Tensor:
        t = self.tel
        f = [torch.tensor([v], dtype=torch.float32) for v in (t["position"], t["velocity"], t["euler"], t["rates"])]
        return self.model.state_from_navigation(*f)

    def run(self) -> dict:
        """Connect, set up, fly, shut down safely; return the summary."""
        self.t0 = time.monotonic()
        self.target = None
        self.non_sub: set[str] = set()
        self.tel: dict = {}
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}
        self.counts = {"bad_data": 0, "text_before_mavlink": 0, "nonfinite_telemetry": 0, "nonfinite_action": 0,
                       "clamped_action": 0, "stale_cycles": 0, "overruns": 0, "disarm_sent": 0}
        self._heard_mavlink = False
        self._servo_samples: list = []  # (vehicle ms, [8 PWM])
        self._sent: list = []  # (vehicle ms when sent, pilot axes)
        self.vehicle_text: list = []  # (vehicle ms, STATUSTEXT)
        self.frame_config = None
        self.expected_gain = None
        self._armed_by_us = False
        self._neutral_until_flying, self._last_neutral_sent = False, -math.inf
        self._last_hb_sent = -math.inf
        summary: dict = {"target": self.cfg.target, "policy_model": self.model.name, "rate_hz": self.rate_hz,
                         "pilot_input": self.cfg.pilot_input, "clock": self.cfg.clock}
        self._commanded = False
        self.telemetry_timeout_s = self.cfg.telemetry_timeout_s
        self.log = None
        self.nav = self.usbl = None
        self.mode_changes: list[dict] = []
        self._surface_pa = None
        self.nav_trace: list = []  # filter navigation, per flying cycle: (vehicle ms, estimate NED, σ m, autopilot NED)
        if self.cfg.navigation == "filter":
            from .onboard_nav import OnboardNavigation
            from .usbl import UsblReceiver

            host, _, port = self.cfg.usbl.rpartition(":")
            try:
                self.usbl = UsblReceiver(host, int(port))
            except OSError as exc:
                raise DeployError(str(exc)) from None
            self.nav = OnboardNavigation(fix_timeout_s=self.cfg.fix_timeout_s, accel_walk=self.cfg.accel_walk)
            self.counts.update(usbl_bad=0, nav_stale_cycles=0, nav_holds=0)
        try:
            self._connect()
        except DeployError:
            if self.usbl is not None:
                self.usbl.close()
            raise
        interrupted = False
        try:
            if self.cfg.log:
                try:
                    self.log = FlightLog(self.cfg.log, self.manifest, self.goals_ned)
                except OSError as exc:
                    raise DeployError(f"cannot write the flight log {self.cfg.log}: {exc}") from None
            self._setup()
            summary.update(self._fly())
        except KeyboardInterrupt:
            interrupted = True
        finally:
            try:
                if self.target is not None and (self._commanded or self._armed_by_us):
                    self._shutdown()  # a refusal at start sends nothing
            except KeyboardInterrupt:
                interrupted = True
            finally:
                if self.log is not None:
                    self.log.close()
                if self.usbl is not None:
                    self.usbl.close()
                if self.episode is not None and hasattr(self.episode, "close"):
                    self.episode.close()
                self.mav.close()
        summary.update(counts=self.counts, warnings=self.warnings, interrupted=interrupted, armed_at_end=self.tel.get("armed"),
                       gain_in_effect=self.gain_in_effect(), expected_gain=self.expected_gain,
                       telemetry_hz=getattr(self, "telemetry_hz", None),
                       vehicle_text=[t for _, t in self.vehicle_text][-20:], wall_time_s=round(time.monotonic() - self.t0, 3))
        return summary

    def _fly(self) -> dict:
        from torchsub.envs.gnc import ssa

        period = 1.0 / self.rate_hz
        goal_i, arrived_at = 0, None
        reached = self.reached = []  # live: other threads may watch it
        stale_since = None
        last_disarm = -math.inf
        starts, compute, vehicle_starts = [], [], []
        start = time.monotonic()
        next_t = start
        pos0 = list(self.tel["position"])
        self.origin_ned = pos0
        self.goals_ned = [(pos0[0] + g[0], pos0[1] + g[1], pos0[2] + g[2], g[3]) for g in self.goal_offsets]
        self.goals = [self.model.pose_from_ned(torch.tensor([g[:3]]), torch.tensor([g[3]])) for g in self.goals_ned]
        if self.log is not None:
            self.log.event(time.monotonic() - self.t0, "origin", " ".join(f"{v:.4f}" for v in pos0))
        if self.episode is not None:
            self.episode.anchor(pos0, self.tel["euler"][2])
            if self.episode.warning:
                self._warn(self.episode.warning)
            if self.log is not None:
                self.log.event(time.monotonic() - self.t0, "anchor", f"{self.episode.kind} from "
                               f"{' '.join(f'{v:.4f}' for v in pos0)}, heading {self.episode.anchor_yaw:.4f} rad")
        for i, g in enumerate(self.goal_offsets):
            step = math.dist(g[:3], (0.0, 0.0, 0.0) if i == 0 else self.goal_offsets[i - 1][:3])
            if step > self.max_goal_step + 1e-9:
                self._warn(f"goal {i} is {step:.2f} m from the previous point; policy trained on goals within "
                           f"{self.max_goal_step:g} m ({self.manifest.get('preset')}): chain closer waypoints")
        self._neutral_until_flying = False  # the loop sends every cycle from here
        summary_end = None
        was_armed = bool(self.tel.get("armed"))  # flying an armed vehicle: one that disarms itself ends the flight
        cycle, done = 0, False
        next_tv = None  # vehicle-clock deadline (ms)
        legs = self.legs = []  # per goal: start and end on the loop's clock (s), reached or not
        finished = False  # the last goal reached, the runner holding it
        self.trace = []  # per flying cycle: (vehicle ms, goal, NED position, Euler) as received
        leg_start = None
        tilt_max = [0.0, 0.0]
        nav_stale_since, holding, last_mode_try = None, False, -math.inf
        camera_hold = False  # the pipeline's hold: the runner switched to ALT_HOLD and has not switched back
        while not self._stop.is_set():
            self._recv_all()
            now = time.monotonic()
            if self.cfg.duration_s is not None and now - start >= self.cfg.duration_s:
                break
            t = self.tel
            if was_armed and t.get("armed") is False and not self.counts["disarm_sent"]:
                # disarmed by the vehicle (a failsafe, its pilot): commanding on would fly nothing (the square
                # of docs/results/deployment.md, "Deployment of the main job's policy")
                said = [txt for _, txt in self.vehicle_text[-3:]]
                self._warn(f"the vehicle disarmed itself during the flight{f' ({said[-1]!r})' if said else ''}: "
                           f"flight ended")
                summary_end = "vehicle_disarmed"
                break
            # the filter's position going stale is acoustic silence (neutral, then a hold), not a lost link
            stale = ((self.nav is None and now - t["t_position"] > self.telemetry_timeout_s)
                     or now - t["t_attitude"] > self.telemetry_timeout_s
                     or now - t.get("t_heartbeat", -math.inf) > self.cfg.heartbeat_timeout_s)
            nav_stale = self.nav is not None and self.nav.status(t["t_vehicle_ms"] / 1e3) != "ok"
            if self.cfg.clock == "vehicle" and not stale:
                tv = t["t_vehicle_ms"]
                if next_tv is None or tv < next_tv - 10 * period * 1e3:  # first cycle, or the autopilot rebooted
                    if next_tv is not None:
                        leg_start, arrived_at = None, None  # timers of the old clock mean nothing now
                        self._warn("the autopilot's clock went back (a reboot?): goal timers restarted")
                    next_tv = tv
                # not yet time on the autopilot's clock (half a telemetry period early counts as on time: a
                # report a millisecond before the deadline would otherwise make that cycle a whole report late)
                if tv < next_tv - 0.5e3 / self.telemetry_hz:
                    if now - self._last_hb_sent >= 1.0:
                        self._send_heartbeat()
                    time.sleep(0.001)
                    continue
                if tv - next_tv >= period * 1e3:  # a whole period late (telemetry gap): do not catch up in a burst
                    self.counts["overruns"] += 1
                    next_tv = tv
                next_tv += period * 1e3
                vehicle_starts.append(tv)
            elif now < next_t:  # wall clock (or stale telemetry: keep sending neutral on this computer's clock)
                time.sleep(min(0.001, next_t - now))
                continue
            starts.append(now)
            c0 = time.perf_counter()
            # hold and goal timeout run on the loop's clock, and only on cycles with fresh telemetry
            clock_s = t["t_vehicle_ms"] / 1e3 if self.cfg.clock == "vehicle" else now
            if leg_start is None and not stale:
                leg_start = clock_s
            obs = action = None
            flag = ""
            if stale:
                self.counts["stale_cycles"] += 1
                stale_since = now if stale_since is None else stale_since
                axes, flag = dict(self.neutral), "stale"
                if now - stale_since >= self.cfg.disarm_after_s and now - last_disarm >= 1.0:
                    self._disarm()
                    self.counts["disarm_sent"] += 1
                    last_disarm = now
                    flag = "stale_disarm"
            elif nav_stale or holding:
                # no USBL fix fused for fix_timeout_s: neutral; after nav_hold_after_s, ALT_HOLD (the autopilot
                # holds depth and heading); fixes again: neutral until the policy's own mode is back (a refused
                # switch is retried once a second, never flown through)
                stale_since = None
                axes, flag = dict(self.neutral), "nav_stale"
                want = None
                if nav_stale:
                    self.counts["nav_stale_cycles"] += 1
                    nav_stale_since = clock_s if nav_stale_since is None else nav_stale_since
                    if not holding and clock_s - nav_stale_since >= self.cfg.nav_hold_after_s:
                        want = "ALT_HOLD"
                else:
                    want = self.mode_name
                if want is not None and clock_s - last_mode_try >= 1.0:
                    last_mode_try = clock_s
                    # the hold or the way back, told apart by the navigation, not by the mode: a policy trained
                    # through ALT_HOLD goes back to the hold's own mode
                    back = not nav_stale
                    why = "navigation back: flying the policy again" if back else "navigation lost: holding depth and heading"
                    if self._set_mode(want, why):
                        holding = not back
                        self.counts["nav_holds"] += int(holding)
                if holding:
                    flag = "nav_hold"
                if not nav_stale and not holding:
                    nav_stale_since = None
                if self.episode is not None and nav_stale:  # a path or manoeuvre does not wait for its navigation
                    self.episode.end, done = "nav_lost", True
            else:
                stale_since = None
                tilt_max = [max(tilt_max[0], abs(t["euler"][0])), max(tilt_max[1], abs(t["euler"][1]))]
                self.trace.append((t["t_vehicle_ms"], goal_i, list(t["position"]), list(t["euler"])))
                if self.nav is not None:
                    self.nav_trace.append((t["t_vehicle_ms"], list(t["position"]), t.get("nav_sigma_m"),
                                           t.get("autopilot_position")))
                if self.episode is not None:
                    state = self.episode.state(t["position"], t["velocity"], t["euler"], t["rates"])
                    # the camera loop ages its frames on the autopilot's clock, whatever clock paces the loop
                    obs = (self.episode.step(state, t["t_vehicle_ms"] / 1e3) if self.episode.kind == "pipeline"
                           else self.episode.step(state))
                else:
                    state = self._state()
                    goal = self.goals[goal_i]
                    obs, heading_err = self._observe(self.model, state, goal, self.offset_frame)
                with torch.no_grad():
                    raw = self.policy(obs)
                action, flag = safe_action(raw)
                if flag == "nonfinite":
                    self.counts["nonfinite_action"] += 1
                elif flag == "clamped":
                    self.counts["clamped_action"] += 1
                axes = dict(self.neutral)
                axes.update(zip(self.pilot_axes, action))
                if self.episode is not None and self.episode.kind == "pipeline":
                    # the lost-pipe stages fly instead of the policy (deploy.pipefollow): search, neutral, ALT_HOLD.
                    # The runner switches the mode only into its own hold and back out of it: a mode set by anyone
                    # else (a pilot, a failsafe) is never undone here
                    over, want = self.episode.override()
                    if over is not None:
                        axes = dict(self.neutral)
                        axes.update(over)
                        flag = self.episode.stage
                    if want == "ALT_HOLD" and not camera_hold:
                        if clock_s - last_mode_try >= 1.0:  # a refused switch is retried once a second
                            last_mode_try = clock_s
                            if self._set_mode("ALT_HOLD", "pipe not seen: holding depth and heading"):
                                camera_hold = True
                                self.counts["camera_holds"] = self.counts.get("camera_holds", 0) + 1
                    elif want is None and camera_hold:
                        # the pipe seen again: centred sticks until the vehicle is back in the policy's mode
                        axes, flag = dict(self.neutral), "camera_hold_exit"
                        if t.get("mode") == MODES[self.mode_name] and self.mode_changes \
                                and self.mode_changes[-1]["mode"] == self.mode_name:
                            camera_hold = False
                        elif clock_s - last_mode_try >= 1.0:
                            last_mode_try = clock_s
                            self._set_mode(self.mode_name, "pipe seen again: flying the policy")
                if self.episode is not None:  # the episode's end (success or failure): neutral and stop
                    d = timed_out = None
                    if self.episode.end is not None:
                        axes, flag, done = dict(self.neutral), self.episode.end, True
                        if self.log is not None:
                            self.log.event(now - self.t0, f"{self.episode.kind}_end", self.episode.end)
                else:
                    d = float((goal[0, :3] - self.model.position(state)[0]).norm())
                    timed_out = (not finished and self.cfg.goal_timeout_s is not None
                                 and clock_s - leg_start >= self.cfg.goal_timeout_s)
                if d is None:
                    pass
                elif finished or self.cfg.fixed_legs:  # the last goal reached (exit_on_arrival off): hold it;
                    pass                                   # fixed legs: every goal flown until its time is up
                elif d < self.success_distance and abs(float(ssa(heading_err))) < self.success_heading:
                    arrived_at = clock_s if arrived_at is None else arrived_at
                    if clock_s - arrived_at >= self.cfg.hold_s:
                        reached.append({"goal": goal_i, "t_s": round(now - start, 3),
                                        "t_vehicle_s": round((t["t_vehicle_ms"] - vehicle_starts[0]) / 1e3, 3)
                                        if vehicle_starts else None})
                        legs.append({"goal": goal_i, "start_s": leg_start, "arrived_s": arrived_at, "reached": True})
                        if self.log is not None:
                            self.log.event(now - self.t0, "goal_reached", str(goal_i))
                        arrived_at, timed_out = None, False
                        if goal_i + 1 < len(self.goals):
                            goal_i, leg_start = goal_i + 1, clock_s
                        elif self.cfg.exit_on_arrival:
                            axes, flag, done = dict(self.neutral), "arrived", True
                        else:
                            finished = True
                else:
                    arrived_at = None
                if timed_out:
                    legs.append({"goal": goal_i, "start_s": leg_start, "arrived_s": None, "reached": False})
                    if not self.cfg.fixed_legs:
                        self._warn(f"goal {goal_i} not reached within {self.cfg.goal_timeout_s:g} s: going on")
                    arrived_at = None
                    if goal_i + 1 < len(self.goals):
                        goal_i, leg_start = goal_i + 1, clock_s
                    else:
                        axes, flag, done = dict(self.neutral), "timeout", True
            fields = self._send_pilot(axes)
            if now - self._last_hb_sent >= 1.0:
                self._send_heartbeat()
            compute.append(time.perf_counter() - c0)
            if self.log is not None:
                self.log.cycle(now - self.t0, cycle, t, goal_i, obs, action, fields, flag, compute[-1])
            cycle += 1
            if done:
                break
            next_t = max(next_t + period, time.monotonic() - period)  # wall schedule: no burst after a stall
        out = {"cycles": cycle, "goals": len(self.goals), "goals_reached": reached, "origin_ned": pos0,
               "goals_ned": [list(g) for g in self.goals_ned], "final_position_ned": self.tel.get("position"),
               "max_roll_deg": round(math.degrees(tilt_max[0]), 2), "max_pitch_deg": round(math.degrees(tilt_max[1]), 2),
               "ended": summary_end}
        if self.episode is not None:
            out[self.episode.kind] = self.episode.summary()
        if self.nav is not None:
            ekf = self.nav.ekf
            out["navigation"] = {"source": "filter", "usbl": self.cfg.usbl, "inputs": dict(self.nav.counts),
                                 "usbl_received": self.usbl.received, "usbl_bad": self.usbl.bad,
                                 "usbl_last_error": self.usbl.last_error,
                                 "usbl_rejected": ekf.rejected["usbl"] if ekf else None,
                                 "resets": ekf.resets if ekf else None, "mode_changes": self.mode_changes}
        out["period_ms"] = _period_stats([b - a for a, b in zip(starts, starts[1:])], period, scale=1e3)
        out["vehicle_period_ms"] = _period_stats([b - a for a, b in zip(vehicle_starts, vehicle_starts[1:])], period * 1e3)
        if compute:
            cs = sorted(compute)
            out["cycle_compute_ms"] = {"median": round(cs[len(cs) // 2] * 1e3, 3), "p99": round(cs[min(len(cs) - 1, math.ceil(0.99 * len(cs)) - 1)] * 1e3, 3)}
        return out

    def gain_in_effect(self) -> dict | None:
        """The pilot-axis gain the autopilot applied, fitted from ``SERVO_OUTPUT_RAW`` against ArduSub's mixer.

        For each servo report in the second half (vehicle time) of a command's
        interval, when the command has surely arrived whatever the link's
        latency, the motors should read ``1500 + 400·mix(g·axes)`` µs
        (MANUAL mode only; ``g`` on every axis, throttle included, with
        ``JS_THR_GAIN`` 1 assumed for ``MANUAL_CONTROL``). ``g`` is found by
        a grid search over [0.1, 1.2] (the mixer clamps, so no closed form)
        minimising the median per-report RMS error, so that reports taken while
        the motors were still spooling up (1500 µs) do not bias it; those are
        counted as ``outliers`` (more than 10 µs off at the fitted gain).
        ``None`` when the frame is unknown or no command was non-neutral.
        """
        from torchsub.envs.vehicles.thrusters import FRAMES, mix

        frame = {1: "vectored", 2: "vectored_6dof"}.get(int(self.frame_config or 0))
        if frame is None or not self._sent or not self._servo_samples:
            return None
        spec = FRAMES[frame]
        pairs = []
        sent = self._sent
        k = 0
        for tv, pwm in self._servo_samples:
            while k + 1 < len(sent) and sent[k + 1][0] <= tv:
                k += 1
            if k + 1 >= len(sent):
                break
            (t_cmd, axes, mode), nxt = sent[k], sent[k + 1][0]
            if mode != MODES["MANUAL"]:  # other modes add the autopilot's own controllers to the motors
                continue
            if t_cmd + 0.5 * (nxt - t_cmd) <= tv < nxt and any(abs(v) > 0.05 for v in axes.values()):
                pairs.append(([axes[a] for a in spec.axes], pwm[: spec.n_thrusters]))
        if len(pairs) < 3:
            return None
        ax = torch.tensor([p[0] for p in pairs], dtype=torch.float64)
        meas = torch.tensor([p[1] for p in pairs], dtype=torch.float64)
        gains = torch.linspace(0.1, 1.2, 221, dtype=torch.float64)
        am = spec.axis_matrix()
        pred = 1500 + 400 * mix(gains[:, None, None] * ax, spec, am)  # [G, N, n]
        per = (pred - meas).square().mean(2).sqrt()  # [G, N] µs
        best = int(per.median(1).values.argmin())
        inl = per[best] <= 10.0
        rms = float(per[best][inl].square().mean().sqrt()) if bool(inl.any()) else float("nan")
        return {"gain": round(float(gains[best]), 3), "rms_us": round(rms, 2), "samples": len(pairs),
                "outliers": int((~inl).sum()), "frame": frame}

    def _shutdown(self) -> None:
        """Neutral, disarm (if configured), a last heartbeat: best effort, each step on its own."""
        for what, fn in (("neutral", lambda: [self._send_pilot(self.neutral) for _ in range(3)]),
                         ("disarm", self._shutdown_disarm), ("heartbeat", self._send_heartbeat)):
            try:
                fn()
            except Exception as exc:  # the link may already be gone; nothing more can be sent that way
                self.warnings.append(f"shutdown {what}: {exc}")

    def _shutdown_disarm(self) -> None:
        if not self.cfg.disarm_on_exit:
            return
        self._disarm()
        self.counts["disarm_sent"] += 1
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and self.tel.get("armed"):
            self._recv_all()
            time.sleep(0.01)
