"""The emulated dsPIC runtime: one `Board` bound to its CAN buses.

A `Node` owns everything a board must not touch (`firmware.boards.base`): the clock, the
codecs, the event loop, the periodic tasks, the heartbeat producer and consumer and the
command watchdogs. It decodes and checks every frame before the board sees it and encodes
what the board returns, filling the rolling counter when the board leaves it out.

Receive path
    A frame is decoded with the codec of the bus it came on (where one bus object serves
    both roles, with whichever database defines its ID), but only when this board
    receives it: its DBC message lists the board's node as a receiver (of the message or
    of any signal), or it is the heartbeat of a node in `Board.heartbeats`, a frame of
    `Board.watches` or a name of `Board.listens`. Which IDs those are is worked out once,
    at construction, so a frame meant for other boards costs a dictionary look-up and is
    counted as ``ignored_foreign``, as are frames with IDs in neither database. Frames
    whose DBC sender is this board (the multicast echo, a bus looped back by mistake) are
    counted as ``ignored_own`` and dropped. Every received frame reaches `Board.on_frame`
    as a `Received`: ``fault`` is the codec's check reason ("length", "crc", "range",
    "choice") or "repeated" (same rolling counter twice), ``lost`` the frames missing
    before it by its rolling counter. A frame that fails the codec's check comes with no
    signals at all, so that corrupt values cannot be used by mistake; a "repeated" one
    keeps its (intact but stale) values. Every message with a ``*_COUNTER`` signal is
    counter-checked, not only the CRC-protected ones: a counter without CRC (MASTER_STATUS)
    still tells stale from fresh.

Time
    `Mode.REALTIME`: ``now = clock() - t0`` with t0 taken at `start`. `Mode.LOCKSTEP`:
    ``now = TICK * TICK_PERIOD_US * 1e-6`` of the latest good PLANT_TICK on the io bus
    (for the PLANT itself: of the latest PLANT_TICK it sent). Nothing runs between ticks;
    when a tick arrives, every due deadline runs once at the tick's time before the tick
    frame is handed to the board, in this order: heartbeat-consumer checks, watchdogs,
    tasks by name, heartbeat producer. The first tick re-anchors every timer at its time,
    so a node that joins a running plant does not see a burst of stale deadlines.

Deadlines
    A task of period T started at t0 is due at t0 + T, t0 + 2T, ... (the first call one
    period after start, in both modes). When a deadline is found more than one period
    late, the task runs once and the skipped deadlines count as ``deadline_misses``. The
    heartbeat producer sends once at `start` (the CANopen boot-up) and then every period.
    A heartbeat consumer or watchdog lapses when ``now - last >= timeout``, counting from
    `start` for a node or frame never received, and fires once per lapse.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import queue
import select
import signal
import socket
import threading
import time
from collections import Counter, defaultdict, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from types import FrameType
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

import can_db
from can_db.codec import CRC_SUFFIX, Codec, CounterCheck, CounterStatus, RollingCounter
from firmware.boards.base import IO, VEHICLE, Board, Frame, Mode, NmtState, Received

log = logging.getLogger(__name__)

TICK_FRAME = "PLANT_TICK"
PLANT_NODE = "PLANT"
NMT_SIGNAL = "NMT_STATE"
REASON_REPEATED = "repeated"
# Buses are read io first: a tick must advance time before the vehicle frames queued with
# it are handled (this fixes the order in `Node.drain`, hence in the LockstepScheduler).
ROLE_ORDER: tuple[str, ...] = (IO, VEHICLE)

JITTER_HISTORY = 100_000
# Deadlines are anchor + n·T while plant time is TICK·TICK_PERIOD_US·1e-6: the two roundings
# differ by ~1e-17 s, which must not push a deadline one tick late.
TIME_EPSILON_S = 1e-9
MAX_WAIT_S = 0.05  # longest single wait, so that an external stop Event is seen promptly
POLL_SLICE_S = 0.001  # how often buses without a file descriptor are polled
MAX_FRAMES_PER_POLL = 1000  # per bus: a flooded bus must not starve the timers


@dataclass
class NodeStats:
    """What a node counted since construction. Counters are keyed by message name."""

    frames_rx: Counter[str] = field(default_factory=Counter)
    frames_tx: Counter[str] = field(default_factory=Counter)
    bad: defaultdict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    lost: Counter[str] = field(default_factory=Counter)
    send_errors: Counter[str] = field(default_factory=Counter)
    encode_errors: Counter[str] = field(default_factory=Counter)
    task_runs: Counter[str] = field(default_factory=Counter)
    # Keyed by task name, or by the heartbeat message name for the producer.
    deadline_misses: Counter[str] = field(default_factory=Counter)
    # Per task: actual − nominal period [s] of each call, for jitter percentiles.
    period_jitter: dict[str, deque[float]] = field(default_factory=dict)
    ignored_own: int = 0
    ignored_foreign: int = 0
    error_frames: int = 0

    def bad_by_reason(self) -> Counter[str]:
        """Bad frames summed over message names, by reason."""
        total: Counter[str] = Counter()
        for reasons in self.bad.values():
            total.update(reasons)
        return total

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (jitter as count and p99 of |jitter|, not the samples)."""

        def p99(samples: deque[float]) -> float | None:
            if not samples:
                return None
            ordered = sorted(abs(x) for x in samples)
            return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]

        return {
            "frames_rx": dict(self.frames_rx),
            "frames_tx": dict(self.frames_tx),
            "bad": {name: dict(reasons) for name, reasons in self.bad.items()},
            "lost": dict(self.lost),
            "send_errors": dict(self.send_errors),
            "encode_errors": dict(self.encode_errors),
            "task_runs": dict(self.task_runs),
            "deadline_misses": dict(self.deadline_misses),
            "period_jitter_p99_s": {k: p99(v) for k, v in self.period_jitter.items()},
            "ignored_own": self.ignored_own,
            "ignored_foreign": self.ignored_foreign,
            "error_frames": self.error_frames,
        }


