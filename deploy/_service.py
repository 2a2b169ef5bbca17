"""A socket server running on a background thread: start/stop and ``with`` support.

Shared by the test vehicle, the SITL bridge and the USBL and camera simulators. A subclass sets ``self.sock``,
``self._stop`` (a ``threading.Event``) and ``self._thread = None`` and
implements ``_serve()``, which returns when ``self._stop`` is set.
"""

from __future__ import annotations

import threading


class BackgroundServer:
    _thread: threading.Thread | None
    _stop: threading.Event

    def _serve(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def start(self):
        """Serve on a daemon thread; returns ``self``."""
        self._thread = threading.Thread(target=self._serve, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (joins for up to 5 s) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
