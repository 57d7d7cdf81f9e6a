"""A bidirectional bridge between two python-can buses that never loops.

Mixed setups (a real adapter on one side, the loopback fallback or another adapter on the
other) need every frame of one bus repeated on the other, once. python-can ships
``python -m can.bridge`` (a ``Notifier`` with a ``RedirectReader`` each way); it falls
short here: it forwards every frame it receives, so a bus that hands a sender its own
frames back (``receive_own_messages``, python-can's ``udp_multicast``, which always does)
sends each frame back where it came from, and with two such buses one frame circulates
forever; it forwards error frames as if they were data; it passes the received
``Message`` on unchanged, channel included (a SocketCAN bus bound to all links sends to
the link that channel names); a failed send stops that direction's ``Notifier`` while the
bridge keeps running; it counts nothing, knows neither this project's SPECs nor SIGTERM.

Echo handling, per side:

- A frame the bus marks as its own (``is_rx`` False: what SocketCAN, PCAN, Kvaser, gs_usb,
  ``virtual`` and ``loopback`` report for a sent frame they hand back) is never
  forwarded. ``loopback`` already drops the multicast echo of its own sends (by sender
  id) unless ``receive_own_messages=True``, and then marks it so; on those buses nothing
  more is needed, and identical frames from other nodes (a heartbeat) always go through.
- On any other interface the bridge cannot tell its own frame from a node's: it keeps a
  multiset of the frames (ID, flags, DLC, data) it sent into that side, each entry
  consumed by the first identical frame that comes back from that side, or expired after
  ``echo_window_s``. A genuine duplicate still goes through whenever the echo came back
  first (and the count is right either way); only a node's identical frame within the
  window, on a bus that did not echo after all, is taken for the echo. Entries that
  expire are counted (``echoes_missed``): non-zero means the side does not echo. A side
  that reports ``is_rx`` False once is known to mark its own frames and stops keeping the
  multiset.

Error frames are not forwarded (they describe one bus's physical layer, not a message);
they are counted. Remote frames are forwarded like data frames. A frame that cannot be
sent (a full transmit queue, an FD frame into a classic bus) is counted and logged, and
the bridge goes on; a bus that fails to receive stops the bridge with :class:`BridgeError`.

Loops the bridge cannot see are the topology's: two bridges between the same two buses,
or a chain that closes on itself, repeat every frame; keep the bridged buses a tree. A
bridge whose two SPECs name the same bus is refused.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from types import FrameType
from typing import Any

import can

from firmware.runtime.bus import LOOPBACK_INTERFACE, BusSpec, open_bus, parse_spec

log = logging.getLogger(__name__)

#: Interfaces whose own frames, when they come back at all, come back with ``is_rx``
#: False (python-can 4.6 sources: SocketCAN's MSG_DONTROUTE, PCAN's ECHO, Kvaser's
#: LOCAL_TXACK, gs_usb's echo id, virtual's queue check; loopback's sender id).
MARKS_OWN_FRAMES = frozenset(
    {"socketcan", "pcan", "kvaser", "gs_usb", "virtual", LOOPBACK_INTERFACE}
)

FrameKey = tuple[int, bool, bool, bool, bool, bool, int, bytes]


class BridgeError(Exception):
    """The bridge cannot run (same bus twice) or a bus failed while it ran; one line."""


@dataclass(frozen=True)
class BridgeTiming:
    """Time limits of a bridge, in seconds.

    :param echo_window_s: how long a frame sent into a side that may echo it without
        marking it waits for its echo; longer than the slowest echo, short against the
        period of any frame sent with identical content from both sides.
    :param send_timeout_s: how long a send may wait for room in a full transmit queue.
    :param poll_s: how often the forwarding threads look whether they should stop.
    """

    echo_window_s: float = 0.5
    send_timeout_s: float = 0.05
    poll_s: float = 0.1

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            number = isinstance(value, int | float) and not isinstance(value, bool)
            if not (number and 0 < value < float("inf")):
                raise ValueError(f"bridge {name}={value!r} must be a positive number of seconds")


@dataclass(frozen=True)
class BridgeConfig:
    """What :func:`open_bridge` opens: two SPECs (see :mod:`firmware.runtime.bus`).

    :param role: the scooter bus the bridged pair carries ("vehicle" or "io"): a bare
        ``loopback`` SPEC means that role's default group, and errors name it.
    """

    a: str | BusSpec
    b: str | BusSpec
    role: str = "vehicle"
    timing: BridgeTiming = field(default_factory=BridgeTiming)


@dataclass
class SideStats:
    """Counters of one side; ``forwarded`` and ``send_errors`` are of its frames sent
    into the other side. Each is written by that side's thread only, ``echoes_missed``
    under its echo guard's lock."""

    spec: str
    received: int = 0
    forwarded: int = 0
    echoes: int = 0
    error_frames: int = 0
    send_errors: int = 0
    echoes_missed: int = 0


