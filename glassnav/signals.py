"""Stop long loops cleanly: SIGINT (Ctrl-C) and SIGTERM set a flag that the loop checks between
frames, so a frame is never left half-applied or half-written."""

from __future__ import annotations

import signal
import threading


class StopOnSignal:
    """``with StopOnSignal() as stop: while not stop.is_set(): ...``. In the main thread SIGINT and
    SIGTERM set ``stop`` instead of raising; the previous handlers come back on exit. Elsewhere
    (signals only reach the main thread) it is a plain event. ``stop.signal`` names what stopped it."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.event = threading.Event()
        self.signal: str | None = None
        self._old: dict = {}

    def is_set(self) -> bool:
        return self.event.is_set()

    def _handle(self, signum, frame) -> None:
        self.signal = signal.Signals(signum).name
        self.event.set()

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}
