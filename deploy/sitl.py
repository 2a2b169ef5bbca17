"""Start and stop a real ArduSub SITL on our physics: the bridge and the firmware, as one object.

``ArduSubSitl`` runs, in a scratch directory it owns:

* the :class:`torchsub.deploy.sitl_bridge.SitlBridge` (our 6-DOF model as SITL's JSON
  physics backend) on a thread of this process, on UDP ``9002 + 10·instance``;
* the ArduSub SITL executable (``ardusub --model JSON``) as a child process,
  with ArduPilot's defaults for the frame (``sub.parm`` for ``vectored``,
  ``sub-6dof.parm`` for ``vectored_6dof``) plus ours (:data:`EXTRA_PARAMS`).

Where the firmware comes from: ``binary=`` or ``$ARDUSUB_SITL`` (a build of
``./waf configure --board sitl && ./waf sub``); the defaults from
``defaults=`` (files), or the frame's file (:data:`DEFAULTS_FILES`) in
``$ARDUSUB_DEFAULTS`` (a directory: ArduPilot's
``Tools/autotest/default_params``) or beside the binary; none found is an
error. See docs/sitl.md, "Real-SITL tests".

Facts this relies on (ArduSub 4.7 SITL, measured here; docs/ardusub.md):

* MAVLink on TCP ``5760 + 10·instance`` (SERIAL0), which listens on every
  interface: run inside a network namespace with loopback only
  (``netns-run``) where that matters. It prints its boot banner as plain text
  on that port before the first MAVLink frame.
* Lockstep: SITL time advances only when the physics answers, so a slow
  bridge slows SITL, it does not desynchronise it. ``SIM_RATE_HZ`` 400 (the
  firmware's own loop rate, ``SCHED_LOOP_RATE``) instead of 1200 makes one
  physics step per autopilot loop and lets our bridge keep up with real time
  on one core (1200 Hz ran at a third of real time here).
* Height from the simulated GPS (``EK3_SRC1_POSZ`` 3) instead of the
  barometer (1): on this SITL with JSON physics the EKF's baro-height path
  does not follow depth. Measured in a steady 0.22 m/s climb of 1.25 m:
  with baro height ``LOCAL_POSITION_NED.z`` ended 1.24 m off the bridge's
  truth (its vertical speed even changed sign); with GPS height it tracked
  within 1 cm, while ``SCALED_PRESSURE`` itself followed depth. The GPS of
  SITL is the physics position plus its own noise, so the EKF still does
  the fusing; a real BlueROV2 uses its Bar30 and this does not apply.
* The EKF's origin is where the vehicle is when the simulated GPS first
  fixes, i.e. the bridge's held start pose, not the sea surface: ArduSub's
  depth-hold surface logic (``SURFACE_DEPTH``, the depth at which it counts
  as surfaced and limits upward throttle to ``SURFACE_MAX_THR``) then
  believed a vehicle started 3 m deep was at the surface (measured in its
  log: an ALT_HOLD climb had its throttle capped at 0.60 and fell 12 cm
  behind its depth target). So
  ``SURFACE_DEPTH`` is moved by the start depth (``−10 + 100·z₀`` cm),
  which puts ArduSub's surface where the bridge's is.
* Once its physics is gone it loops on "resending servos" and ignores
  SIGTERM: it is stopped first (SIGTERM, then SIGKILL by its own pid after
  1 s), the bridge after it.

Bad input is refused before anything starts, with one clear line
(:class:`torchsub.deploy.DeployError`): the binary missing or not executable, a
defaults file missing, a port in use. A firmware that exits at start, or
that gets no physics reply (``physics=False`` and nothing answering), is
reported within ``boot_timeout_s`` with the tail of its log, and leaves no
process behind.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from . import DeployError

__all__ = ["ArduSubSitl", "EXTRA_PARAMS", "find_binary", "FRAME_CONFIG"]

#: ArduSub FRAME_CONFIG of each of our frames
FRAME_CONFIG = {"vectored": 1, "vectored_6dof": 2}
#: ArduPilot's own SITL defaults file for each frame (Tools/autotest/default_params). Each stands alone: sub.parm
#: sets SERVO8_FUNCTION 7 (camera tilt), which on the Heavy frame would take motor 8's output away (measured: the
#: 8th thruster dead, 20-28 % less heave, the policy tumbling), so the Heavy frame loads sub-6dof.parm only
DEFAULTS_FILES = {"vectored": ("sub.parm",), "vectored_6dof": ("sub-6dof.parm",)}
#: parameters we add to ArduPilot's defaults (module docstring: why)
EXTRA_PARAMS = {"SIM_RATE_HZ": 400, "EK3_SRC1_POSZ": 3}
HOME = "-35.363261,149.165230,-0.1,0"  # ArduPilot's SITL home (CMAC); its altitude near 0 = the sea surface


def find_binary(binary: str | Path | None = None) -> Path:
    """The ArduSub SITL executable: ``binary`` or ``$ARDUSUB_SITL``; :class:`DeployError` if absent."""
    path = binary or os.environ.get("ARDUSUB_SITL")
    if not path:
        raise DeployError("no ArduSub SITL binary: pass --sitl PATH or set ARDUSUB_SITL=/path/to/ardusub "
                          "(build: ./waf configure --board sitl && ./waf sub in an ArduPilot checkout)")
    path = Path(path)
    if not path.is_file():
        raise DeployError(f"ArduSub SITL binary {path} does not exist")
    if not os.access(path, os.X_OK):
        raise DeployError(f"ArduSub SITL binary {path} is not executable")
    return path


def _port_free(kind: int, port: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    if kind == socket.SOCK_STREAM:  # as SITL binds: a closed connection's TIME_WAIT is no conflict, a listener is
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("0.0.0.0" if kind == socket.SOCK_STREAM else "127.0.0.1", port))  # SITL's TCP listens on all interfaces
        return True
    except OSError:
        return False
    finally:
        s.close()


class ArduSubSitl:
    """ArduSub SITL + our physics bridge (module docstring). Use as a context manager.

    Args:
        frame: ``"vectored"`` (FRAME_CONFIG 1) or ``"vectored_6dof"`` (Heavy, 2).
        binary, defaults: the firmware and its parameter files (module docstring).
        instance: SITL instance ``-I``: MAVLink TCP ``5760 + 10·i``, physics UDP ``9002 + 10·i``.
        start_position_ned: the bridge's start pose (m from home, down +).
        params: extra parameters (name -> value), after ArduPilot's and :data:`EXTRA_PARAMS`.
        speedup: SITL's ``--speedup`` (lockstep keeps it correct when the bridge is slower).
        physics: start the bridge (False: someone else answers on the physics port).
        bridge_options: more :class:`torchsub.deploy.sitl_bridge.SitlBridge` options (parameters, current, ...).
        workdir: scratch directory (default: a new temporary one, removed at stop).
        boot_timeout_s: how long to wait for SITL to take physics and open its MAVLink port.
    """

    def __init__(self, frame: str = "vectored", *, binary=None, defaults=None, instance: int = 0,
                 start_position_ned=(0.0, 0.0, 0.0), params: dict | None = None, speedup: float = 1.0,
                 physics: bool = True, bridge_options: dict | None = None, workdir: Path | None = None,
                 boot_timeout_s: float = 30.0):
        if frame not in FRAME_CONFIG:
            raise DeployError(f"unknown frame {frame!r}; ArduSub SITL frames: {sorted(FRAME_CONFIG)}")
        if not (0 <= instance <= 20):
            raise DeployError(f"SITL instance must be in [0, 20], got {instance}")
        if not (0.1 <= speedup <= 10):
            raise DeployError(f"speedup must be in [0.1, 10], got {speedup}")
        self.frame, self.instance, self.speedup = frame, instance, float(speedup)
        self.binary = find_binary(binary)
        self.defaults = self._defaults(defaults)
        self.start_position_ned = tuple(float(v) for v in start_position_ned)
        # ArduSub's surface relative to the EKF origin at the start pose (module docstring): −10 cm below the surface
        surface = {"SURFACE_DEPTH": round(-10.0 + 100.0 * self.start_position_ned[2], 1)}
        self.params = {**EXTRA_PARAMS, **surface, "FRAME_CONFIG": FRAME_CONFIG[frame], **(params or {})}
        self.physics, self.bridge_options = physics, dict(bridge_options or {})
        self.boot_timeout_s = boot_timeout_s
        self.mavlink_port, self.physics_port = 5760 + 10 * instance, 9002 + 10 * instance
        self._workdir, self._tmp = workdir, None
        self.log_path: Path | None = None
        self._log_file = None
        self.proc: subprocess.Popen | None = None
        self.bridge = None

    @property
    def url(self) -> str:
        """The pymavlink URL of SITL's first MAVLink port."""
        return f"tcp:127.0.0.1:{self.mavlink_port}"

    def _defaults(self, defaults) -> list[Path]:
        if defaults is None:
            folder = Path(os.environ.get("ARDUSUB_DEFAULTS") or self.binary.parent)
            if not folder.is_dir():
                raise DeployError(f"ARDUSUB_DEFAULTS={folder} is not a directory (give ArduPilot's "
                                  "Tools/autotest/default_params)")
            defaults = [folder / name for name in DEFAULTS_FILES[self.frame]]
            if not all(p.is_file() for p in defaults):
                raise DeployError(f"no ArduSub SITL defaults for frame {self.frame!r}: {', '.join(map(str, defaults))} "
                                  "missing; set ARDUSUB_DEFAULTS to ArduPilot's Tools/autotest/default_params")
        paths = [Path(d) for d in ([defaults] if isinstance(defaults, (str, Path)) else defaults)]
        for p in paths:
            if not p.is_file():
                raise DeployError(f"SITL defaults file {p} does not exist")
        return paths

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "ArduSubSitl":
        for kind, port, what in ((socket.SOCK_STREAM, self.mavlink_port, "SITL's MAVLink TCP port"),
                                 (socket.SOCK_DGRAM, self.physics_port, "the physics UDP port")):
            if not _port_free(kind, port):
                raise DeployError(f"{what} {port} is in use (another SITL?); stop it or pick another --instance")
        if self._workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="ardusub-sitl-")
            self.workdir = Path(self._tmp.name)
        else:
            self.workdir = Path(self._workdir)
            self.workdir.mkdir(parents=True, exist_ok=True)
        extra = self.workdir / "torchsub.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()))
        self.log_path = self.workdir / "ardusub.log"
        try:
            if self.physics:
                from .sitl_bridge import SitlBridge

                self.bridge = SitlBridge(port=self.physics_port, frame=self.frame,
                                         start_position_ned=self.start_position_ned, **self.bridge_options).start()
            args = [str(self.binary), "-w", "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}",
                    f"-I{self.instance}", "--home", HOME,
                    "--defaults", ",".join(str(p) for p in [*self.defaults, extra])]
            self._log_file = self.log_path.open("w")
            self.proc = subprocess.Popen(args, cwd=self.workdir, stdout=self._log_file, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL)
            self._wait_boot()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_boot(self) -> None:
        """Wait for SITL's MAVLink port, connect once (SITL boots only when SERIAL0 has a client), hear a heartbeat."""
        from pymavlink import mavutil

        deadline = time.monotonic() + self.boot_timeout_s
        while _port_free(socket.SOCK_STREAM, self.mavlink_port):
            if self.proc.poll() is not None:
                raise DeployError(f"ArduSub SITL exited at start (code {self.proc.returncode}): {self.log_tail()}")
            if time.monotonic() > deadline:
                raise DeployError(f"ArduSub SITL did not open TCP {self.mavlink_port} within {self.boot_timeout_s:.0f} s: "
                                  f"{self.log_tail()}")
            time.sleep(0.05)
        mav = mavutil.mavlink_connection(self.url, source_system=250, source_component=190)
        try:
            while mav.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is None:
                if self.proc.poll() is not None:
                    raise DeployError(f"ArduSub SITL exited at boot (code {self.proc.returncode}): {self.log_tail()}")
                if time.monotonic() > deadline:
                    if self.bridge is not None and self.bridge.stats["packets"] == 0:
                        why = f"it sent no servo packet to our physics on UDP {self.physics_port}"
                    elif "resending servos" in self.log_tail(4000):
                        why = f"nothing answers its servo packets on UDP {self.physics_port} (no physics)"
                    else:
                        why = "no heartbeat"
                    raise DeployError(f"ArduSub SITL did not boot within {self.boot_timeout_s:.0f} s: {why}: "
                                      f"{self.log_tail()}")
        finally:
            mav.close()

    def log_tail(self, chars: int = 400) -> str:
        """The end of the firmware's console output (one line)."""
        if self.log_path is None:
            return ""
        try:
            text = self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""
        return " | ".join(line.strip() for line in text.splitlines() if line.strip())

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """Stop the firmware (SIGTERM, SIGKILL after 1 s, by its own pid), then the bridge; remove the scratch dir."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
                self.proc.wait(1.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                try:
                    self.proc.wait(5.0)
                except subprocess.TimeoutExpired:  # not reaped yet; SIGKILL cannot be ignored, carry on cleaning
                    pass
            except ProcessLookupError:
                pass
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self.bridge is not None:
            self.bridge.stop()
            self.bridge = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
