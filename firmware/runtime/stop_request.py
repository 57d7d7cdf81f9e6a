"""A node's stop request: asked for by SIGINT/SIGTERM, another thread or the node itself,
and seen by its loop at the next wake-up."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable
from types import FrameType
from typing import Any


class StopRequest:
    """:param wake: ends the node's current wait (`firmware.runtime.waiting.Waiter.wake`)."""

    def __init__(self, wake: Callable[[], None]) -> None:
        self._wake = wake
        self.requested = False
        self._previous_handlers: dict[int, Any] = {}

    def request(self) -> None:
        """Safe from another thread and from a signal handler."""
        self.requested = True
        self._wake()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a clean stop; a second one raises KeyboardInterrupt, for
        a board stuck in a handler. Main thread only."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        # No logging here: the handler may interrupt the main thread inside logging.
        if self.requested:
            raise KeyboardInterrupt
        self.request()

    def restore_signal_handlers(self) -> None:
        for signum, handler in self._previous_handlers.items():
            # ValueError: not the main thread; TypeError: a handler installed from C.
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(signum, handler)
        self._previous_handlers.clear()
