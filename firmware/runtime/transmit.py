"""Transmit: the outbox, encoding with the E2E rolling counters, bursts, send failures.

Board handlers never send: what one returns goes into the node's `Outbox` as one batch,
and the node hands the outbox to `Transmitter.send` once the step that called the
handlers is over (see `firmware.runtime.node`). A batch goes out bus by bus, the buses in
the order of their first frame: a bus's frames are encoded frame by frame, the rolling
counter filled where the board left it out, and sent together, in one `send_burst` where
the bus has one (the loopback fallback), else one `send` each, before the next bus's are
encoded.

A send that raises is counted (``send_errors``) and logged once until a send on that bus
succeeds again; sends failing without one success for `SEND_FAILURE_LOST_S` (and at least
`SEND_FAILURE_LOST_COUNT` of them) lose the bus as "no ACK" (`firmware.runtime.supervision`),
and the first good send brings it back. Frames for a bus that failed outright are dropped
and counted (``dropped_bus_lost``) until it is reopened.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

import can

from can_db.codec import Codec
from can_db.e2e import RollingCounter
from firmware.boards.base import Frame
from firmware.runtime.stats import NodeStats

if TYPE_CHECKING:  # the supervision needs the transmitter's outbox in turn
    from firmware.runtime.routing import MessageInfo
    from firmware.runtime.supervision import BusSupervisor

# A child of the node's logger: what a service logs, it logs for its node.
log = logging.getLogger("firmware.runtime.node.transmit")

# What a backend raises for a bus that stopped working; anything else is a bug.
BUS_ERRORS = (can.CanError, OSError)
# Sends failing without one success for this long (and at least this many) lose the bus:
# one failure is a full queue for a moment, a tenth of a second of them is no ACK.
SEND_FAILURE_LOST_S = 0.1
SEND_FAILURE_LOST_COUNT = 3


def one_line(error: BaseException) -> str:
    """The error's text on one line, with its cause's: python-can's wrappers ("Could not
    read from serial device") leave the OS's reason to the chained exception."""
    text = str(error) or type(error).__name__
    cause = error.__cause__
    if cause is not None and str(cause) and str(cause) not in text:
        text += f" ({cause})"
    return " ".join(text.split())


class Outbox:
    """What the board's handlers returned and the node has not sent yet, batch by batch."""

    def __init__(self) -> None:
        self.batches: deque[list[Frame]] = deque()

    def put(self, frames: Iterable[Frame] | None) -> None:
        """One handler's answer (None is taken as nothing)."""
        if frames:
            self.batches.append(list(frames))

    def __bool__(self) -> bool:
        return bool(self.batches)


