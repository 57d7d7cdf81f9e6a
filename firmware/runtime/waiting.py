"""Waiting: block until a bus may have a frame, a stop is requested, or time is up.

Buses with a file descriptor are waited for in one `select`, together with a socket pair
that `wake` writes to, so that a stop requested from another thread or a signal handler
ends the wait at once. Buses without one (python-can's virtual bus) can only be asked by
receiving: a lone one blocks in its own ``recv`` in slices of `MAX_WAIT_S`, several are
polled every `POLL_SLICE_S`. A board whose buses are all in the background is woken by
none of them: its buses are read every `BACKGROUND_BATCH_S` instead.
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections.abc import Callable

import can

from firmware.runtime.routing import Route, Routing
from firmware.runtime.supervision import LOST_FAILED, BusSupervisor
from firmware.runtime.transmit import BUS_ERRORS

MAX_WAIT_S = 0.05  # longest single wait, so that an external stop Event is seen promptly
POLL_SLICE_S = 0.001  # how often buses without a file descriptor are polled
# A board that only records (every bus in the background) reads its buses this often.
BACKGROUND_BATCH_S = 0.02


class Waiter:
    """The node's wait for its buses.

    :param wake_on_background: the board's `wake_on_background()`: whether its background
        buses wake it too.
    :param take: the route's next frame or None (a failed receive loses the bus).
    :param handle: processes one received frame completely (the node's receive step).
    :param stopping: True once a stop is requested.
    """

    def __init__(
        self,
        routing: Routing,
        supervisor: BusSupervisor,
        wake_on_background: Callable[[], bool],
        take: Callable[[Route], can.Message | None],
        handle: Callable[[can.Message, Route], None],
        stopping: Callable[[], bool],
    ) -> None:
        self._routing = routing
        self._supervisor = supervisor
        self._wake_on_background = wake_on_background
        self._take = take
        self._handle = handle
        self._stopping = stopping
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def wake(self) -> None:
        """End a wait now; safe from another thread and from a signal handler."""
        # OSError: the buffer is full (a wake-up is pending anyway) or the node stopped.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def close(self) -> None:
        self._wake_r.close()
        self._wake_w.close()

    def wait(self, wait: float | None) -> int:
        """Block until a bus may have a frame, a stop is requested, or `wait` s passed.

        Returns the frames it had to take off a bus to find out (buses without a
        descriptor can only be asked by receiving); they are handled already.
        """
        live = self._routing.live
        routes = list(live)
        # Background buses wake nothing, unless the board waits for one of them; where all
        # are, they are read in batches.
        waking = routes
        if not self._wake_on_background():
            waking = list(self._routing.waking)
            if not waking:
                batch = BACKGROUND_BATCH_S if wait is None else min(wait, BACKGROUND_BATCH_S)
                self._select([], batch)
                return 0
        selectable = [r.bus for r in waking if r.selectable]
        polled = [r for r in waking if not r.selectable]
        end = None if wait is None else time.monotonic() + max(0.0, wait)
        while not self._stopping():
            remaining = None if end is None else end - time.monotonic()
            if (remaining is not None and remaining <= 0) or len(live) != len(routes):
                return 0  # the time is up, or a bus was lost: the caller looks again
            if not polled:
                if self._select(selectable, remaining):
                    return 0
                continue
            if len(live) == 1:
                # A lone bus without a descriptor blocks in its own recv (virtual bus: a
                # queue wait), in bounded slices so that a stop request is seen.
                timeout = MAX_WAIT_S if remaining is None else min(MAX_WAIT_S, remaining)
                route = polled[0]
                try:
                    msg = route.bus.recv(timeout)
                except BUS_ERRORS as error:
                    self._supervisor.receive_failed(route, error)
                    return 0
                if msg is not None:
                    self._handle(msg, route)
                    return 1
                continue
            timeout = POLL_SLICE_S if remaining is None else min(POLL_SLICE_S, remaining)
            woke = self._select(selectable, timeout)
            taken = sum(self._peek(route) for route in polled)
            if woke or taken:
                return taken
        return 0

    def _peek(self, route: Route) -> int:
        msg = self._take(route)
        if msg is None:
            return 0
        self._handle(msg, route)
        return 1

    def _select(self, buses: list[can.BusABC], timeout: float | None) -> bool:
        try:
            readable, _, _ = select.select([*buses, self._wake_r], [], [], timeout)
        except (*BUS_ERRORS, ValueError):
            # A descriptor broke under the node (closed, or the bus cannot give one now):
            # find which, lose it, and let the caller look again.
            for route in [r for r in self._routing.live if r.bus in buses]:
                try:
                    select.select([route.bus], [], [], 0)
                except (*BUS_ERRORS, ValueError) as error:
                    self._supervisor.lost(route, LOST_FAILED, f"its descriptor failed: {error}")
            return True
        if self._wake_r in readable:
            with contextlib.suppress(OSError):  # BlockingIOError: drained
                while self._wake_r.recv(64):
                    pass
        return bool(readable)