@dataclass
class _Periodic:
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
class _Lapse:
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


@dataclass(frozen=True)
class _MessageInfo:
    """What the node needs per message, looked up once instead of per frame."""

    signals: frozenset[str]
    required: frozenset[str]  # what encode needs: all but the CRC
    counter: str | None
    counter_bits: int
    own: bool  # this board is the DBC sender
    # required minus the counter: what a board gives when the runtime fills the counter.
    without_counter: frozenset[str] = frozenset()


@dataclass(frozen=True, slots=True)
class _RxEntry:
    """How the node handles one arbitration ID of one bus object, decided at construction."""

    role: str
    name: str
    codec: Codec
    info: _MessageInfo
    key: tuple[str, str]  # (role, name)
    own: bool  # this board sent it: counted as ignored_own, never decoded
    tick: bool  # lock-step and the io bus's PLANT_TICK: it sets the node's time
    watches: tuple[_Lapse, ...] = ()  # the watchdogs a good frame of it feeds
    consumer: _Lapse | None = None  # the heartbeat consumer entry it feeds


@dataclass(frozen=True)
class _Route:
    """One bus object and the roles (with codecs) it carries, in ROLE_ORDER."""

    bus: can.BusABC
    roles: tuple[tuple[str, Codec], ...]
    selectable: bool
    # Standard-frame ID → what to do with it: the frames this board sends (to count and
    # drop) and the ones it receives (to decode). Any other ID is foreign.
    rx: dict[int, _RxEntry] = field(default_factory=dict)
    # The next queued frame or None, without waiting: `bus.recv(0)` or its fast path.
    take: Callable[[], can.Message | None] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "take", _nonblocking_receiver(self.bus))


@functools.cache
def _default_codec(role: str) -> Codec:
    """The project's codec of `role`, one per process: a codec is stateless apart from its
    tables (and the databases are cached too), so every node may share it."""
    if role == VEHICLE:
        return Codec(can_db.load_vehicle())
    if role == IO:
        return Codec(can_db.load_io())
    raise ValueError(f"unknown bus role {role!r}: use {VEHICLE!r} or {IO!r}, or pass its codec")


