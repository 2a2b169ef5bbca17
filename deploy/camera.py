"""Camera frames over UDP: a simulated camera that renders a SITL vehicle's view, and its receiver.

A BlueROV2's camera (the Low-Light HD USB camera, or an IP camera on the tether's network) reaches the
companion computer as a compressed video stream; many ROV cameras send MJPEG over RTP/UDP. Here one
frame is one UDP datagram, a JPEG with a small header, so that a lost datagram costs one frame, never a
corrupt one (a 640×480 JPEG at quality 80 is 25-45 kB, under the 65 507-byte datagram limit; a frame that
would not fit is sent at a lower quality)::

    header  "<4sBBHIdf" (24 bytes, little-endian): magic b"TSCF", version 1, flags 0, reserved 0,
            seq (uint32, +1 per frame), t_capture (float64, s on the vehicle's clock: the autopilot's
            time_boot_ms, as deploy.usbl's fixes), altitude (float32, m above the seabed: the altimeter's
            reading at capture, NaN when it has none)
    payload JPEG (OpenCV's imencode/imdecode)

The altitude travels with the frame because the detector needs it at capture time to put the pipe's
endpoints on the seabed (:func:`torchsub.perception.pipeline.detect`); on a vehicle it is the echo sounder's (a
Blue Robotics Ping2) latest reading, stamped by the companion.

:class:`CameraSimulator` renders the view of a truth source (the SITL bridge's true pose) with
:func:`torchsub.perception.render.render` at ``rate_hz`` of the truth's own clock, over a pipeline given in the
truth's NED frame on a flat seabed. The renderer draws a level camera at the vehicle's heading (roll and
pitch are not rendered; an ALT_HOLD vehicle stays within a few degrees). :class:`CameraReceiver` listens on a
UDP port and returns the newest frame that decodes; a datagram that does not (wrong size, magic or version,
a JPEG that does not decode, a non-positive altitude) is counted in :attr:`CameraReceiver.bad` with its
reason, never raised: a noisy link must not stop the loop.
The header is written here: RTP's MJPEG payload (RFC 2435) splits a frame over many packets and carries
no clock of the vehicle's or altitude, and no Python package sends it without GStreamer.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from ._service import BackgroundServer

__all__ = ["encode_frame", "decode_frame", "Frame", "FrameError", "CameraSimulator", "CameraReceiver", "MAGIC"]

MAGIC = b"TSCF"
VERSION = 1
_HEADER = struct.Struct("<4sBBHIdf")
MAX_DATAGRAM = 65_507


class FrameError(ValueError):
    """A datagram that is not a camera frame."""


@dataclass(frozen=True)
class Frame:
    seq: int
    t_capture: float  # s, vehicle clock
    altitude: float  # m above the seabed (NaN: no reading)
    image: np.ndarray  # BGR uint8 [H, W, 3]


def encode_frame(seq: int, t_capture: float, altitude: float, image: np.ndarray, quality: int = 80) -> bytes:
    """One frame as its datagram (module docstring); the JPEG quality is lowered until it fits."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        raise FrameError(f"a frame is a BGR uint8 [H, W, 3] image, got {getattr(image, 'shape', type(image))}")
    if not math.isfinite(t_capture):
        raise FrameError(f"t_capture must be finite, got {t_capture!r}")
    header = _HEADER.pack(MAGIC, VERSION, 0, 0, int(seq) & 0xFFFFFFFF, float(t_capture), float(altitude))
    for q in (quality, 60, 40, 20):
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        if ok and len(jpeg) + _HEADER.size <= MAX_DATAGRAM:
            return header + jpeg.tobytes()
    raise FrameError(f"a {image.shape[1]}×{image.shape[0]} frame does not fit one datagram even at JPEG quality 20")


def decode_frame(data: bytes) -> Frame:
    """The frame of a datagram; :class:`FrameError` naming what is wrong."""
    if len(data) <= _HEADER.size:
        raise FrameError(f"datagram of {len(data)} bytes is shorter than a frame header and image")
    magic, version, _, _, seq, t, altitude = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameError(f"magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise FrameError(f"frame version {version}, this receiver reads {VERSION}")
    if not math.isfinite(t):
        raise FrameError(f"non-finite capture time {t!r}")
    if math.isfinite(altitude) and altitude <= 0:
        raise FrameError(f"altitude {altitude!r} m is not above the seabed")
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8, offset=_HEADER.size), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameError("the payload is not a JPEG image OpenCV can decode")
    return Frame(int(seq), float(t), float(altitude), image)


