"""A polite stop for long loops: the first Ctrl-C (SIGINT) or SIGTERM asks the loop to finish.

A batch system's stop or a user's Ctrl-C should cost neither the work done (vo-run writes what it
tracked, vo-train writes a checkpoint) nor a half-written file; a second signal raises
KeyboardInterrupt for those who really want out at once.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Iterator
from typing import Any

log = logging.getLogger(__name__)


class StopFlag:
    """Set by the first SIGINT or SIGTERM while :meth:`installed`; a second one raises
    KeyboardInterrupt. ``unit`` names what the loop finishes before it stops (for the log)."""

    def __init__(self, unit: str = "step") -> None:
        self.stop = False
        self.signal: str | None = None
        self.unit = unit

    def _handle(self, signum: int, frame: Any) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True
        self.signal = signal.Signals(signum).name
        log.warning("%s: finishing after this %s (again to stop at once)", self.signal, self.unit)

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopFlag]:
        """Handle the signals inside the block (only in the main thread, where Python can)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