def _nonblocking_receiver(bus: can.BusABC) -> Callable[[], can.Message | None]:
    """What `bus.recv(0)` returns, as a function.

    A python-can `VirtualBus` (exactly that class, no filters set, an unbounded receive
    queue) has every frame sent on its channel already copied into its own `queue.Queue`
    (see `firmware.runtime.scheduler`); `recv(0)` would take it from there through
    `BusABC.recv`'s timeout loop, filter check and `Queue.get`'s lock and condition
    variables, which together cost more than decoding the frame. So the frame is popped
    straight off the queue's deque: appending (the senders' `Queue.put`, in any thread)
    and popping from the other end are thread-safe on a deque, nothing waits for room in
    an unbounded queue, and the node is its bus's only reader (the same thread's `recv`
    in `Node._wait` does not overlap this). Any other bus is asked with `recv(0)`.
    """
    rx_queue = getattr(bus, "queue", None)
    if (
        type(bus) is VirtualBus
        and not bus.filters
        and isinstance(rx_queue, queue.Queue)
        and rx_queue.maxsize <= 0
    ):
        pending = rx_queue.queue
        pop = pending.popleft

        def take() -> can.Message | None:
            return pop() if pending else None

        return take
    return partial(bus.recv, 0)


def _fileno(bus: can.BusABC) -> int:
    try:
        return bus.fileno()
    except (NotImplementedError, OSError, AttributeError):
        return -1


