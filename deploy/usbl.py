"""USBL fixes over UDP: a simulated acoustic positioning system fed from a truth source, and its receiver.

A USBL (Water Linked UGPS, Cerulean ROV Locator, Blueprint SeaTrac) computes the vehicle's position
topside and hands it to the vehicle's computer over the tether's network, as text sentences over UDP
or serial. Each is a proprietary NMEA 0183 sentence here, one per datagram::

    $PTSUB,<t_meas>,<north>,<east>,<down>,<sigma>*HH\\r\\n

``t_meas``: when the acoustic ping was taken, in seconds on the **vehicle's clock** (the autopilot's
``time_boot_ms``; a real installation stamps UTC and the companion maps it, here the simulator shares
SITL's clock); ``north, east, down``: the position (m) in the USBL's NED frame (its topside
transceiver's origin); ``sigma``: the fix's stated 1-σ error (m); ``HH``: the NMEA checksum (XOR of
the characters between ``$`` and ``*``, two hex digits). The fix arrives ``latency`` after ``t_meas``.

:class:`UsblSimulator` draws the fixes from a truth source with the figures of
:class:`torchsub.perception.estimation.SensorSpec` (1 Hz, σ from the slant range to a transceiver at the origin
``topside_depth`` down, 0.3 s latency, 10 % dropouts, 2 % jumps of 20 m): the same sensor model the
sim's filtered navigation uses. :class:`UsblReceiver` listens on a UDP port and returns the fixes that
parse; a malformed datagram (bad checksum, wrong field count, a non-finite or non-positive σ) is counted
in :attr:`UsblReceiver.bad`, with the last reason, never raised: a noisy link must not stop the loop; so is one
with σ outside (0, 100] m or a coordinate beyond 10 km. The checksum guards against corruption, not against
another sender: listen on the tether's own interface.
The text format and its checksum are written here: NMEA's checksum is one line of XOR, and a parser
package (pynmea2) knows no proprietary sentence's fields.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from typing import Callable

import numpy as np

from ._service import BackgroundServer

__all__ = ["encode_fix", "decode_fix", "UsblSimulator", "UsblReceiver", "SENTENCE"]

SENTENCE = "PTSUB"


def _checksum(body: str) -> str:
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def encode_fix(t_meas: float, ned, sigma: float) -> bytes:
    """One fix as its sentence (module docstring); every number must be finite, ``sigma`` > 0."""
    vals = [float(t_meas), *(float(v) for v in ned), float(sigma)]
    if len(vals) != 5 or not all(math.isfinite(v) for v in vals) or not vals[4] > 0:
        raise ValueError(f"a USBL fix needs a finite time, 3 finite coordinates and sigma > 0, got {t_meas}, {ned}, {sigma}")
    body = f"{SENTENCE},{vals[0]:.3f},{vals[1]:.3f},{vals[2]:.3f},{vals[3]:.3f},{vals[4]:.3f}"
    return f"${body}*{_checksum(body)}\r\n".encode("ascii")


def decode_fix(data: bytes) -> tuple[float, list[float], float]:
    """``(t_meas s, [north, east, down] m, sigma m)`` from a sentence; :class:`ValueError` naming what is wrong."""
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ValueError("not ASCII") from None
    if not text.startswith("$") or "*" not in text:
        raise ValueError(f"not an NMEA sentence: {text[:40]!r}")
    body, _, given = text[1:].partition("*")
    if given.upper() != _checksum(body):
        raise ValueError(f"checksum {given!r} does not match {_checksum(body)!r}")
    fields = body.split(",")
    if fields[0] != SENTENCE or len(fields) != 6:
        raise ValueError(f"expected ${SENTENCE} with 5 fields, got {fields[0]!r} with {len(fields) - 1}")
    try:
        t, n, e, d, sigma = (float(v) for v in fields[1:])
    except ValueError:
        raise ValueError(f"non-numeric field in {body!r}") from None
    if not all(math.isfinite(v) for v in (t, n, e, d, sigma)) or not 0 < sigma <= 100.0:
        raise ValueError(f"non-finite value, or sigma outside (0, 100] m, in {body!r}")
    if max(abs(n), abs(e), abs(d)) > 1e4:
        raise ValueError(f"a coordinate beyond 10 km of the transceiver in {body!r}")
    return t, [n, e, d], sigma


class UsblSimulator(BackgroundServer):
    """Fixes of ``truth`` sent to ``address`` over UDP, on the truth's own clock (module docstring).

    Args:
        truth: returns ``(t, [north, east, down])`` now (s on the vehicle's clock, m in the USBL's frame),
            or ``None`` while there is none yet; polled from this object's thread.
        address: ``(host, port)`` the fixes go to.
        spec: the sensor figures (:class:`torchsub.perception.estimation.SensorSpec`).
        seed: the noise stream.
    """

    def __init__(self, truth: Callable[[], tuple[float, list[float]] | None], address: tuple[str, int], spec=None,
                 seed: int = 0):
        from torchsub.perception.estimation import SensorSpec

        self.truth, self.address = truth, (str(address[0]), int(address[1]))
        self.spec = spec or SensorSpec()
        self.rng = np.random.default_rng(seed)
        self.sent: list[tuple[float, float, list[float], float, bool]] = []  # (t_sent, t_meas, fix, sigma, outlier)
        self.dropped = 0
        self.silent = threading.Event()  # set: no fixes go out (a test's acoustic blackout)
        self._stop = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = None

    close = BackgroundServer.stop

    def _draw(self, t: float, pos) -> tuple[list[float], float, bool] | None:
        s = self.spec
        if self.rng.random() < s.usbl_dropout:
            return None
        p = np.asarray(pos, dtype=float)
        sigma = s.usbl_sigma(float(np.linalg.norm(p - np.array([0.0, 0.0, s.topside_depth]))))
        fix = p + self.rng.normal(0.0, sigma, 3)
        outlier = bool(self.rng.random() < s.usbl_outlier)
        if outlier:
            a = self.rng.uniform(0.0, 2 * math.pi)
            fix = fix + s.usbl_outlier_m * np.array([math.cos(a), math.sin(a), 0.0])
        return fix.tolist(), sigma, outlier

    def _serve(self) -> None:
        next_ping, pending = None, []
        while not self._stop.is_set():
            now = self.truth()
            if now is None:
                time.sleep(0.01)
                continue
            t, pos = now
            if next_ping is None or t < next_ping - 10.0:  # first fix, or the clock restarted
                next_ping = t
            if t >= next_ping:
                next_ping += 1.0 / self.spec.usbl_hz
                drawn = self._draw(t, pos)
                if drawn is None or self.silent.is_set():
                    self.dropped += 1
                else:
                    pending.append((t + self.spec.usbl_latency, t, *drawn))
            while pending and t >= pending[0][0]:
                _, t_meas, fix, sigma, outlier = pending.pop(0)
                try:
                    self.sock.sendto(encode_fix(t_meas, fix, sigma), self.address)
                    self.sent.append((t, t_meas, fix, sigma, outlier))
                except OSError:
                    self.dropped += 1
            time.sleep(0.005)


class UsblReceiver:
    """Fixes arriving on UDP ``host:port`` (``port`` 0: any free one, see :attr:`port`), read without blocking."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise OSError(f"cannot listen for USBL fixes on {host}:{port}: {exc}") from None
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self.bad = 0
        self.last_error: str | None = None
        self.received = 0

    def poll(self) -> list[tuple[float, list[float], float]]:
        """Every fix that arrived since the last call, in arrival order."""
        out = []
        while True:
            try:
                data = self._sock.recv(512)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:
                self.bad += 1
                self.last_error = str(exc)
                return out
            try:
                out.append(decode_fix(data))
                self.received += 1
            except ValueError as exc:
                self.bad += 1
                self.last_error = str(exc)

    def close(self) -> None:
        self._sock.close()
