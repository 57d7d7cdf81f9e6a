"""The node's timers: periodic tasks, the heartbeat producer and consumer, the watchdogs.

Deadlines
    A task of period T started at t0 is due at t0 + T, t0 + 2T, ... (the first call one
    period after start, in both modes). When a deadline is found more than one period
    late, the task runs once and the skipped deadlines count as ``deadline_misses``. The
    heartbeat producer sends once at `start` (the CANopen boot-up) and then every period.
    A heartbeat consumer or watchdog lapses when ``now - last >= timeout``, counting from
    `start` for a node or frame never received, and fires once per lapse.

`Timers.run_due` fires what is due in one fixed order: heartbeat-consumer checks,
watchdogs, tasks by name, heartbeat producer (as CANopenNode's CO_process runs the NMT and
heartbeat services before the application's). The board's answers go to the outbox; the
node sends them when the step is over.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass

import can_db
from firmware.boards.base import VEHICLE, Board, Frame, NmtState
from firmware.runtime.clock import TIME_EPSILON_S
from firmware.runtime.stats import NodeStats
from firmware.runtime.transmit import Outbox

# A child of the node's logger: what a service logs, it logs for its node.
log = logging.getLogger("firmware.runtime.node.timers")

NMT_SIGNAL = "NMT_STATE"
JITTER_HISTORY = 100_000


@dataclass
class Periodic:
    """A task (or the heartbeat producer): due at anchor + index·period."""

    name: str
    period: float
    anchor: float = 0.0
    index: int = 1
    last_fire: float = 0.0

    @property
    def deadline(self) -> float:
        return self.anchor + self.index * self.period

    def rebase(self, now: float) -> None:
        self.anchor, self.index, self.last_fire = now, 1, now


@dataclass
class Lapse:
    """A heartbeat consumer entry or a watchdog: lapses `timeout` after the last good frame."""

    name: str
    timeout: float
    last: float = 0.0
    lapsed: bool = False

    @property
    def deadline(self) -> float:
        return self.last + self.timeout

    def rebase(self, now: float) -> None:
        self.last, self.lapsed = now, False


def positive(node: str, what: str, value: float) -> float:
    """`value` as seconds, refused unless finite and > 0."""
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"node {node}: {what} must be > 0 s, got {value!r}")
    return value


class Timers:
    """Every deadline of one node, and what runs when one comes.

    :param known_names: every message name of the node's databases (a watch must be one).
    :param roles: the node's bus roles (heartbeats need the vehicle bus).
    :param restart_counters: called with a message name when its watchdog lapses: a 4-bit
        counter cannot see a gap of 16 frames, so its check starts a new sequence.
    """

    def __init__(
        self,
        board: Board,
        outbox: Outbox,
        stats: NodeStats,
        known_names: Iterable[str],
        roles: Iterable[str],
        heartbeat_period_s: float | None,
        restart_counters: Callable[[str], None],
    ) -> None:
        self._board = board
        self._outbox = outbox
        self._stats = stats
        self._restart_counters = restart_counters
        node = board.node
        roles = set(roles)
        self.tasks = [Periodic(name, positive(node, f"task {name!r} period", p))
                      for name, p in sorted(board.tasks().items())]  # fmt: skip
        self.watches = self._build_watches(board.watches(), set(known_names), roles)
        self.consumers = self._build_consumers(board.heartbeats(), roles)
        # Heartbeat message name → its consumer entry.
        self.heartbeats = {can_db.heartbeat_name(c.name): c for c in self.consumers}
        self.producer: Periodic | None = None
        if heartbeat_period_s is not None and node in can_db.NODE_IDS:
            if VEHICLE in roles:
                period = positive(node, "heartbeat_period_s", heartbeat_period_s)
                self.producer = Periodic(can_db.heartbeat_name(node), period)
            else:
                log.debug("%s has no vehicle bus: no heartbeat", node)
        for task in self.tasks:
            stats.period_jitter[task.name] = deque(maxlen=JITTER_HISTORY)

    def _build_watches(
        self, watches: Mapping[str, float], known: set[str], roles: set[str]
    ) -> list[Lapse]:
        node = self._board.node
        out = []
        for name, timeout in sorted(watches.items()):
            if name not in known:
                raise ValueError(
                    f"node {node} watches {name!r}, which is in none of its "
                    f"buses' databases ({sorted(roles)}); fix the name in watches() "
                    "or give the node the bus that carries it"
                )
            out.append(Lapse(name, positive(node, f"watch {name!r} timeout", timeout)))
        return out

    def _build_consumers(self, heartbeats: Mapping[str, float], roles: set[str]) -> list[Lapse]:
        node = self._board.node
        if heartbeats and VEHICLE not in roles:
            raise ValueError(
                f"node {node} consumes heartbeats of {sorted(heartbeats)} but has "
                f"no {VEHICLE!r} bus to hear them on"
            )
        out = []
        for other, timeout in sorted(heartbeats.items()):
            can_db.heartbeat_name(other)  # raises with the list of known nodes
            if other == node:
                raise ValueError(
                    f"node {other} lists itself in heartbeats(): its own heartbeat is "
                    "never received, it would always count as lost"
                )
            out.append(Lapse(other, positive(node, f"heartbeat timeout of {other}", timeout)))
        return out

    def __iter__(self) -> Iterator[Periodic | Lapse]:
        yield from self.consumers
        yield from self.watches
        yield from self.tasks
        if self.producer is not None:
            yield self.producer

    def rebase(self, now: float) -> None:
        """Every timer starts afresh at `now` (start, a first or a backward tick)."""
        for timer in self:
            timer.rebase(now)

    def next_deadline(self) -> float | None:
        """The earliest pending deadline in node time, None when nothing is pending."""
        deadlines = [t.deadline for t in self if not getattr(t, "lapsed", False)]
        return min(deadlines) if deadlines else None

    def _take_periodic(self, timer: Periodic, now: float) -> bool:
        """True when `timer` is due at `now`; advances it past every deadline ≤ now."""
        if timer.deadline > now + TIME_EPSILON_S:
            return False
        skipped = math.floor((now + TIME_EPSILON_S - timer.deadline) / timer.period)
        timer.index += skipped + 1
        if skipped:
            self._stats.deadline_misses[timer.name] += skipped
        jitter = self._stats.period_jitter.get(timer.name)
        if jitter is not None:
            jitter.append((now - timer.last_fire) - timer.period)
        timer.last_fire = now
        return True

    def run_due(self, now: float, each: Callable[[], None] | None = None) -> None:
        """Fire what is due at `now`, in the fixed order of the module docstring; `each`
        (the node's send, in real time) is called after every handler that fired."""
        board, outbox = self._board, self._outbox

        def put(frames: Iterable[Frame] | None) -> None:
            outbox.put(frames)
            if each is not None:
                each()

        for entry in self.consumers:
            if not entry.lapsed and entry.deadline <= now + TIME_EPSILON_S:
                entry.lapsed = True
                log.info("%s: no heartbeat from %s for %.3f s", self, entry.name, entry.timeout)
                put(board.on_node_lost(entry.name, now))
        for watch in self.watches:
            if not watch.lapsed and watch.deadline <= now + TIME_EPSILON_S:
                watch.lapsed = True
                self._restart_counters(watch.name)
                log.debug("%s: no good %s for %.3f s", self, watch.name, watch.timeout)
                put(board.on_timeout(watch.name, now))
        for task in self.tasks:
            if self._take_periodic(task, now):
                self._stats.task_runs[task.name] += 1
                put(board.on_task(task.name, now))
        if self.producer is not None and self._take_periodic(self.producer, now):
            self.send_heartbeat(board.nmt)
            if each is not None:
                each()

    def send_heartbeat(self, state: NmtState) -> None:
        """Queue one heartbeat saying `state` (no-op without a producer)."""
        if self.producer is not None:
            self._outbox.put([Frame(VEHICLE, self.producer.name, {NMT_SIGNAL: int(state)})])

    def heard(self, watches: tuple[Lapse, ...], consumer: Lapse | None, now: float) -> None:
        """A good frame fed these watchdogs and this heartbeat consumer entry at `now`."""
        for watch in watches:
            watch.last, watch.lapsed = now, False
        if consumer is not None:
            consumer.last = now
            if consumer.lapsed:
                consumer.lapsed = False
                log.info("%s: heartbeat of %s is back", self, consumer.name)
                self._outbox.put(self._board.on_node_back(consumer.name, now))

    def __repr__(self) -> str:
        return f"Node({self._board.node})"