class Node:
    """One board on its buses: the emulated dsPIC runtime (see the module docstring).

    :param board: the board's logic; its `tasks`, `watches` and `heartbeats` are read here.
    :param buses: role ("vehicle", "io") → opened bus; the same object under both roles
        where one physical bus carries both databases. The node shuts them down in
        `stop_node`.
    :param mode: `Mode.REALTIME` (wall clock) or `Mode.LOCKSTEP` (the plant's tick).
    :param codecs: role → codec; missing roles get the project's DBC for that role.
    :param heartbeat_period_s: heartbeat producer period; None for no heartbeat.
    :param clock: monotonic seconds, for real time (tests pass a fake one).
    """

    def __init__(
        self,
        board: Board,
        buses: Mapping[str, can.BusABC],
        mode: Mode,
        codecs: Mapping[str, Codec] | None = None,
        heartbeat_period_s: float | None = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not board.node:
            raise ValueError(
                f"{type(board).__name__}.node is empty: set it to the board's DBC node name "
                f"({', '.join([*can_db.NODE_IDS, PLANT_NODE])})"
            )
        if not buses:
            raise ValueError(f"node {board.node} needs at least one bus (roles {VEHICLE}, {IO})")
        unknown = set(buses) - set(ROLE_ORDER)
        if unknown:
            raise ValueError(
                f"node {board.node}: unknown bus role(s) {sorted(unknown)}; use {list(ROLE_ORDER)}"
            )
        self.board = board
        self.mode = Mode(mode)
        self.stats = NodeStats()
        self._clock = clock
        self._buses: dict[str, can.BusABC] = {r: buses[r] for r in ROLE_ORDER if r in buses}
        given = dict(codecs or {})
        self._codecs: dict[str, Codec] = {
            role: given[role] if role in given else _default_codec(role) for role in self._buses
        }
        known_nodes = {n.name for codec in self._codecs.values() for n in codec.db.nodes}
        if board.node not in known_nodes:
            raise ValueError(
                f"{type(board).__name__}.node = {board.node!r} is no node of its buses' "
                f"databases ({sorted(known_nodes)}): its own frames would not be recognised"
            )
        self._routes = self._build_routes()
        self._info: dict[tuple[str, str], _MessageInfo] = {
            (role, name): self._message_info(codec, name)
            for role, codec in self._codecs.items()
            for name in codec.names
        }
        self._tx_counters: dict[tuple[str, str], RollingCounter] = {}
        self._rx_counters: dict[tuple[str, str], CounterCheck] = {}
        self._send_failing: dict[str, bool] = dict.fromkeys(self._buses, False)
        self._encode_failed: set[tuple[str, str]] = set()

        if self.mode is Mode.LOCKSTEP and IO not in self._buses:
            raise ValueError(
                f"node {board.node} is in lock-step but has no {IO!r} bus, so no PLANT_TICK "
                f"and no clock: give it the io bus (the same bus object as {VEHICLE!r} "
                "where one bus carries both databases)"
            )
        self._tasks = [_Periodic(name, self._positive(f"task {name!r} period", p))
                       for name, p in sorted(board.tasks().items())]  # fmt: skip
        self._watches = self._build_watches(board.watches())
        self._consumers = self._build_consumers(board.heartbeats())
        self._heartbeat_by_name = {can_db.heartbeat_name(c.name): c for c in self._consumers}
        self._listened = self._build_listened(board.listens())
        for route in self._routes:
            route.rx.update(self._build_rx(route))
        self._producer: _Periodic | None = None
        if heartbeat_period_s is not None and board.node in can_db.NODE_IDS:
            if VEHICLE in self._buses:
                name = can_db.heartbeat_name(board.node)
                period = self._positive("heartbeat_period_s", heartbeat_period_s)
                self._producer = _Periodic(name, period)
            else:
                log.debug("%s has no vehicle bus: no heartbeat", board.node)
        for task in self._tasks:
            self.stats.period_jitter[task.name] = deque(maxlen=JITTER_HISTORY)

        self._t0 = clock()
        self._lockstep_now = 0.0
        self._ticked = False  # lock-step: a first tick has set the time
        self._advancing = False
        self._target: float | None = None
        self._started = False
        self._stopped = False
        self._stop_requested = threading.Event()
        # Lets request_stop (another thread, a signal handler) wake the select at once.
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._previous_handlers: dict[int, Any] = {}

    # -- construction helpers ---------------------------------------------------------

    def _positive(self, what: str, value: float) -> float:
        value = float(value)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"node {self.board.node}: {what} must be > 0 s, got {value!r}")
        return value

    def _build_routes(self) -> list[_Route]:
        routes: list[_Route] = []
        for role, bus in self._buses.items():
            for index, route in enumerate(routes):
                if route.bus is bus:
                    roles = (*route.roles, (role, self._codecs[role]))
                    routes[index] = _Route(bus, roles, route.selectable)
                    break
            else:
                routes.append(_Route(bus, ((role, self._codecs[role]),), _fileno(bus) >= 0))
        return routes

    def _message_info(self, codec: Codec, name: str) -> _MessageInfo:
        message = codec.message(name)
        names = frozenset(s.name for s in message.signals)
        protected = codec.is_protected(name)
        crc = {s.name for s in message.signals if protected and s.name.endswith(CRC_SUFFIX)}
        counter = codec.counter_signal(name)
        bits = message.get_signal_by_name(counter).length if counter else 0
        required = names - crc
        return _MessageInfo(
            names,
            required,
            counter,
            bits,
            self.board.node in message.senders,
            required - {counter},
        )

    def _build_listened(self, listens: Iterable[str]) -> frozenset[tuple[str, str]]:
        """The (role, name) this board receives: the messages whose DBC receivers (of the
        message or of any signal) include it, the heartbeats it consumes, what it watches
        and what `Board.listens` asks for beyond that."""
        if isinstance(listens, str):
            raise TypeError(
                f"{type(self.board).__name__}.listens() returned the string {listens!r}; "
                "return a set of message names"
            )
        node = self.board.node
        listened = {
            (role, message.name)
            for role, codec in self._codecs.items()
            for message in codec.db.messages
            if node in message.receivers or any(node in s.receivers for s in message.signals)
        }
        if VEHICLE in self._codecs:
            listened.update((VEHICLE, name) for name in self._heartbeat_by_name)
        extra = set(listens)
        unknown = {n for n in extra if not any((role, n) in self._info for role in self._codecs)}
        if unknown:
            raise ValueError(
                f"node {self.board.node} listens to {sorted(unknown)}, in none of its buses' "
                f"databases ({sorted(self._buses)}); fix the name in listens() or give the "
                "node the bus that carries it"
            )
        extra.update(watch.name for watch in self._watches)
        listened.update(
            (role, n) for n in extra for role in self._codecs if (role, n) in self._info
        )
        return frozenset(listened)

    def _build_rx(self, route: _Route) -> dict[int, _RxEntry]:
        """The receive table of one bus object: an ID goes to the first of its roles (in
        ROLE_ORDER) whose database defines it, as `Codec.name_of` would find it."""
        table: dict[int, _RxEntry] = {}
        claimed: set[int] = set()
        for role, codec in route.roles:
            for message in codec.db.messages:
                if message.is_extended_frame or message.frame_id in claimed:
                    continue
                claimed.add(message.frame_id)
                key = (role, message.name)
                info = self._info[key]
                if not info.own and key not in self._listened:
                    continue  # foreign to this board, though its database defines it
                table[message.frame_id] = _RxEntry(
                    role=role,
                    name=message.name,
                    codec=codec,
                    info=info,
                    key=key,
                    own=info.own,
                    tick=self.mode is Mode.LOCKSTEP and role == IO and message.name == TICK_FRAME,
                    watches=tuple(w for w in self._watches if w.name == message.name),
                    consumer=self._heartbeat_by_name.get(message.name) if role == VEHICLE else None,
                )
        return table

    def _build_watches(self, watches: Mapping[str, float]) -> list[_Lapse]:
        known = {name for _, name in self._info}
        out = []
        for name, timeout in sorted(watches.items()):
            if name not in known:
                raise ValueError(
                    f"node {self.board.node} watches {name!r}, which is in none of its "
                    f"buses' databases ({sorted(self._buses)}); fix the name in watches() "
                    "or give the node the bus that carries it"
                )
            out.append(_Lapse(name, self._positive(f"watch {name!r} timeout", timeout)))
        return out

    def _build_consumers(self, heartbeats: Mapping[str, float]) -> list[_Lapse]:
        if heartbeats and VEHICLE not in self._buses:
            raise ValueError(
                f"node {self.board.node} consumes heartbeats of {sorted(heartbeats)} but has "
                f"no {VEHICLE!r} bus to hear them on"
            )
        out = []
        for node, timeout in sorted(heartbeats.items()):
            can_db.heartbeat_name(node)  # raises with the list of known nodes
            if node == self.board.node:
                raise ValueError(
                    f"node {node} lists itself in heartbeats(): its own heartbeat is "
                    "never received, it would always count as lost"
                )
            out.append(_Lapse(node, self._positive(f"heartbeat timeout of {node}", timeout)))
        return out

    # -- time ---------------------------------------------------------------------------

    @property
    def now(self) -> float:
        """Seconds: since `start` (real time), or the plant's time (lock-step)."""
        if self.mode is Mode.LOCKSTEP:
            return self._lockstep_now
        return self._clock() - self._t0

    @property
    def started(self) -> bool:
        return self._started

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def buses(self) -> Mapping[str, can.BusABC]:
        return dict(self._buses)

    def _timers(self) -> Iterable[_Periodic | _Lapse]:
        yield from self._consumers
        yield from self._watches
        yield from self._tasks
        if self._producer is not None:
            yield self._producer

    def _rebase(self, now: float) -> None:
        for timer in self._timers():
            timer.rebase(now)

    def next_deadline(self) -> float | None:
        """The earliest pending deadline in node time, None when nothing is pending."""
        deadlines = [t.deadline for t in self._timers() if not getattr(t, "lapsed", False)]
        return min(deadlines) if deadlines else None

    def _set_lockstep_time(self, now: float) -> None:
        """Advance plant time to `now` and run what is due; re-entrant calls only queue."""
        self._target = now if self._target is None else max(self._target, now)
        if self._advancing:
            return  # the PLANT sent a tick from a timer handler: the loop below takes it
        self._advancing = True
        try:
            while self._target is not None:
                target, self._target = self._target, None
                if not self._ticked:
                    self._ticked = True
                    self._lockstep_now = target
                    self._rebase(target)
                    log.debug("%s: first tick at %.6f s, timers anchored there", self, target)
                    continue
                if target < self._lockstep_now - TIME_EPSILON_S:
                    log.warning(
                        "%s: plant time went back from %.6f s to %.6f s (plant restarted?); "
                        "restarting the node's timers from there",
                        self,
                        self._lockstep_now,
                        target,
                    )
                    self._lockstep_now = target
                    self._rebase(target)
                    continue
                self._lockstep_now = max(self._lockstep_now, target)
                self._run_due(self._lockstep_now)
        finally:
            self._advancing = False

    # -- timers -------------------------------------------------------------------------

    def _take_periodic(self, timer: _Periodic, now: float) -> bool:
        """True when `timer` is due at `now`; advances it past every deadline ≤ now."""
        if timer.deadline > now + TIME_EPSILON_S:
            return False
        skipped = math.floor((now + TIME_EPSILON_S - timer.deadline) / timer.period)
        timer.index += skipped + 1
        if skipped:
            self.stats.deadline_misses[timer.name] += skipped
        jitter = self.stats.period_jitter.get(timer.name)
        if jitter is not None:
            jitter.append((now - timer.last_fire) - timer.period)
        timer.last_fire = now
        return True

    def _run_due(self, now: float) -> None:
        """Fire what is due at `now`, in the documented fixed order."""
        for entry in self._consumers:
            if not entry.lapsed and entry.deadline <= now + TIME_EPSILON_S:
                entry.lapsed = True
                log.info("%s: no heartbeat from %s for %.3f s", self, entry.name, entry.timeout)
                self._emit(self.board.on_node_lost(entry.name, now))
        for watch in self._watches:
            if not watch.lapsed and watch.deadline <= now + TIME_EPSILON_S:
                watch.lapsed = True
                # A 4-bit counter cannot see a gap of 16 frames: start a new sequence.
                for (_, name), check in self._rx_counters.items():
                    if name == watch.name:
                        check.reset()
                log.debug("%s: no good %s for %.3f s", self, watch.name, watch.timeout)
                self._emit(self.board.on_timeout(watch.name, now))
        for task in self._tasks:
            if self._take_periodic(task, now):
                self.stats.task_runs[task.name] += 1
                self._emit(self.board.on_task(task.name, now))
        if self._producer is not None and self._take_periodic(self._producer, now):
            self._send_heartbeat(self.board.nmt)

    def _send_heartbeat(self, state: NmtState) -> None:
        assert self._producer is not None
        self._emit([Frame(VEHICLE, self._producer.name, {NMT_SIGNAL: int(state)})])

    # -- send path ----------------------------------------------------------------------

    def _encode_error(self, frame: Frame, kind: str, problem: str) -> None:
        self.stats.encode_errors[frame.name] += 1
        # Once per message and kind of problem: a board bug repeats every period and
        # would flood the log, but a second, different bug must still be seen.
        key = (frame.name, kind)
        level = logging.DEBUG if key in self._encode_failed else logging.ERROR
        self._encode_failed.add(key)
        log.log(level, "%s: frame not sent: %s", self, problem)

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
                    f"{frame.name} from {self.board.node}: "
                    + (f"unknown signal(s) {sorted(extra)} " if extra else "")
                    + (f"missing signal(s) {sorted(missing)} " if missing else "")
                    + "(see codec.defaults(name) for a complete set)",
                )
                return None
        counter = None
        if info.counter is not None and info.counter not in given:
            counter = self._tx_counters.get(key)
            if counter is None:
                counter = self._tx_counters[key] = RollingCounter(info.counter_bits)
            signals = {**signals, info.counter: counter.value}
        try:
            msg = self._codecs[frame.bus].encode(frame.name, signals)
        except (ValueError, TypeError) as error:
            self._encode_error(frame, "value", str(error))
            return None
        if counter is not None:
            counter.next()  # only now: a frame that failed to encode must not leave a gap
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

    def _transmit(self, role: str, name: str, msg: can.Message) -> None:
        bus = self._buses[role]
        try:
            bus.send(msg)
        except (can.CanError, OSError) as error:
            self.stats.send_errors[name] += 1
            if not self._send_failing[role]:
                self._send_failing[role] = True
                log.warning(
                    "%s: cannot send %s on the %s bus (%s); counting further failures "
                    "silently until a send succeeds",
                    self,
                    name,
                    role,
                    error,
                )
            return
        if self._send_failing[role]:
            self._send_failing[role] = False
            log.info("%s: sending on the %s bus works again", self, role)
        self.stats.frames_tx[name] += 1

    def _emit(self, frames: Iterable[Frame] | None) -> None:
        """Encode and send what a board handler returned (None is taken as nothing)."""
        if not frames:
            return
        own_tick: float | None = None
        for frame in frames:
            msg = self._encode(frame)
            if msg is None:
                continue
            self._transmit(frame.bus, frame.name, msg)
            if frame.name == TICK_FRAME and frame.bus == IO and self.mode is Mode.LOCKSTEP:
                # The PLANT is the clock: its own tick sets its time, once the whole batch
                # (tick and samples) is out, so its timers never split a tick's frames.
                own_tick = self._tick_time(frame.signals)
        if own_tick is not None:
            self._set_lockstep_time(own_tick)

    @staticmethod
    def _tick_time(signals: Mapping[str, Any]) -> float:
        return int(signals["TICK"]) * int(signals["TICK_PERIOD_US"]) * 1e-6

    def send(self, frames: Iterable[Frame]) -> None:
        """Send frames from outside a board handler, exactly as if a handler had returned
        them (e.g. the plant's runner re-sending a tick after a lock-step timeout)."""
        self._require_running("send")
        self._emit(list(frames))

    # -- receive path -------------------------------------------------------------------

    def _on_message(self, msg: can.Message, route: _Route) -> None:
        stats = self.stats
        if msg.is_error_frame:
            stats.error_frames += 1
            return
        # Only this board's frames and the ones it receives are in the table, so nothing
        # else is decoded (an extended or remote frame is never one of the DBC's).
        entry = (
            None if msg.is_extended_id or msg.is_remote_frame else route.rx.get(msg.arbitration_id)
        )
        if entry is None:
            stats.ignored_foreign += 1
            return
        if entry.own:
            stats.ignored_own += 1
            return
        name = entry.name
        stats.frames_rx[name] += 1
        decoded = entry.codec.decode_checked(msg)
        assert decoded is not None  # the table holds the codec's own IDs only
        _, signals, fault = decoded
        lost = 0
        info = entry.info
        if fault is None and info.counter is not None:
            check = self._rx_counters.get(entry.key)
            if check is None:
                check = self._rx_counters[entry.key] = CounterCheck(info.counter_bits)
            status = check.update(int(signals[info.counter]))
            if status is CounterStatus.REPEATED:
                # A repeated frame is intact (a re-sent lock-step tick), so it keeps its
                # values for the board to judge.
                fault = REASON_REPEATED
            elif status is CounterStatus.LOST:
                lost = check.last_gap
                stats.lost[name] += lost
        if fault is not None:
            # A frame that failed the codec's check comes without values (decode_checked):
            # without them a careless board fails loudly (KeyError) instead of acting on them.
            stats.bad[name][fault] += 1
            now = self.now
        else:
            if entry.tick:
                self._set_lockstep_time(self._tick_time(signals))
            now = self.now
            for watch in entry.watches:
                watch.last, watch.lapsed = now, False
            consumer = entry.consumer
            if consumer is not None:
                consumer.last = now
                if consumer.lapsed:
                    consumer.lapsed = False
                    log.info("%s: heartbeat of %s is back", self, consumer.name)
                    self._emit(self.board.on_node_back(consumer.name, now))
        self._emit(
            self.board.on_frame(Received(Frame(entry.role, name, signals), fault, lost), now)
        )

    def _drain_route(self, route: _Route, limit: int | None) -> int:
        count = 0
        take = route.take
        on_message = self._on_message
        while limit is None or count < limit:
            msg = take()
            if msg is None:
                break
            count += 1
            on_message(msg, route)
        return count

    def drain(self, limit_per_bus: int | None = None) -> int:
        """Process every frame queued on the buses now, without waiting, io bus first.

        No real-time timers run here (`poll` runs them); in lock-step the ticks in the
        frames drive the timers. Returns the frames taken off the buses.
        """
        self._require_running("drain")
        return sum(self._drain_route(route, limit_per_bus) for route in self._routes)

    # -- life cycle ---------------------------------------------------------------------

    def _require_running(self, what: str) -> None:
        if not self._started:
            raise RuntimeError(f"{self}: call start() before {what}()")
        if self._stopped:
            raise RuntimeError(f"{self}: {what}() after stop_node(); build a new Node")

    def start(self) -> None:
        """Start the board: `board.start(now)`'s frames, then the first heartbeat."""
        if self._started:
            raise RuntimeError(f"{self}: start() called twice")
        if self.mode is Mode.REALTIME:
            self._t0 = self._clock()
        now = self.now
        self._rebase(now)
        self._started = True
        log.info(
            "%s up in %s on %s",
            self,
            self.mode.name.lower(),
            ", ".join(f"{role}={bus.channel_info}" for role, bus in self._buses.items()),
        )
        self._emit(self.board.start(now))
        if self._producer is not None:
            self._send_heartbeat(self.board.nmt)  # the boot-up message, at once (CiA 301)

    def _wait(self, wait: float | None) -> int:
        """Block until a bus may have a frame, a stop is requested, or `wait` s passed.

        Returns the frames it had to take off a bus to find out (buses without a
        descriptor can only be asked by receiving).
        """
        selectable = [r.bus for r in self._routes if r.selectable]
        polled = [r for r in self._routes if not r.selectable]
        end = None if wait is None else time.monotonic() + max(0.0, wait)
        while not self._stop_requested.is_set():
            remaining = None if end is None else end - time.monotonic()
            if remaining is not None and remaining <= 0:
                return 0
            if not polled:
                if self._select(selectable, remaining):
                    return 0
                continue
            if len(self._routes) == 1:
                # A lone bus without a descriptor blocks in its own recv (virtual bus: a
                # queue wait), in bounded slices so that a stop request is seen.
                timeout = MAX_WAIT_S if remaining is None else min(MAX_WAIT_S, remaining)
                msg = polled[0].bus.recv(timeout)
                if msg is not None:
                    self._on_message(msg, polled[0])
                    return 1
                continue
            timeout = POLL_SLICE_S if remaining is None else min(POLL_SLICE_S, remaining)
            woke = self._select(selectable, timeout)
            taken = sum(self._peek(route) for route in polled)
            if woke or taken:
                return taken
        return 0

    def _peek(self, route: _Route) -> int:
        msg = route.take()
        if msg is None:
            return 0
        self._on_message(msg, route)
        return 1

    def _select(self, buses: list[can.BusABC], timeout: float | None) -> bool:
        readable, _, _ = select.select([*buses, self._wake_r], [], [], timeout)
        if self._wake_r in readable:
            with contextlib.suppress(OSError):  # BlockingIOError: drained
                while self._wake_r.recv(64):
                    pass
        return bool(readable)

    def poll(self, timeout: float | None = 0.0) -> int:
        """Wait up to `timeout` s (None: until something happens) for frames, process all
        available, then (real time) run the due timers. Returns the frames processed.

        In real time the wait never extends past the next deadline.
        """
        self._require_running("poll")
        processed = self.drain(MAX_FRAMES_PER_POLL)
        if processed == 0:
            wait = timeout
            if self.mode is Mode.REALTIME:
                deadline = self.next_deadline()
                if deadline is not None:
                    until = max(0.0, deadline - self.now)
                    wait = until if wait is None else min(wait, until)
            processed = self._wait(wait)
            processed += self.drain(MAX_FRAMES_PER_POLL)
        if self.mode is Mode.REALTIME:
            self._run_due(self.now)
        return processed

    def run(self, stop: threading.Event | None = None) -> None:
        """Start (if not yet), loop on `poll` until `stop` is set or a stop is requested
        (`request_stop`, SIGINT/SIGTERM), then `stop_node`. Also stops the node cleanly
        (zero-torque frames, STOPPED heartbeat) when a board handler raises."""
        if not self._started:
            self.start()
        try:
            while not self._stop_requested.is_set() and not (stop is not None and stop.is_set()):
                self.poll(MAX_WAIT_S)
            if self._stop_requested.is_set():
                log.info("%s: stop requested", self)
        finally:
            self.stop_node()

    def request_stop(self) -> None:
        """Ask `run` to stop soon; safe from another thread and from a signal handler."""
        self._stop_requested.set()
        # OSError: the buffer is full (a wake-up is pending anyway) or the node stopped.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested.is_set()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a clean stop of `run`; a second one raises
        KeyboardInterrupt, for a board stuck in a handler. Main thread only."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        # No logging here: the handler may interrupt the main thread inside logging.
        if self._stop_requested.is_set():
            raise KeyboardInterrupt
        self.request_stop()

    def _restore_signal_handlers(self) -> None:
        for signum, handler in self._previous_handlers.items():
            # ValueError: not the main thread; TypeError: a handler installed from C.
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(signum, handler)
        self._previous_handlers.clear()

    def stop_node(self) -> None:
        """Send `board.stop(now)`'s frames, then a heartbeat saying STOPPED, then shut the
        buses down. Sends are synchronous on every backend used here, so nothing is left
        queued in this process; safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self._started:
                self._emit(self.board.stop(self.now))
                if self._producer is not None:
                    self._send_heartbeat(NmtState.STOPPED)
        finally:
            for route in self._routes:
                try:
                    route.bus.shutdown()
                except (can.CanError, OSError) as error:
                    log.warning("%s: shutting down %s failed: %s", self, route.bus, error)
            self._wake_r.close()
            self._wake_w.close()
            self._restore_signal_handlers()
            log.info("%s stopped", self)

    def __repr__(self) -> str:
        return f"Node({self.board.node})"

    __str__ = __repr__