@dataclass
class BridgeStats:
    a: SideStats
    b: SideStats
    elapsed_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        def side(name: str, s: SideStats) -> str:
            return (
                f"{name} {s.spec}: received {s.received}, forwarded {s.forwarded}, "
                f"echoes dropped {s.echoes}, error frames {s.error_frames}, "
                f"send errors {s.send_errors}, echoes missed {s.echoes_missed}"
            )

        return f"bridge ran {self.elapsed_s:.1f} s; {side('A', self.a)}; {side('B', self.b)}"


@dataclass
class BridgeSide:
    """One end of a bridge: an open bus, what to call it, and whether it marks the frames
    it hands back to their sender (``is_rx`` False)."""

    label: str
    bus: can.BusABC
    marks_own_frames: bool


def frame_key(msg: can.Message) -> FrameKey:
    """What makes two frames the same on the wire (not the timestamp or the channel)."""
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        msg.dlc,
        bytes(msg.data),
    )


class _EchoGuard:
    """The frames the bridge sent into one side, awaiting their echo (see the module)."""

    def __init__(self, track: bool, window_s: float, stats: SideStats) -> None:
        self._track = track
        self._window_s = window_s
        self._stats = stats
        self._lock = threading.Lock()
        self._deadlines: dict[FrameKey, deque[float]] = {}  # per key, oldest first
        self._order: deque[tuple[float, FrameKey]] = deque()  # all entries, oldest first

    def sent(self, key: FrameKey) -> None:
        """Called before the send: the echo can arrive before send() returns."""
        if not self._track:
            return
        now = time.monotonic()
        deadline = now + self._window_s
        with self._lock:
            if not self._track:  # learnt meanwhile: an entry now would only expire
                return
            self._expire(now)
            self._deadlines.setdefault(key, deque()).append(deadline)
            self._order.append((deadline, key))

    def unsent(self, key: FrameKey) -> None:
        """The send failed: no echo will come."""
        with self._lock:
            pending = self._deadlines.get(key)
            if pending:
                pending.pop()
                if not pending:
                    del self._deadlines[key]

    def is_echo(self, msg: can.Message) -> bool:
        if not msg.is_rx:
            if self._track:
                log.info("%s marks its own frames: it needs no echo list", self._stats.spec)
                with self._lock:
                    self._track = False
                    self._deadlines.clear()
                    self._order.clear()
            return True
        if not self._track:
            return False
        key = frame_key(msg)
        with self._lock:
            self._expire(time.monotonic())
            pending = self._deadlines.get(key)
            if not pending:
                return False
            pending.popleft()
            if not pending:
                del self._deadlines[key]
            return True

    def _expire(self, now: float) -> None:
        order = self._order
        while order and order[0][0] < now:
            deadline, key = order.popleft()
            pending = self._deadlines.get(key)
            # Entries consumed or unsent are gone from `pending` but not from `order`:
            # only an entry still at the front of its key's queue, as old, is left over.
            if pending and pending[0] <= deadline:
                pending.popleft()
                if not pending:
                    del self._deadlines[key]
                self._stats.echoes_missed += 1