class CameraSimulator(BackgroundServer):
    """Frames of ``truth``'s view sent to ``address`` over UDP, at ``rate_hz`` of the truth's clock (module docstring).

    Args:
        truth: returns ``(t, [north, east, down], [roll, pitch, yaw])`` now (s on the vehicle's clock, m NED, rad), or
            ``None`` while there is none yet; polled from this object's thread.
        address: ``(host, port)`` the frames go to.
        track: ``[P, 2]`` the pipeline (north, east; m) in the truth's frame.
        seabed_depth: NED down of the flat seabed (m).
        camera, water, marine_snow: the renderer's (:func:`torchsub.perception.render.render`).
        rate_hz: frames per second of the truth's clock.
        keep_every: keep every k-th frame sent (with its pose) in :attr:`kept`, for a strip of the flight; 0: none.
        seed: the renderer's noise stream.
    """

    def __init__(self, truth: Callable[[], tuple | None], address: tuple[str, int], track, seabed_depth: float, *,
                 camera=None, water: str = "clear", marine_snow: int = 20, rate_hz: float = 10.0, keep_every: int = 0,
                 seed: int = 0):
        from torchsub.perception.camera import PinholeCamera
        from torchsub.perception.render import WATER

        if water not in WATER:
            raise ValueError(f"unknown water type {water!r}; known: {sorted(WATER)}")
        if not (math.isfinite(rate_hz) and 0.5 <= rate_hz <= 60):
            raise ValueError(f"rate_hz must be in [0.5, 60], got {rate_hz!r}")
        self.track = np.asarray(track, dtype=float)
        if self.track.ndim != 2 or self.track.shape[1] != 2 or len(self.track) < 2:
            raise ValueError(f"track must be [P >= 2, 2] (north, east) points, got shape {self.track.shape}")
        self.truth, self.address = truth, (str(address[0]), int(address[1]))
        self.seabed_depth, self.camera, self.water = float(seabed_depth), camera or PinholeCamera(), water
        self.marine_snow, self.rate_hz, self.keep_every = int(marine_snow), float(rate_hz), int(keep_every)
        self.rng = np.random.default_rng(seed)
        self.sent = 0
        self.render_ms: list[float] = []
        self.kept: list[tuple[int, float, tuple[float, float, float], float, np.ndarray]] = []  # seq, t, pose, altitude, image
        self.late = 0  # frames due while the last one was still being rendered (skipped)
        self.errors, self.last_error = 0, None  # frames that could not be rendered or sent, and why
        self.silent = threading.Event()  # set: no frames go out (a test's camera failure)
        self._stop = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = None

    close = BackgroundServer.stop

    def frame(self, position, euler) -> tuple[np.ndarray, float]:
        """The rendered view ``(image, altitude)`` from ``position`` (NED, m) at ``euler`` (rad)."""
        from torchsub.perception.render import render

        # to the centimetre: the renderer caches its per-pixel geometry per altitude, and recomputing it for every
        # millimetre of depth the autopilot wanders by costs several times a frame's render (measured: it starved the
        # runner's thread of the same process)
        altitude = max(round(self.seabed_depth - float(position[2]), 2), 0.05)  # on the seabed: the renderer's nearest
        pose = (float(position[0]), float(position[1]), float(euler[2]))
        return render(pose, altitude, self.track, self.camera, self.water, marine_snow=self.marine_snow, rng=self.rng), altitude

    def _serve(self) -> None:
        next_t = None
        while not self._stop.is_set():
            now = self.truth()
            if now is None:
                time.sleep(0.005)
                continue
            t, pos, euler = now
            if next_t is None or t < next_t - 10.0:  # first frame, or the clock restarted
                next_t = t
            if t < next_t:
                time.sleep(0.002)
                continue
            while next_t <= t - 1.0 / self.rate_hz:  # frames the renderer was too slow for
                next_t += 1.0 / self.rate_hz
                self.late += 1
            next_t += 1.0 / self.rate_hz
            if self.silent.is_set():
                continue
            c0 = time.perf_counter()
            try:
                image, altitude = self.frame(pos, euler)
                data = encode_frame(self.sent, t, altitude, image)
            except Exception as exc:  # a bad pose from the truth source: counted and named, the camera keeps going
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                continue
            self.render_ms.append((time.perf_counter() - c0) * 1e3)
            try:
                self.sock.sendto(data, self.address)
            except OSError as exc:
                self.errors += 1
                self.last_error = str(exc)
                continue
            if self.keep_every and self.sent % self.keep_every == 0:
                self.kept.append((self.sent, t, (float(pos[0]), float(pos[1]), float(euler[2])), altitude, image))
            self.sent += 1


class CameraReceiver:
    """Frames arriving on UDP ``host:port`` (``port`` 0: any free one, see :attr:`port`), read without blocking."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * MAX_DATAGRAM)
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(f"cannot listen for camera frames on {host}:{port}: {exc}") from None
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self.received = self.bad = self.superseded = self.out_of_order = 0
        self.last_error: str | None = None
        self._last_t: float | None = None

    def poll(self) -> Frame | None:
        """The newest frame that arrived since the last call (older ones counted as superseded), or None."""
        newest = None
        while True:
            try:
                data = self._sock.recv(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self.bad += 1
                self.last_error = str(exc)
                break
            try:
                frame = decode_frame(data)
            except FrameError as exc:
                self.bad += 1
                self.last_error = str(exc)
                continue
            # ordered by capture time, not by sequence number (a restarted sender counts from 0 again): a frame
            # captured no later than the last one is a late or repeated datagram, unless the clock went back by
            # more than 10 s (the autopilot rebooted)
            if self._last_t is not None and 0.0 <= self._last_t - frame.t_capture < 10.0:
                self.out_of_order += 1
                continue
            self.received += 1
            if newest is not None:
                self.superseded += 1
            newest, self._last_t = frame, frame.t_capture
        return newest

    def close(self) -> None:
        self._sock.close()
