"""A MAVLink test vehicle on loopback, on this project's physics. **It is not ArduSub.**

It answers, for what :mod:`torchsub.deploy.runner` uses, the way ArduSub 4.7 does
(docs/ardusub.md), so that the runner can be tested, and tried by users
without an ArduPilot build, over a real UDP socket. The real firmware is the
reference: ``tests/test_sitl.py`` plays one scripted MAVLink
session against this vehicle and against ArduSub SITL and asserts they agree
(parameters, modes, arming, ``SERVO_OUTPUT_RAW`` PWM for a grid of pilot
inputs on both frames, the failsafes, the GCS-sysid check).

* ``HEARTBEAT`` at 1 Hz: type 12 (submarine), autopilot 3 (ArduPilot),
  ``custom_mode`` = ArduSub's mode number, armed flag in ``base_mode``.
* Telemetry at ArduSub's default stream rates, each changeable with
  ``MAV_CMD_SET_MESSAGE_INTERVAL``: ``ATTITUDE`` 10 Hz, ``LOCAL_POSITION_NED``
  3 Hz, ``VFR_HUD`` 10 Hz, ``SCALED_PRESSURE2`` (Bar30) 2 Hz, ``SYS_STATUS``
  2 Hz, ``SERVO_OUTPUT_RAW`` 2 Hz (the mixer's motor PWM, 1500 disarmed),
  each stamped with the vehicle's time since boot. Depth is positive down in
  ``LOCAL_POSITION_NED``, negative in ``VFR_HUD.alt``; ``STATUSTEXT`` for the
  failsafes, with the firmware's words.
* ``MAV_CMD_DO_SET_MODE`` / ``SET_MODE`` (MANUAL 19, STABILIZE 0, ACRO 1,
  ALT_HOLD 2 accepted; modes that need a position estimate are denied),
  ``MAV_CMD_COMPONENT_ARM_DISARM``, each with a ``COMMAND_ACK``;
  ``PARAM_REQUEST_READ`` / ``PARAM_SET`` for the parameters in
  :data:`PARAMS`, with the firmware's names and defaults (no ``JS_GAIN``:
  the joystick gain is ``JS_GAIN_DEFAULT`` limited to ``JS_GAIN_MIN..MAX``,
  read once at boot, so setting them later changes nothing until a new
  vehicle; like ArduPilot, ``PARAM_SET`` does not enforce ranges).
* ``MANUAL_CONTROL`` accepted only from the GCS system id (``MAV_GCS_SYSID``,
  255) with ``target`` = this vehicle, scaled as ArduSub does
  (:func:`torchsub.deploy.ardusub.decode_manual_control`, at the boot gain);
  ``RC_CHANNELS_OVERRIDE`` from the GCS sysid to this vehicle sets the
  channels' PWM directly (:func:`torchsub.deploy.ardusub.decode_rc_override`); others
  are counted in :attr:`rejected`. Either is held for ``RC_OVERRIDE_TIME``
  (3 s), then neutral.
* Failsafes: pilot input (no accepted pilot input for ``FS_PILOT_TIMEOUT`` =
  3 s while armed -> neutral and disarm, as ``FS_PILOT_INPUT = 2``), which,
  as in the firmware, a SITL build does not have (``board="sitl"``); GCS (no
  heartbeat from sysid 255 for ``FS_GCS_TIMEOUT`` = 5 s once one was seen ->
  disarm, ``FS_GCS_ENABLE = 2``).

What it does **not** do: ArduSub's attitude, depth and position controllers
(every accepted mode passes the pilot axes to the mixer as MANUAL does; with
the 4-DOF model roll and pitch do not exist), the EKF (telemetry is the true
state, at once), arming checks, missions, GUIDED targets, and everything else.

Transport: a UDP server socket (like a BlueOS / mavlink-router UDP server
endpoint): every address that sends it a valid MAVLink packet becomes a peer
and receives the telemetry; ``peers=`` adds fixed ones (like SITL's output to
a GCS on 14550). One parser per peer; malformed bytes are counted, never
fatal. Physics: any model of :mod:`torchsub.envs` in pilot-axis mode, stepped at its
``dt`` in real time on a background thread.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time
from dataclasses import dataclass, field

import torch
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from ._service import BackgroundServer
from .ardusub import (
    GCS_SYSID, MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_TYPE_SUBMARINE, MODE_NAMES, MODES, NEUTRAL, PARAM_ALIASES, PILOT_AXIS,
    decode_manual_control, decode_rc_override, joystick_gain,
)

__all__ = ["serve_test_vehicle", "LoopbackVehicle", "PARAMS", "DEFAULT_RATES_HZ"]

M = mavlink2
#: ArduSub default stream rates (Hz) of the messages this vehicle sends
DEFAULT_RATES_HZ = {
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 3.0, M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE2: 2.0, M.MAVLINK_MSG_ID_SYS_STATUS: 2.0, M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 2.0,
    M.MAVLINK_MSG_ID_SCALED_IMU: 0.0,  # off until asked for (MAV_CMD_SET_MESSAGE_INTERVAL)
}
#: parameters it answers for, with ArduSub 4.7's names and defaults (ArduSub/Parameters.cpp, GCS_MAVLink's
#: MAV_* group; read back from the SITL binary by tests/test_sitl.py)
PARAMS = {
    "JS_GAIN_DEFAULT": 0.5, "JS_GAIN_MIN": 0.25, "JS_GAIN_MAX": 1.0, "JS_GAIN_STEPS": 4.0, "JS_THR_GAIN": 1.0,
    "FS_PILOT_INPUT": 2.0, "FS_PILOT_TIMEOUT": 3.0, "FS_GCS_ENABLE": 2.0, "FS_GCS_TIMEOUT": 5.0,
    "MAV_GCS_SYSID": float(GCS_SYSID), "MAV_SYSID": 1.0, "RC_OVERRIDE_TIME": 3.0, "FRAME_CONFIG": 1.0,
    "MOT_PWM_MIN": 1100.0, "MOT_PWM_MAX": 1900.0, "MOT_SPOOL_TIME": 0.5,
}
_ACCEPTED_MODES = {MODES["MANUAL"], MODES["STABILIZE"], MODES["ACRO"], MODES["ALT_HOLD"]}
_FRAME_CONFIG = {"vectored": 1.0, "vectored_6dof": 2.0}
RHO_G = 1025.0 * 9.81  # Pa per metre of sea water
SURFACE_PA = 101325.0


@dataclass
class _Peer:
    parser: M.MAVLink
    last_seen: float


@dataclass
class Event:
    t: float  # s since start (monotonic)
    kind: str
    detail: str = ""


@dataclass
class Command:
    t: float
    src_system: int
    accepted: bool
    axes: dict = field(default_factory=dict)
    reason: str = ""


class LoopbackVehicle(BackgroundServer):
    """A MAVLink vehicle for tests (module docstring: what it does and does not do).

    Args:
        host, port: address of its UDP server socket (port 0: pick a free one;
            read :attr:`address`). Loopback by default; binding elsewhere is
            the caller's choice.
        peers: fixed addresses to send telemetry to from the start.
        model: a model name of :mod:`torchsub.envs` (pilot-axis actions).
        model_options: options of that model (e.g. ``{"disturbance": False}``).
        sysid: this vehicle's ``MAV_SYSID``.
        params: overrides of :data:`PARAMS` (e.g. ``{"FS_PILOT_TIMEOUT": 1}``).
        start_position_ned, start_yaw: start pose (m, rad).
        seed: seed of the model's disturbance noise.
        board: ``"hardware"`` (an autopilot board: the pilot-input failsafe acts) or ``"sitl"``
            (as ArduSub's SITL build, where ``failsafe_pilot_input_check`` is compiled out).
        firmware: ``"4.7"`` (``MAV_GCS_SYSID``, ``MAV_SYSID``) or ``"4.5"`` (the 4.1-4.6 names
            ``SYSID_MYGCS``, ``SYSID_THISMAV``).
        absent: parameter names this vehicle does not have (it stays silent for them, as ArduPilot).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, peers=(), model: str = "bluerov2_4dof",
                 model_options: dict | None = None, sysid: int = 1, params: dict | None = None,
                 start_position_ned=(0.0, 0.0, 0.0), start_yaw: float = 0.0, seed: int = 0, board: str = "hardware",
                 firmware: str = "4.7", absent=()):
        from torchsub import envs
        from torchsub.envs.vehicles.thrusters import FRAMES

        self.model = envs.make_model(model, **(model_options or {}))
        if getattr(self.model, "action_mode", "pilot") != "pilot":
            raise ValueError("LoopbackVehicle needs a model in pilot-axis mode (MANUAL_CONTROL drives pilot axes)")
        self.axes = [PILOT_AXIS[a] for a in self.model.action_names]
        if firmware not in ("4.7", "4.5"):
            raise ValueError(f"firmware must be '4.7' or '4.5', got {firmware!r}")
        names = dict(PARAM_ALIASES) if firmware == "4.5" else {}
        self._names = names  # 4.7 name -> this firmware's name
        table = {names.get(k, k): v for k, v in PARAMS.items()}
        unknown = set(params or {}) - set(table)
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s) {sorted(unknown)}; known: {sorted(table)}")
        if board not in ("hardware", "sitl"):
            raise ValueError(f"board must be 'hardware' or 'sitl', got {board!r}")
        self.board = board
        frame = getattr(self.model, "frame", "vectored")  # the 4-DOF model flies the standard frame's pilot axes
        self.params = {**table, "FRAME_CONFIG": _FRAME_CONFIG[frame], names.get("MAV_SYSID", "MAV_SYSID"): float(sysid),
                       **(params or {})}
        self._absent = set(absent)
        # ArduSub mixes all six pilot axes on every frame (roll drives the standard frame's verticals too),
        # even where our model's action has fewer: SERVO_OUTPUT_RAW reports that full mix
        self.frame = dataclasses.replace(FRAMES[frame], axes=("forward", "lateral", "throttle", "yaw", "roll", "pitch"))
        self._axis_matrix = self.frame.axis_matrix()
        self.gain = joystick_gain(self.params)  # read once at boot, as Sub::init_joystick
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self._mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._peers: dict[tuple, _Peer] = {tuple(p): _Peer(self._new_parser(), 0.0) for p in peers}
        self._params_td = self.model.default_params([1], dtype=torch.float64)
        self._gen = torch.Generator().manual_seed(seed)
        pos = torch.tensor([list(start_position_ned)], dtype=torch.float64)
        zero = torch.zeros(1, 3, dtype=torch.float64)
        euler = torch.tensor([[0.0, 0.0, start_yaw]], dtype=torch.float64)
        self.state = self.model.state_from_navigation(pos, zero, euler, zero)
        self.armed = False
        self.mode = MODES["MANUAL"]  # ArduSub boots in MANUAL
        self.pilot = dict(NEUTRAL)
        self.rates = dict(DEFAULT_RATES_HZ)
        self.events: list[Event] = []
        self.commands: list[Command] = []
        self.rejected: dict[str, int] = {}
        self.bad_packets = 0
        self.downlink = True  # tests: False stops every message to peers (a cut tether, one way)
        self.uplink = True  # tests: False drops everything received
        self.nan_messages: set[str] = set()  # tests: message types sent with NaN fields
        self._t0 = time.monotonic()
        self._last_cmd = -math.inf
        self._pilot_failsafe = False
        self._last_gcs_hb = None
        self._gcs_failsafe = False
        self._armed_at = 0.0
        self._last_gcs_warn = 0.0
        self._due: dict[int, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.physics_steps = 0

    # ------------------------------------------------------------ lifecycle
    def _new_parser(self):
        p = M.MAVLink(None)
        p.robust_parsing = True
        return p

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _event(self, kind: str, detail: str = "") -> None:
        self.events.append(Event(round(self.now(), 4), kind, detail))

    # ------------------------------------------------------------ state
    def navigation(self) -> dict:
        """True pose and velocity now: ``{"position_ned", "velocity_ned", "euler", "body_rates"}`` (lists)."""
        with self._lock:
            nav = self.model.navigation(self.state)
        return {k: v[0].tolist() for k, v in nav.items()}

    def _gcs_sysid(self) -> int:
        return int(self.params[self._names.get("MAV_GCS_SYSID", "MAV_GCS_SYSID")])

    def servo_pwm(self) -> list[int]:
        """Motor PWM now (µs): ``1500 + 400·mix(pilot axes)`` armed and commanded, 1500 otherwise (AP_Motors6DOF)."""
        from torchsub.envs.vehicles.thrusters import mix

        with self._lock:
            axes = self._effective_axes(self.now())
        if not self.armed:
            return [1500] * self.frame.n_thrusters
        a = torch.tensor([[axes.get(n, 0.0) for n in self.frame.axes]], dtype=torch.float64)
        out = mix(a, self.frame, self._axis_matrix)[0]
        # calc_thrust_to_pwm truncates to int16; +1e-3 absorbs float32 noise (1340, not 1339, for -0.4)
        return [math.floor(1500 + 400 * float(v) + 1e-3) for v in out]

    def _effective_axes(self, now: float) -> dict:
        """Pilot axes reaching the mixer: neutral unless armed, spooled up (``MOT_SPOOL_TIME`` after arming,
        as AP_Motors' spool-up, during which ArduSub outputs 1500 µs) and commanded within ``RC_OVERRIDE_TIME``."""
        held = now - self._last_cmd <= self.params["RC_OVERRIDE_TIME"]
        spooled = now - self._armed_at >= self.params["MOT_SPOOL_TIME"]
        return self.pilot if (self.armed and held and spooled) else NEUTRAL

    def send_raw(self, data: bytes) -> None:
        """Send raw bytes to every peer (tests: malformed packets)."""
        for addr in list(self._peers):
            self.sock.sendto(data, addr)

    # ------------------------------------------------------------ loop
    def _serve(self) -> None:
        dt = self.model.dt
        next_phys = self.now()
        next_hb = self.now()
        while not self._stop.is_set():
            self._receive()
            now = self.now()
            if now >= next_phys:
                self._physics()
                next_phys += dt
                if now - next_phys > 1.0:  # far behind (a paused process): resynchronise
                    next_phys = now + dt
            self._failsafes(now)
            if now >= next_hb:
                self._send(self._heartbeat())
                next_hb += 1.0
            self._telemetry(now)
            time.sleep(0.001)  # a 1 kHz service loop: telemetry and physics timing within ~1 ms

    def _receive(self) -> None:
        for _ in range(256):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from a vanished peer
                continue
            if not self.uplink:
                continue
            peer = self._peers.get(addr)
            parser = peer.parser if peer is not None else self._new_parser()
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some corrupt frames even with robust parsing
                self.bad_packets += 1
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self.bad_packets += 1
                    continue
                if peer is None:
                    peer = self._peers[addr] = _Peer(parser, 0.0)
                    self._event("peer", f"{addr[0]}:{addr[1]}")
                    self._send(self._heartbeat())  # a new peer hears at once who we are
                peer.last_seen = self.now()
                try:
                    self._handle(msg)
                except (ValueError, TypeError, OverflowError) as exc:  # e.g. NaN in a command's parameter
                    self.bad_packets += 1
                    self._event("bad_message", f"{msg.get_type()}: {exc}")

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if src == self._gcs_sysid():
                self._last_gcs_hb = self.now()
        elif kind in ("MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE"):
            self._pilot_input(msg)
        elif kind == "COMMAND_LONG":
            if msg.target_system in (0, self.sysid):
                self._command(msg)
        elif kind == "SET_MODE":
            if msg.target_system == self.sysid:
                self._set_mode(int(msg.custom_mode))
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET"):
            if msg.target_system == self.sysid:
                self._param(msg)

    def _pilot_input(self, msg) -> None:
        """``MANUAL_CONTROL`` or ``RC_CHANNELS_OVERRIDE``, as ``GCS_MAVLINK_Sub::handle_message``."""
        src = msg.get_srcSystem()
        gcs = self._gcs_sysid()
        mc = msg.get_type() == "MANUAL_CONTROL"
        target = msg.target if mc else msg.target_system
        reason = ""
        if src != gcs:
            reason = f"sysid {src} is not MAV_GCS_SYSID {gcs}"
        elif mc and target != self.sysid:  # the override handler checks only the sysid
            reason = f"target {target} is not this vehicle ({self.sysid})"
        if reason:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.commands.append(Command(round(self.now(), 4), src, False, reason=reason))
            return
        self._last_gcs_hb = self.now()  # pilot input from the GCS counts as its heartbeat (sysid_mygcs_seen)
        if mc:
            axes, _ = decode_manual_control(msg.x, msg.y, msg.z, msg.r, msg.s, msg.t, msg.enabled_extensions,
                                            js_gain=self.gain, thr_gain=self.params["JS_THR_GAIN"])
        else:
            pwm = decode_rc_override([getattr(msg, f"chan{i}_raw") for i in range(1, 9)])
            axes = {**(self.pilot if self.now() - self._last_cmd <= self.params["RC_OVERRIDE_TIME"] else NEUTRAL),
                    **{a: (v - 1500) / 400.0 for a, v in pwm.items()}}
        with self._lock:
            self.pilot = axes
            self._last_cmd = self.now()
        self.commands.append(Command(round(self.now(), 4), src, True, dict(axes)))

    def _ack(self, command: int, result: int) -> None:
        self._send(self._mav.command_ack_encode(command, result))

    def _command(self, msg) -> None:
        c = msg.command
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1:
                self._arm(True, "command")
            elif msg.param1 == 0:
                self._arm(False, "command")
            self._ack(c, M.MAV_RESULT_ACCEPTED)
        elif c == M.MAV_CMD_DO_SET_MODE:
            ok = self._set_mode(int(msg.param2))
            self._ack(c, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)
        elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(msg.param1), msg.param2
            if msg_id not in DEFAULT_RATES_HZ:
                self._ack(c, M.MAV_RESULT_FAILED)
                return
            if interval == 0:
                self.rates[msg_id] = DEFAULT_RATES_HZ[msg_id]
            elif interval < 0:
                self.rates[msg_id] = 0.0
            else:
                self.rates[msg_id] = min(1e6 / interval, 400.0)
            self._due.pop(msg_id, None)
            self._ack(c, M.MAV_RESULT_ACCEPTED)
        else:
            self._ack(c, M.MAV_RESULT_UNSUPPORTED)

    def _arm(self, arm: bool, reason: str) -> None:
        with self._lock:
            if arm == self.armed:
                return
            self.armed = arm
            self.pilot = dict(NEUTRAL)
            self._armed_at = self.now()
        self._event("arm" if arm else "disarm", reason)
        self._send(self._heartbeat())

    def _set_mode(self, mode: int) -> bool:
        if mode not in _ACCEPTED_MODES:
            self._event("mode_denied", MODE_NAMES.get(mode, str(mode)))
            return False
        self.mode = mode
        self._event("mode", MODE_NAMES[mode])
        self._send(self._heartbeat())
        return True

    def _param(self, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        name = name.rstrip("\x00")
        if msg.get_type() == "PARAM_REQUEST_READ" and not name and 0 <= msg.param_index < len(self.params):
            name = list(self.params)[msg.param_index]
        if name not in self.params or name in self._absent:
            return  # ArduPilot stays silent for an unknown parameter
        if msg.get_type() == "PARAM_SET":
            value = float(msg.param_value)
            if math.isfinite(value):  # stored as sent: ArduPilot does not enforce the documented ranges
                self.params[name] = value
                self._event("param", f"{name}={self.params[name]}")
        self._send(self._mav.param_value_encode(name.encode(), self.params[name], M.MAV_PARAM_TYPE_REAL32,
                                                len(self.params), list(self.params).index(name)))

    # ------------------------------------------------------------ physics, failsafes
    def _physics(self) -> None:
        now = self.now()
        with self._lock:
            axes = self._effective_axes(now)
            action = torch.tensor([[axes[a] for a in self.axes]], dtype=torch.float64)
            noise = None
            if self.model.noise_dim:
                noise = torch.randn((1, self.model.noise_dim), generator=self._gen, dtype=torch.float64)
            v_old = self.model.navigation(self.state)["velocity_ned"][0]
            self.state = self.model.step(self.state, action, self._params_td, noise)
            self.accel_ned = ((self.model.navigation(self.state)["velocity_ned"][0] - v_old) / self.model.dt).tolist()
            self.physics_steps += 1

    def _failsafes(self, now: float) -> None:
        """``Sub::failsafe_pilot_input_check`` (not on a SITL board) and ``Sub::failsafe_gcs_check``, as the firmware.

        Pilot input: once per loss (armed or not), ``FS_PILOT_TIMEOUT`` after the
        last accepted input (or boot): "Lost manual control", neutral controls,
        and a disarm with ``FS_PILOT_INPUT = 2``; cleared when input returns.
        GCS: once a GCS was seen, ``FS_GCS_TIMEOUT`` without its heartbeat or
        pilot input -> "MYGCS: 255, heartbeat lost" and, armed, the action
        (2: disarm).
        """
        last_input = max(self._last_cmd, 0.0)  # failsafe.last_pilot_input_ms starts at boot (0)
        if self.board == "hardware" and self.params["FS_PILOT_INPUT"]:
            if now - last_input < self.params["FS_PILOT_TIMEOUT"]:
                self._pilot_failsafe = False
            elif not self._pilot_failsafe:
                self._pilot_failsafe = True
                self._text(2, "Lost manual control")
                with self._lock:
                    self.pilot, self._last_cmd = dict(NEUTRAL), -math.inf
                if self.params["FS_PILOT_INPUT"] == 2:
                    self._arm(False, "failsafe: pilot input")
        if not self.params["FS_GCS_ENABLE"] or self._last_gcs_hb is None:
            return
        if now - self._last_gcs_hb < self.params["FS_GCS_TIMEOUT"]:
            self._gcs_failsafe = False
            return
        if now - self._last_gcs_warn > 30.0:  # the firmware warns every 30 s, counted from boot, armed or not
            self._last_gcs_warn = now
            self._text(4, f"MYGCS: {self._gcs_sysid()}, heartbeat lost")
        if self._gcs_failsafe or not self.armed:
            return
        self._gcs_failsafe = True
        if self.params["FS_GCS_ENABLE"] == 2:
            self._arm(False, "failsafe: GCS heartbeat")

    def _text(self, severity: int, text: str) -> None:
        self._event("text", text)
        self._send(self._mav.statustext_encode(severity, text.encode()))

    # ------------------------------------------------------------ telemetry
    def _send(self, msg) -> None:
        if not self.downlink:
            return
        data = msg.pack(self._mav)
        for addr in list(self._peers):
            try:
                self.sock.sendto(data, addr)
            except OSError:
                pass  # a peer that went away; UDP has no connection to lose

    def _heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status)

    def _telemetry(self, now: float) -> None:
        nav = None
        for msg_id, rate in self.rates.items():
            if rate <= 0:
                continue
            due = self._due.get(msg_id, now)
            if now < due:
                continue
            self._due[msg_id] = max(due + 1.0 / rate, now - 1.0 / rate)
            nav = nav or self.navigation()
            self._send(self._telemetry_message(msg_id, nav, now))

    def _telemetry_message(self, msg_id: int, nav: dict, now: float):
        t_ms = int(now * 1000) & 0xFFFFFFFF
        (x, y, z), (vx, vy, vz) = nav["position_ned"], nav["velocity_ned"]
        roll, pitch, yaw = nav["euler"]
        p, q, r = nav["body_rates"]
        nan = math.nan
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            vals = [roll, pitch, math.remainder(yaw, 2 * math.pi), p, q, r]
            if "ATTITUDE" in self.nan_messages:
                vals[0] = nan
            return self._mav.attitude_encode(t_ms, *vals)
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            vals = [x, y, z, vx, vy, vz]
            if "LOCAL_POSITION_NED" in self.nan_messages:
                vals[0] = nan
            return self._mav.local_position_ned_encode(t_ms, *vals)
        if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            heading = int(math.degrees(yaw)) % 360 if math.isfinite(yaw) else 0
            return self._mav.vfr_hud_encode(math.hypot(vx, vy), math.hypot(vx, vy), heading, 0, -z, -vz)
        if msg_id == M.MAVLINK_MSG_ID_SCALED_PRESSURE2:
            return self._mav.scaled_pressure2_encode(t_ms, (SURFACE_PA + RHO_G * max(z, 0.0)) / 100.0, 0.0, 1500)
        if msg_id == M.MAVLINK_MSG_ID_SCALED_IMU:
            # the IMU's specific force R(φ,θ,ψ)ᵀ(a − g e₃) in mG and body rates in mrad/s (the step's mean acceleration)
            from torchsub.envs.gnc import euler_to_quat, quat_rotate_inverse

            a = torch.tensor([getattr(self, "accel_ned", [0.0, 0.0, 0.0])], dtype=torch.float64)
            a[0, 2] -= 9.80665
            f = quat_rotate_inverse(euler_to_quat(torch.tensor([[roll, pitch, yaw]], dtype=torch.float64)), a)[0]
            mg = [int(round(v / 9.80665e-3)) for v in f.tolist()]
            return self._mav.scaled_imu_encode(t_ms, *mg, *(int(round(w * 1e3)) for w in (p, q, r)), 0, 0, 0)
        if msg_id == M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pwm = self.servo_pwm() + [0] * (8 - self.frame.n_thrusters)
            return self._mav.servo_output_raw_encode(int(now * 1e6) & 0xFFFFFFFF, 0, *pwm[:8])
        # SYS_STATUS: a healthy 16 V battery (mV), no sensors flagged
        return self._mav.sys_status_encode(0, 0, 0, 0, 16000, -1, -1, 0, 0, 0, 0, 0, 0)


def serve_test_vehicle(host: str = "127.0.0.1", port: int = 14550, *, model: str = "bluerov2_4dof",
                       model_options: dict | None = None, seed: int = 0, start_depth: float = 0.0,
                       duration: float | None = None, announce=lambda line: None) -> dict:
    """``torchsub serve test-vehicle``: serve a :class:`LoopbackVehicle` until ``duration`` s (or Ctrl-C); what it saw."""
    import time

    vehicle = LoopbackVehicle(host, port, model=model, model_options=model_options or {}, seed=seed,
                              start_position_ned=(0.0, 0.0, start_depth)).start()
    announce(f"test-vehicle: {model} on udp {vehicle.address[0]}:{vehicle.address[1]}; Ctrl-C to stop")
    try:
        end = None if duration is None else time.monotonic() + duration
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    return {"events": [vars(e) for e in vehicle.events], "rejected": vehicle.rejected,
            "bad_packets": vehicle.bad_packets, "position_ned": vehicle.navigation()["position_ned"]}