class Transmitter:
    """Encodes and sends the node's frames on its buses."""

    def __init__(
        self,
        node: str,
        buses: dict[str, can.BusABC],
        codecs: Mapping[str, Codec],
        info: Mapping[tuple[str, str], MessageInfo],
        stats: NodeStats,
        supervisor: BusSupervisor,
    ) -> None:
        self._node = node
        self._name = f"Node({node})"  # for the log, as the node names itself
        self._buses = buses  # the routing's: a reopened bus replaces its entry
        self._codecs = codecs
        self._info = info
        self._stats = stats
        self._supervisor = supervisor
        self._tx_counters: dict[tuple[str, str], RollingCounter] = {}
        # Per role: (wall time of the first failure, failures) since the last good send.
        self._send_failing: dict[str, tuple[float, int]] = {}
        self._encode_failed: set[tuple[str, str]] = set()

    def send(self, frames: list[Frame]) -> list[Frame]:
        """Encode one batch and send it, the frames of each bus together (module
        docstring). Returns the frames that could be encoded, sent or not."""
        by_bus: dict[str, list[Frame]] = {}
        for frame in frames:
            by_bus.setdefault(frame.bus, []).append(frame)
        encoded = []
        # A bus's frames leave before the next bus's are encoded: a wheel's drive is not
        # held back by the status frames it returns behind it.
        for role, on_bus in by_bus.items():
            batch = []
            for frame in on_bus:
                msg = self._encode(frame)
                if msg is not None:
                    batch.append((frame.name, msg))
                    encoded.append(frame)
            if batch:
                self._transmit(role, batch)
        return encoded

    # -- encoding -------------------------------------------------------------------------

    def _encode_error(self, frame: Frame, kind: str, problem: str) -> None:
        self._stats.encode_errors[frame.name] += 1
        # Once per message and kind of problem: a board bug repeats every period and
        # would flood the log, but a second, different bug must still be seen.
        key = (frame.name, kind)
        level = logging.DEBUG if key in self._encode_failed else logging.ERROR
        self._encode_failed.add(key)
        log.log(level, "%s: frame not sent: %s", self._name, problem)

    def _encode(self, frame: Frame) -> can.Message | None:
        key = (frame.bus, frame.name)
        info = self._info.get(key)
        if info is None:
            self._refuse_unknown(frame)
            return None
        signals: Mapping[str, object] = frame.signals
        given = signals.keys()
        if given != info.without_counter and given != info.required:
            extra = given - info.signals
            missing = info.required - given - {info.counter}
            if extra or missing:
                self._encode_error(
                    frame,
                    "signals",
                    f"{frame.name} from {self._node}: "
                    + (f"unknown signal(s) {sorted(extra)} " if extra else "")
                    + (f"missing signal(s) {sorted(missing)} " if missing else "")
                    + "(see codec.defaults(name) for a complete set)",
                )
                return None
        counter = None
        if info.counter is not None:
            counter = self._tx_counters.get(key)
            if counter is None:
                counter = self._tx_counters[key] = RollingCounter(info.counter_bits)
            if info.counter not in given:
                signals = {**signals, info.counter: counter.value}
        try:
            msg = self._codecs[frame.bus].encode(frame.name, signals)
        except (ValueError, TypeError) as error:
            self._encode_error(frame, "value", str(error))
            return None
        if counter is not None:
            # Only now: a frame that failed to encode must not leave a gap. A counter the
            # board gave (a tick's) is followed, so that a frame without one (a last
            # zero-torque command) comes next in the sequence, not as a gap.
            counter.follow(int(signals[info.counter]))  # type: ignore[call-overload]
        return msg

    def _refuse_unknown(self, frame: Frame) -> None:
        """Log a frame for a bus this node lacks, or with a name its bus's database lacks."""
        if frame.bus not in self._buses:
            self._encode_error(
                frame,
                "bus",
                f"{frame.name} is for bus {frame.bus!r} but this node has only "
                f"{sorted(self._buses)}: give the node that bus or fix Frame.bus",
            )
        else:
            self._encode_error(
                frame,
                "name",
                f"{frame.name} is not a message of the {frame.bus} database; "
                "check the name against the DBC",
            )

    # -- sending --------------------------------------------------------------------------

    def _transmit(self, role: str, batch: list[tuple[str, can.Message]]) -> None:
        """Send (name, frame) pairs on one bus, in order: in one `send_burst` where the bus
        has one (the loopback fallback: one datagram, one wake-up of each receiver), else
        one `send` each."""
        stats = self._stats
        if self._supervisor.failed(role):
            for name, _ in batch:  # no bus object to send on until reopened
                stats.dropped_bus_lost[name] += 1
            return
        bus = self._buses[role]
        send_burst = getattr(bus, "send_burst", None) if len(batch) > 1 else None
        if send_burst is not None:
            try:
                send_burst([msg for _, msg in batch])
            except BUS_ERRORS as error:
                self._send_failed(role, [name for name, _ in batch], error)
                return
            sent = batch
        else:
            sent = []
            for name, msg in batch:
                try:
                    bus.send(msg)
                except BUS_ERRORS as error:
                    self._send_failed(role, [name], error)
                    continue
                sent.append((name, msg))
            if not sent:
                return
        if role in self._send_failing:
            first, count = self._send_failing.pop(role)
            log.info(
                "%s: sending on the %s bus works again, after %s failed in %.2f s",
                self._name,
                role,
                f"{count} send" + ("s" if count != 1 else ""),
                self._supervisor.wall() - first,
            )
            self._supervisor.sent_again(role)
        for name, _ in sent:
            stats.frames_tx[name] += 1

    def _send_failed(self, role: str, names: list[str], error: Exception) -> None:
        for name in names:
            self._stats.send_errors[name] += 1
        now = self._supervisor.wall()
        first, count = self._send_failing.get(role, (now, 0))
        self._send_failing[role] = (first, count + 1)
        if count == 0:
            log.warning(
                "%s: cannot send %s on the %s bus (%s); counting further failures "
                "silently until a send succeeds",
                self._name,
                "+".join(names),
                role,
                error,
            )
        if count + 1 >= SEND_FAILURE_LOST_COUNT and now - first >= SEND_FAILURE_LOST_S:
            cause = f"{count + 1} sends failed in {now - first:.2f} s, the last: {one_line(error)}"
            self._supervisor.no_ack(role, cause)