class Bridge:
    """Forwards frames between two open buses, one thread each way, until stopped.

    Lifecycle: :meth:`start`, :meth:`request_stop`, :meth:`join`, then :meth:`close`, which
    shuts both buses down (:func:`run_bridge` does all four).
    """

    def __init__(self, a: BridgeSide, b: BridgeSide, timing: BridgeTiming | None = None) -> None:
        self.timing = timing or BridgeTiming()
        self.a, self.b = a, b
        self.stats = BridgeStats(SideStats(a.label), SideStats(b.label))
        # A side's guard holds what was sent *into* it; its own thread consumes the echoes.
        self._guards = {
            id(side): _EchoGuard(not side.marks_own_frames, self.timing.echo_window_s, stats)
            for side, stats in ((a, self.stats.a), (b, self.stats.b))
        }
        self._stop = threading.Event()
        self._failure: Exception | None = None
        self._threads: list[threading.Thread] = []
        self._started_at: float | None = None

    @property
    def stop_event(self) -> threading.Event:
        """Set when a stop is requested or a forwarding thread failed."""
        return self._stop

    def start(self) -> None:
        self._started_at = time.monotonic()
        for src, dst, src_stats in ((self.a, self.b, self.stats.a), (self.b, self.a, self.stats.b)):
            thread = threading.Thread(
                target=self._run_pump,
                args=(src, dst, src_stats),
                name=f"bridge {src.label} -> {dst.label}",
                daemon=True,  # a driver stuck in recv must not keep the process alive
            )
            thread.start()
            self._threads.append(thread)

    def request_stop(self) -> None:
        """Safe from any thread and from a signal handler."""
        self._stop.set()

    def join(self) -> BridgeStats:
        """Wait for both threads to stop (after :meth:`request_stop`).

        :raises BridgeError: if a bus failed to receive.
        """
        limit = self.timing.poll_s + self.timing.send_timeout_s + 1.0
        for thread in self._threads:
            thread.join(limit)
            if thread.is_alive():
                log.warning("%s did not stop within %.1f s; leaving it", thread.name, limit)
        if self._started_at is not None:
            self.stats.elapsed_s = time.monotonic() - self._started_at
        if isinstance(self._failure, BridgeError):
            raise self._failure
        if self._failure is not None:
            raise RuntimeError("a bridge thread failed") from self._failure
        return self.stats

    def close(self) -> None:
        for side in (self.a, self.b):
            side.bus.shutdown()

    def _run_pump(self, src: BridgeSide, dst: BridgeSide, stats: SideStats) -> None:
        try:
            self._pump(src, dst, stats)
        except Exception as error:  # kept for join(): a thread cannot raise to its caller
            self._failure = error
            self._stop.set()

    def _pump(self, src: BridgeSide, dst: BridgeSide, stats: SideStats) -> None:
        src_guard, dst_guard = self._guards[id(src)], self._guards[id(dst)]
        poll_s, send_timeout_s = self.timing.poll_s, self.timing.send_timeout_s
        stop = self._stop
        while not stop.is_set():
            try:
                msg = src.bus.recv(poll_s)
            except (can.CanError, OSError) as error:
                raise BridgeError(
                    f"bus {src.label} failed to receive: {' '.join(str(error).split())}; "
                    "check the adapter and the link, then restart the bridge"
                ) from error
            if msg is None:
                continue
            stats.received += 1
            if msg.is_error_frame:
                stats.error_frames += 1
                continue
            if src_guard.is_echo(msg):
                stats.echoes += 1
                continue
            # A fresh frame without the source's channel (SocketCAN bound to all links
            # would send to the link it names) and with is_rx at its default.
            out = can.Message(
                timestamp=msg.timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_fd=msg.is_fd,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
                dlc=msg.dlc,
                data=msg.data,
            )
            key = frame_key(out)
            dst_guard.sent(key)
            try:
                dst.bus.send(out, timeout=send_timeout_s)
            except can.CanError as error:
                dst_guard.unsent(key)
                stats.send_errors += 1
                log.log(
                    logging.WARNING if stats.send_errors == 1 else logging.DEBUG,
                    "could not forward 0x%X from %s to %s (%s); counting such frames and going on",
                    out.arbitration_id,
                    src.label,
                    dst.label,
                    " ".join(str(error).split()),
                )
                continue
            stats.forwarded += 1


def _bus_identity(bus: can.BusABC) -> tuple[str, str]:
    # channel_info names the group and port of a loopback bus, the channel of a virtual
    # or SocketCAN one: two buses with the same class and channel_info are one bus.
    return type(bus).__name__, str(bus.channel_info)


def open_bridge(config: BridgeConfig) -> Bridge:
    """Open both buses of ``config`` and build the (not yet started) bridge.

    :raises SpecError: a SPEC that does not parse.
    :raises BusOpenError: a bus that cannot be opened (bus.py's one-line message).
    :raises BridgeError: both SPECs name the same bus.
    """
    specs = [parse_spec(s) if isinstance(s, str) else s for s in (config.a, config.b)]
    sides: list[BridgeSide] = []
    try:
        for spec in specs:
            bus = open_bus(spec, config.role)
            sides.append(BridgeSide(str(spec), bus, spec.interface in MARKS_OWN_FRAMES))
        if _bus_identity(sides[0].bus) == _bus_identity(sides[1].bus):
            raise BridgeError(
                f"{specs[0]} and {specs[1]} are the same bus ({sides[0].bus.channel_info}): "
                "a bridge onto itself would repeat every frame forever; give two different "
                "buses (another channel, group or port)"
            )
    except BaseException:
        for side in sides:
            side.bus.shutdown()
        raise
    return Bridge(sides[0], sides[1], config.timing)


def run_bridge(
    config: BridgeConfig,
    duration_s: float | None = None,
    on_started: Callable[[Bridge], None] | None = None,
) -> BridgeStats:
    """Open, forward until ``duration_s`` has passed or SIGINT/SIGTERM (main thread only;
    a second signal raises KeyboardInterrupt), close, and log the counters.

    :raises BridgeError, BusOpenError, SpecError: see :func:`open_bridge`; and a bus that
        failed while the bridge ran.
    """
    if duration_s is not None and not 0 < duration_s < float("inf"):
        raise ValueError(f"bridge duration {duration_s!r} must be a positive number of seconds")
    bridge = open_bridge(config)
    previous: dict[int, Any] = {}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        # No logging here: the handler may interrupt the main thread inside logging.
        if bridge.stop_event.is_set():
            raise KeyboardInterrupt
        bridge.request_stop()

    try:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, on_signal)
        bridge.start()
        log.info("bridging %s <-> %s", bridge.a.label, bridge.b.label)
        if on_started is not None:
            on_started(bridge)
        bridge.stop_event.wait(duration_s)
    finally:
        bridge.request_stop()
        try:
            bridge.join()  # the buses must not be shut down under a running thread
        finally:
            for signum, handler in previous.items():
                with contextlib.suppress(ValueError, TypeError):
                    signal.signal(signum, handler)
            bridge.close()
            log.info("%s", bridge.stats.summary())
    return bridge.stats
