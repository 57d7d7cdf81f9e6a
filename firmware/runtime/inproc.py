"""An in-process python-can bus: every bus object on a channel hands one frame to the others.

`InProcBus` is the transport of the deterministic lock-step run (`escooter sim`, tests):
the same `can.BusABC` contract as python-can's ``virtual`` bus, at a fraction of its cost.
The virtual bus deep-copies each frame once per receiver and puts every copy through a
`queue.Queue` (a lock and a condition variable each): about 40 µs a frame for four
receivers. Here `send` makes one read-only copy of the frame (`SharedMessage`, its data
`bytes`) and appends that one object to each receiver's `collections.deque`.

What it guarantees
    - Order: each receiver gets the frames of a channel in the order their `send` calls
      returned; a frame is queued at every receiver before `send` returns, in the sender's
      thread (so, single-threaded, the only ordering left is the order the receivers read).
    - Sharing: every receiver of a frame gets the same `SharedMessage`, which refuses
      attribute writes and whose ``data`` is immutable `bytes`, so no receiver can change
      what another sees; ``bytearray(msg.data)`` or `copy.copy` gives a private copy.
    - Threads: sends and receives may come from any threads. Appending to and popping from
      a deque are atomic; the list of a channel's buses is replaced, never changed in
      place, so a send iterates a consistent snapshot (a bus opened during a send may miss
      that frame, as a controller joining a bus misses the frame on the wire). A blocking
      `recv` waits on an Event that a send sets only when that receiver is waiting, so the
      single-threaded path takes no lock at all. Each bus object must have one reader.
    - Time stamps: the wall clock, made strictly increasing over every `InProcBus` of the
      process, so that sorting frames of several channels by time stamp (a node reading
      all its buses in one batch) gives their send order.
    - Like a CAN controller, a bus does not receive its own frames unless asked
      (``receive_own_messages=True``), and its acceptance filters act as a controller's
      do: when the frame is sent, so a frame they reject is never queued (it overrides
      `BusABC._apply_filters`, which tells a node to program them: `Node` then lets
      through only the frames its board receives). Error frames pass every filter, as on
      SocketCAN. Frames queued before `set_filters` stay queued. No file descriptor
      (`fileno` raises `NotImplementedError`): a node polls it, as it polls a virtual bus.
    - No controller: an error frame on it is a frame another bus object sent, never this
      bus's own state (`firmware.runtime.bus.error_frame_is_own`).

Registered as the python-can interface ``inproc`` (pyproject.toml), so
``can.Bus(interface="inproc", channel="bench")`` opens one.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from typing import Any

import can

__all__ = ["InProcBus", "SharedMessage", "shared_copy"]

# Channel name → the buses open on it. A module-level table, as python-can's virtual bus
# keeps, because `can.Bus(interface="inproc", channel=…)` names a channel, nothing more.
_channels: dict[Hashable, tuple[InProcBus, ...]] = {}
_channels_lock = threading.Lock()


class _Stamps:
    """Strictly increasing wall-clock time stamps (one per frame sent in this process)."""

    def __init__(self) -> None:
        self._last = 0.0
        self._lock = threading.Lock()

    def next(self) -> float:
        now = time.time()
        with self._lock:
            if now <= self._last:
                now = math.nextafter(self._last, math.inf)
            self._last = now
        return now


_stamps = _Stamps()


class SharedMessage(can.Message):
    """A `can.Message` shared by every receiver of a frame: read-only, its data `bytes`.

    `copy.copy` and `copy.deepcopy` give an ordinary, writable `can.Message`.
    """

    __slots__ = ()

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(
            f"a frame from an InProcBus is shared by every receiver and read-only (tried to "
            f"set {name!r}); copy.copy(msg) gives a writable can.Message"
        )

    def __copy__(self) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=self.channel,
            dlc=self.dlc,
            data=bytearray(self.data),
            is_fd=self.is_fd,
            is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
            check=False,
        )

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        return self.__copy__()


# can.Message's slot setters, called straight: SharedMessage's own __setattr__ refuses, and
# going through object.__setattr__ costs twice as much for each of the twelve fields.
(
    _timestamp,
    _arbitration_id,
    _is_extended_id,
    _is_remote_frame,
    _is_error_frame,
    _channel,
    _dlc,
    _data,
    _is_fd,
    _is_rx,
    _bitrate_switch,
    _error_state_indicator,
) = (
    vars(can.Message)[name].__set__
    for name in (
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "channel",
        "dlc",
        "data",
        "is_fd",
        "is_rx",
        "bitrate_switch",
        "error_state_indicator",
    )
)


def shared_copy(
    msg: can.Message, timestamp: float, channel: Hashable, is_rx: bool
) -> SharedMessage:
    """A read-only copy of `msg` with the given time stamp, channel and direction."""
    twin = SharedMessage.__new__(SharedMessage)
    _timestamp(twin, timestamp)
    _arbitration_id(twin, msg.arbitration_id)
    _is_extended_id(twin, msg.is_extended_id)
    _is_remote_frame(twin, msg.is_remote_frame)
    _is_error_frame(twin, msg.is_error_frame)
    _channel(twin, channel)
    _dlc(twin, msg.dlc)
    _data(twin, bytes(msg.data))
    _is_fd(twin, msg.is_fd)
    _is_rx(twin, is_rx)
    _bitrate_switch(twin, msg.bitrate_switch)
    _error_state_indicator(twin, msg.error_state_indicator)
    return twin


class InProcBus(can.BusABC):
    """One bus object on an in-process channel (see the module docstring).

    :param channel: any hashable name; the bus objects opened with the same name in this
        process form one bus.
    :param receive_own_messages: also receive the frames this object sends (a copy of
        its own, with ``is_rx`` False).
    :param can_filters: python-can acceptance filters, applied when a frame is sent.
    """

    def __init__(
        self,
        channel: Hashable = "inproc",
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        **kwargs: object,
    ) -> None:
        # What the filters let through, decided before the frame is queued: None (all),
        # a set of standard IDs (every filter an exact standard ID), or the filters' test.
        self._accept_ids: frozenset[int] | None = None
        self._accepts: Callable[[can.Message], bool] | None = None
        self.channel_id = channel
        self.channel_info = f"in-process bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self.queue: deque[can.Message] = deque()
        self._waiter: threading.Event | None = None
        self._open = True
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        with _channels_lock:
            _channels[channel] = (*_channels.get(channel, ()), self)

    def _check_if_open(self) -> None:
        if not self._open:
            raise can.CanOperationError(
                f"the in-process bus {self.channel_id!r} is shut down: open a new InProcBus"
            )

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._accept_ids = None
        self._accepts = None
        if not filters:
            return
        exact = all(
            f.get("extended") is False and f["can_mask"] & 0x7FF == 0x7FF and f["can_id"] <= 0x7FF
            for f in filters
        )
        if exact:
            self._accept_ids = frozenset(f["can_id"] for f in filters)
        else:
            self._accepts = self._matches_filters

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue `msg` at every other bus object on the channel (a deque never fills, so
        `timeout` is never needed)."""
        self._check_if_open()
        stamp = _stamps.next()
        channel = self.channel_id
        frame = shared_copy(msg, stamp, channel, True)
        frame_id = msg.arbitration_id
        # Error frames pass every acceptance filter, as on SocketCAN (its error mask, not
        # its filters, selects them) and on the loopback fallback: a receiver must see
        # the error frames another sender puts on the bus to count and log them.
        filtered = not msg.is_error_frame
        for peer in _channels.get(channel, ()):
            if filtered:
                ids = peer._accept_ids
                if ids is not None:
                    if frame_id not in ids or msg.is_extended_id:
                        continue
                elif peer._accepts is not None and not peer._accepts(msg):
                    continue
            if peer is self:
                if not self.receive_own_messages:
                    continue
                peer.queue.append(shared_copy(msg, stamp, channel, False))
            else:
                peer.queue.append(frame)
            waiter = peer._waiter
            if waiter is not None:
                waiter.set()

    def recv_nowait(self) -> can.Message | None:
        """The next queued frame, or None, without waiting."""
        self._check_if_open()
        pending = self.queue
        return pending.popleft() if pending else None

    def receiver(self) -> Callable[[], can.Message | None]:
        """`recv_nowait` as a function without the check that the bus is open: the caller
        must read this bus through it only while it is open."""
        pending = self.queue
        pop = pending.popleft

        def take() -> can.Message | None:
            return pop() if pending else None

        return take

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_if_open()
        # The filters were applied when the frame was sent: (frame, True).
        pending = self.queue
        if pending:
            return pending.popleft(), True
        if timeout is not None and timeout <= 0:
            return None, True
        waiter = self._waiter = threading.Event()
        try:
            # A send after this check sees the waiter (set above) and sets it.
            if not pending:
                waiter.wait(timeout)
        finally:
            self._waiter = None
        return (pending.popleft() if pending else None), True

    def fileno(self) -> int:
        raise NotImplementedError("an in-process bus has no file descriptor; poll it")

    def shutdown(self) -> None:
        super().shutdown()
        if self._open:
            self._open = False
            with _channels_lock:
                rest = tuple(bus for bus in _channels.get(self.channel_id, ()) if bus is not self)
                if rest:
                    _channels[self.channel_id] = rest
                else:
                    _channels.pop(self.channel_id, None)
