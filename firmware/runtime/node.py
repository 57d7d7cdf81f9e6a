"""The emulated dsPIC runtime: one `Board` bound to its CAN buses.

A `Node` owns everything a board must not touch (`firmware.boards.base`): the clock, the
codecs, the event loop, the periodic tasks, the heartbeat producer and consumer and the
command watchdogs. It decodes and checks every frame before the board sees it and encodes
what the board returns, filling the rolling counter when the board leaves it out; the
frames one handler returns for one bus go out together, in one `send_burst` where the bus
has one (the loopback fallback), else one `send` each.

Receive path
    A frame is decoded with the codec of the bus it came on (where one bus object serves
    both roles, with whichever database defines its ID), but only when this board
    receives it: its DBC message lists the board's node as a receiver (of the message or
    of any signal), or it is the heartbeat of a node in `Board.heartbeats`, a frame of
    `Board.watches` or a name of `Board.listens`. Which IDs those are is worked out once,
    at construction, so a frame meant for other boards costs a dictionary look-up and is
    counted as ``ignored_foreign``, as are frames with IDs in neither database. Frames
    whose DBC sender is this board (the multicast echo, a bus looped back by mistake) are
    counted as ``ignored_own`` and dropped. Where the interface filters below Python, the
    same table programs its acceptance filters (`_program_acceptance_filters`), so the
    others' frames do not even wake the process. Every received frame reaches `Board.on_frame`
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

Lost buses
    A bus is lost when (a) its receive raises (``can.CanError``, ``OSError``: an adapter
    unplugged, a driver gone), (b) an error frame carries SocketCAN's bus-off class bit
    (``CAN_ERR_BUSOFF`` in the ID, as python-can's socketcan hands it over), or (c) every
    send on it has failed for `SEND_FAILURE_LOST_S` (a transmit queue that never drains:
    no ACK, nobody else on the bus). The node logs one line naming the role and the
    cause, counts it (``bus_losses``) and calls `Board.on_bus_lost` for every role of that
    bus object, whose frames make the board safe (zero torque, a fault bit, an emergency
    frame on whatever still works). Then, per cause: (a) the bus object is shut down,
    frames for it are dropped and counted (``dropped_bus_lost``), and the node calls
    ``reopen(role)`` every `REOPEN_INTERVAL_S`; (b) the bus object is kept, and any frame
    received on it again (or SocketCAN's ``CAN_ERR_RESTARTED``) means it is back; (c) the
    node keeps sending, and the first send that succeeds means it is back. A bus back
    calls `Board.on_bus_back` (the rolling-counter checks of its frames start afresh). A
    bus of cause (a) or (b) not back within ``bus_grace_s`` of wall time (at once for (a)
    without ``reopen``) is given up: `failure` says which and why, and the node stops
    (`run` returns through `stop_node`: the board's stop frames, a STOPPED heartbeat, on
    the buses that still work). Cause (c) never stops the node: a board alone on its bus
    waits for the others, safe, as a CAN controller in error-passive keeps retrying.

    Error frames never reach the board. They are counted (``error_frames``) and logged at
    most once per `ERROR_FRAME_LOG_INTERVAL_S`, with the count since the last such line.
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
from can_db.codec import Codec
from can_db.e2e import CRC_SUFFIX, CounterCheck, CounterStatus, RollingCounter
from firmware.boards.base import IO, VEHICLE, Board, Frame, Mode, NmtState, Received
from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import LoopbackMulticastBus
from firmware.runtime.stats import percentile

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
# A board that only records (every bus in the background) reads its buses this often.
BACKGROUND_BATCH_S = 0.02

BUS_GRACE_S = 2.0  # default: how long a lost bus may take to come back before the node stops
REOPEN_INTERVAL_S = 0.1  # between attempts to reopen a failed bus
# Sends failing without one success for this long (and at least this many) lose the bus:
# one failure is a full queue for a moment, a tenth of a second of them is no ACK.
SEND_FAILURE_LOST_S = 0.1
SEND_FAILURE_LOST_COUNT = 3
ERROR_FRAME_LOG_INTERVAL_S = 5.0
# SocketCAN error classes (linux/can/error.h), in the ID of an error frame.
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
# What a backend raises for a bus that stopped working; anything else is a bug.
BUS_ERRORS = (can.CanError, OSError)

# Why a bus was lost (see "Lost buses" in the module docstring).
LOST_FAILED = "failed"  # receive raised: the bus object is shut down and reopened
LOST_BUS_OFF = "bus-off"  # the controller left the bus: kept, back on its next frame
LOST_NO_ACK = "no-ack"  # sends keep failing: kept, back on the next good send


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
    bus_losses: Counter[str] = field(default_factory=Counter)  # by role
    reopen_attempts: Counter[str] = field(default_factory=Counter)  # by role, failed ones
    # Frames a board sent to a bus that was down (failed and not yet reopened), by name.
    dropped_bus_lost: Counter[str] = field(default_factory=Counter)

    def bad_by_reason(self) -> Counter[str]:
        """Bad frames summed over message names, by reason."""
        total: Counter[str] = Counter()
        for reasons in self.bad.values():
            total.update(reasons)
        return total

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (jitter as count and p99 of |jitter|, not the samples)."""

        return {
            "frames_rx": dict(self.frames_rx),
            "frames_tx": dict(self.frames_tx),
            "bad": {name: dict(reasons) for name, reasons in self.bad.items()},
            "lost": dict(self.lost),
            "send_errors": dict(self.send_errors),
            "encode_errors": dict(self.encode_errors),
            "task_runs": dict(self.task_runs),
            "deadline_misses": dict(self.deadline_misses),
            "period_jitter_p99_s": {
                k: percentile(map(abs, v), 0.99) for k, v in self.period_jitter.items()
            },
            "ignored_own": self.ignored_own,
            "ignored_foreign": self.ignored_foreign,
            "error_frames": self.error_frames,
            "bus_losses": dict(self.bus_losses),
            "reopen_attempts": dict(self.reopen_attempts),
            "dropped_bus_lost": dict(self.dropped_bus_lost),
        }


@dataclass(frozen=True)
class BusFailure:
    """A bus the node gave up on: it stopped because of it."""

    roles: tuple[str, ...]  # every role the lost bus object carried
    kind: str  # LOST_FAILED or LOST_BUS_OFF
    cause: str  # what happened, one line (the exception's text)
    lost_for_s: float  # wall time from the loss to giving up
    attempts: int  # reopen attempts that failed
    last_error: str | None  # the last of them, one line

    def __str__(self) -> str:
        text = f"the {'+'.join(self.roles)} bus was lost ({self.cause}) and "
        if self.kind == LOST_FAILED and self.attempts == 0:
            return text + "nothing could reopen it"
        text += f"did not come back within {self.lost_for_s:.1f} s"
        if self.attempts:
            text += f" ({self.attempts} reopen attempts, the last: {self.last_error})"
        return text


@dataclass
class _Loss:
    """A lost bus object, while the node waits for it to come back."""

    roles: tuple[str, ...]
    kind: str
    cause: str
    since: float  # wall clock
    next_attempt: float = 0.0
    attempts: int = 0
    last_error: str | None = None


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
    # Its rolling-counter check (the one in Node._rx_counters), made here, not per frame.
    check: CounterCheck | None = None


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
    names: tuple[str, ...] = field(init=False)  # the roles' names

    def __post_init__(self) -> None:
        object.__setattr__(self, "take", nonblocking_receiver(self.bus))
        object.__setattr__(self, "names", tuple(role for role, _ in self.roles))


@functools.cache
def _default_codec(role: str) -> Codec:
    """The project's codec of `role`, one per process: a codec is stateless apart from its
    tables (and the databases are cached too), so every node may share it."""
    if role == VEHICLE:
        return Codec(can_db.load_vehicle())
    if role == IO:
        return Codec(can_db.load_io())
    raise ValueError(f"unknown bus role {role!r}: use {VEHICLE!r} or {IO!r}, or pass its codec")


def nonblocking_receiver(bus: can.BusABC) -> Callable[[], can.Message | None]:
    """What `bus.recv(0)` returns, as a function.

    A python-can `VirtualBus` (exactly that class, no filters set, an unbounded receive
    queue) has every frame sent on its channel already copied into its own `queue.Queue`
    (see `firmware.runtime.scheduler`); `recv(0)` would take it from there through
    `BusABC.recv`'s timeout loop, filter check and `Queue.get`'s lock and condition
    variables, which together cost more than decoding the frame. So the frame is popped
    straight off the queue's deque: appending (the senders' `Queue.put`, in any thread)
    and popping from the other end are thread-safe on a deque, nothing waits for room in
    an unbounded queue, and the caller (a node, the launcher's recorder) is its bus's only
    reader, its own blocking `recv` in the same thread (`Node._wait`, the recorder's wait
    for a batch) never overlapping this. The loopback fallback has its own
    `recv_nowait`, the in-process bus its `receiver()`; any other bus is asked with
    `recv(0)`.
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
    if isinstance(bus, LoopbackMulticastBus):
        return bus.recv_nowait
    if type(bus) is InProcBus:
        return bus.receiver()
    return partial(bus.recv, 0)


def _program_acceptance_filters(route: _Route) -> None:
    """Where the interface filters below Python (SocketCAN's CAN_RAW_FILTER, the loopback
    fallback's BPF program, an adapter's acceptance filters: it overrides
    `BusABC._apply_filters`), let it drop the frames this board neither receives nor sends:
    a process then does not wake up for the other boards' traffic. Elsewhere (python-can's
    virtual bus filters in `recv`, after the copy is made) the receive table alone does it."""
    bus = route.bus
    if type(bus)._apply_filters is can.BusABC._apply_filters or bus.filters:
        return  # no filters below Python, or the user's own: leave them
    accepted = sorted(frame_id for frame_id, entry in route.rx.items() if not entry.own)
    if accepted:
        bus.set_filters(
            [{"can_id": frame_id, "can_mask": 0x7FF, "extended": False} for frame_id in accepted]
        )


def _one_line(error: BaseException) -> str:
    """The error's text on one line, with its cause's: python-can's wrappers ("Could not
    read from serial device") leave the OS's reason to the chained exception."""
    text = str(error) or type(error).__name__
    cause = error.__cause__
    if cause is not None and str(cause) and str(cause) not in text:
        text += f" ({cause})"
    return " ".join(text.split())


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
    :param clock: monotonic seconds, for real time and for the lost-bus grace (tests pass
        a fake one).
    :param reopen: role → a newly opened bus for that role, raising when it cannot be
        opened (e.g. `firmware.runtime.bus.open_bus` of the role's SPEC); called after a
        bus failed (see "Lost buses"). None: a failed bus is given up at once.
    :param bus_grace_s: how long (wall time) a lost bus may take to come back before the
        node gives up and stops.
    """

    def __init__(
        self,
        board: Board,
        buses: Mapping[str, can.BusABC],
        mode: Mode,
        codecs: Mapping[str, Codec] | None = None,
        heartbeat_period_s: float | None = 0.1,
        clock: Callable[[], float] = time.monotonic,
        reopen: Callable[[str], can.BusABC] | None = None,
        bus_grace_s: float = BUS_GRACE_S,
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
        unknown_background = set(board.background_buses()) - set(ROLE_ORDER)
        if unknown_background:
            raise ValueError(
                f"{type(board).__name__}.background_buses() names unknown role(s) "
                f"{sorted(unknown_background)}; use {list(ROLE_ORDER)}"
            )
        self._background = frozenset(board.background_buses())
        self._routes = self._build_routes()
        self._routes_changed()
        self._info: dict[tuple[str, str], _MessageInfo] = {
            (role, name): self._message_info(codec, name)
            for role, codec in self._codecs.items()
            for name in codec.names
        }
        self._tx_counters: dict[tuple[str, str], RollingCounter] = {}
        self._rx_counters: dict[tuple[str, str], CounterCheck] = {}
        # Per role: (wall time of the first failure, failures) since the last good send.
        self._send_failing: dict[str, tuple[float, int]] = {}
        self._reopen = reopen
        self._grace_s = self._positive("bus_grace_s", bus_grace_s)
        self._losses: dict[str, _Loss] = {}  # by role: every role of a lost bus object
        self._dead: list[_Route] = []  # routes of failed buses, until reopened
        self.failure: BusFailure | None = None
        self._error_log_at: float | None = None  # wall time of the last error-frame line
        self._error_frames_logged = 0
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
            _program_acceptance_filters(route)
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
        self._backlog = True  # a drain stopped at its cap: frames may wait unseen by select
        self._lockstep_now = 0.0
        self._ticked = False  # lock-step: a first tick has set the time
        self._advancing = False
        self._target: float | None = None
        self._started = False
        self._stopped = False
        # A plain flag, not a threading.Event: a signal handler sets it, and Event.set takes a
        # lock that the handler may have interrupted (a second signal inside the first
        # handler's Event.set deadlocked a node for good).
        self._stop_requested = False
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

    def _in_background(self, route: _Route) -> bool:
        return all(role in self._background for role in route.names)

    def _routes_changed(self) -> None:
        """After a route came or went: the drain order, and what the hot paths ask of it."""
        self._routes.sort(key=self._drain_rank)
        self._waking = [r for r in self._routes if not self._in_background(r)]
        self._all_background = len(self._routes) > 1 and not self._waking

    def _drain_rank(self, route: _Route) -> tuple[bool, int]:
        """Drain order: the board's background buses first, then ROLE_ORDER."""
        return (not self._in_background(route), ROLE_ORDER.index(route.names[0]))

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
        if self.mode is Mode.REALTIME:
            # The plant's tick is the lock-step clock; in real time the wall clock rules,
            # and a board that woke for it each period would take a core from the master
            # at the moment the tick's samples come. Listening to it still gets it.
            listened.discard((IO, TICK_FRAME))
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
                    check=(
                        self._rx_counters.setdefault(key, CounterCheck(info.counter_bits))
                        if info.counter is not None and not info.own
                        else None
                    ),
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
            counter.follow(int(signals[info.counter]))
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

    def _transmit(self, role: str, batch: list[tuple[str, can.Message]]) -> None:
        """Send (name, frame) pairs on one bus, in order: in one `send_burst` where the bus
        has one (the loopback fallback: one datagram, one wake-up of each receiver), else
        one `send` each."""
        loss = self._losses.get(role)
        if loss is not None and loss.kind == LOST_FAILED:
            for name, _ in batch:  # no bus object to send on until reopened
                self.stats.dropped_bus_lost[name] += 1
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
            del self._send_failing[role]
            log.info("%s: sending on the %s bus works again", self, role)
            if loss is not None and loss.kind == LOST_NO_ACK:
                self._bus_back(loss)
        for name, _ in sent:
            self.stats.frames_tx[name] += 1

    def _send_failed(self, role: str, names: list[str], error: Exception) -> None:
        for name in names:
            self.stats.send_errors[name] += 1
        now = self._clock()
        first, count = self._send_failing.get(role, (now, 0))
        self._send_failing[role] = (first, count + 1)
        if count == 0:
            log.warning(
                "%s: cannot send %s on the %s bus (%s); counting further failures "
                "silently until a send succeeds",
                self,
                "+".join(names),
                role,
                error,
            )
        if (
            role not in self._losses
            and count + 1 >= SEND_FAILURE_LOST_COUNT
            and now - first >= SEND_FAILURE_LOST_S
        ):
            cause = f"{count + 1} sends failed in {now - first:.2f} s, the last: {_one_line(error)}"
            self._bus_lost(self._route_of(role), LOST_NO_ACK, cause)

    def _emit(self, frames: Iterable[Frame] | None) -> None:
        """Encode what a board handler returned (None is taken as nothing), then send it, the
        frames of each bus together (see `_transmit`), the buses in the order of their first
        frame."""
        if not frames:
            return
        own_tick: float | None = None
        by_bus: dict[str, list[tuple[str, can.Message]]] = {}
        for frame in frames:
            msg = self._encode(frame)
            if msg is None:
                continue
            by_bus.setdefault(frame.bus, []).append((frame.name, msg))
            if frame.name == TICK_FRAME and frame.bus == IO and self.mode is Mode.LOCKSTEP:
                # The PLANT is the clock: its own tick sets its time, once the whole batch
                # (tick and samples) is out, so its timers never split a tick's frames.
                own_tick = self._tick_time(frame.signals)
        for role, batch in by_bus.items():
            self._transmit(role, batch)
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
            self._on_error_frame(msg, route)
            return
        if self._losses:
            loss = self._losses.get(route.names[0])
            if loss is not None and loss.kind == LOST_BUS_OFF:
                self._bus_back(loss)  # a frame again: the controller is back on the bus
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
        check = entry.check
        if fault is None and check is not None:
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

    def _on_error_frame(self, msg: can.Message, route: _Route) -> None:
        self.stats.error_frames += 1
        now = self._clock()
        if self._error_log_at is None or now - self._error_log_at >= ERROR_FRAME_LOG_INTERVAL_S:
            log.warning(
                "%s: error frame on the %s bus (ID 0x%03X, data %s), %d in all since the "
                "last such line; further ones are counted for %.0f s before the next line",
                self,
                "+".join(route.names),
                msg.arbitration_id,
                bytes(msg.data).hex() or "none",
                self.stats.error_frames - self._error_frames_logged,
                ERROR_FRAME_LOG_INTERVAL_S,
            )
            self._error_log_at, self._error_frames_logged = now, self.stats.error_frames
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._bus_lost(route, LOST_BUS_OFF, "the controller went bus-off (error frame)")
        elif msg.arbitration_id & CAN_ERR_RESTARTED:
            loss = self._losses.get(route.names[0])
            if loss is not None and loss.kind == LOST_BUS_OFF:
                self._bus_back(loss)

    def _take(self, route: _Route) -> can.Message | None:
        """The route's next frame, or None; a receive that fails loses the bus."""
        try:
            return route.take()
        except BUS_ERRORS as error:
            self._bus_lost(route, LOST_FAILED, f"receive failed: {_one_line(error)}")
            return None

    def _drain_route(self, route: _Route, limit: int | None) -> int:
        count = 0
        take = self._take
        on_message = self._on_message
        while limit is None or count < limit:
            msg = take(route)
            if msg is None:
                return count
            count += 1
            on_message(msg, route)
        self._backlog = True  # capped: the next poll looks before it waits
        return count

    def drain(self, limit_per_bus: int | None = None) -> int:
        """Process every frame queued on the buses now, without waiting: the background
        buses first, then io, then vehicle; for a board with every bus in the background,
        all of them in the order of their time stamps.

        No real-time timers run here (`poll` runs them); in lock-step the ticks in the
        frames drive the timers. Returns the frames taken off the buses.
        """
        self._require_running("drain")
        self._backlog = False
        if self._all_background:
            return self._drain_merged(limit_per_bus)
        # A copy: a bus that fails here leaves the list.
        return sum(self._drain_route(route, limit_per_bus) for route in list(self._routes))

    def _drain_merged(self, limit: int | None) -> int:
        """A batch off several buses, processed in time-stamp order: read one bus after
        the other, a lock-step tick on the io bus would otherwise run the timers before
        the vehicle frames sent before it are seen (a status watchdog would lapse)."""
        batch: list[tuple[float, int, can.Message, _Route]] = []
        for route in list(self._routes):
            count = 0
            while True:
                if limit is not None and count >= limit:
                    self._backlog = True
                    break
                msg = self._take(route)
                if msg is None:
                    break
                batch.append((msg.timestamp, len(batch), msg, route))
                count += 1
        batch.sort(key=lambda item: item[:2])
        for _, _, msg, route in batch:
            self._on_message(msg, route)
        return len(batch)

    # -- lost buses ---------------------------------------------------------------------

    @property
    def lost_buses(self) -> Mapping[str, str]:
        """Role → why it is lost, for every role lost now (see "Lost buses")."""
        return {role: f"{loss.kind}: {loss.cause}" for role, loss in self._losses.items()}

    def _route_of(self, role: str) -> _Route:
        return next(r for r in (*self._routes, *self._dead) if role in r.names)

    def _bus_lost(self, route: _Route, kind: str, cause: str) -> None:
        """Take note of a lost bus, make the board safe, and (failed) drop the bus object."""
        roles = route.names
        loss = self._losses.get(roles[0])
        if loss is not None and (loss.kind == LOST_FAILED or kind != LOST_FAILED):
            return  # already lost, and the bus object is no worse off than known
        now = self._clock()
        fresh = loss is None
        if loss is None:
            loss = _Loss(roles, kind, cause, now)
            for role in roles:
                self._losses[role] = loss
                self.stats.bus_losses[role] += 1
        else:  # a kept bus (bus-off, no ACK) has now failed outright; the board knows
            loss.kind, loss.cause = kind, cause
        if kind == LOST_FAILED:
            self._routes.remove(route)
            self._routes_changed()
            self._dead.append(route)
            loss.next_attempt = now  # the first reopen at the next poll
            try:
                route.bus.shutdown()
            except BUS_ERRORS as error:  # e.g. slcan writes its close command to a dead port
                log.debug("%s: shutting down the failed %s bus: %s", self, "+".join(roles), error)
        plan = {
            LOST_FAILED: (
                f"reopening it for up to {self._grace_s:.1f} s"
                if self._reopen is not None
                else "nothing can reopen it: stopping"
            ),
            LOST_BUS_OFF: f"waiting up to {self._grace_s:.1f} s for it to come back",
            LOST_NO_ACK: "waiting for a send to succeed",
        }[kind]
        log.warning(
            "%s: lost the %s bus (%s): board in safe state, %s",
            self,
            "+".join(roles),
            cause,
            plan,
        )
        if fresh:
            for role in roles:
                self._emit(self.board.on_bus_lost(role, self.now))

    def _bus_back(self, loss: _Loss) -> None:
        for role in loss.roles:
            del self._losses[role]
        for (role, _), check in self._rx_counters.items():
            if role in loss.roles:
                check.reset()  # frames were missed while it was down, not lost in transit
        log.warning(
            "%s: the %s bus is back after %.2f s",
            self,
            "+".join(loss.roles),
            self._clock() - loss.since,
        )
        for role in loss.roles:
            self._emit(self.board.on_bus_back(role, self.now))

    def _check_buses(self) -> None:
        """Reopen failed buses when due; give up on those past their grace."""
        if self.failure is not None:
            return  # given up already: the stop is on its way
        now = self._clock()
        for loss in {id(x): x for x in self._losses.values()}.values():
            if loss.kind == LOST_FAILED and self._reopen is not None and now >= loss.next_attempt:
                if self._try_reopen(loss):
                    continue
                now = self._clock()
            stuck = loss.kind == LOST_FAILED and self._reopen is None
            if loss.kind != LOST_NO_ACK and (stuck or now - loss.since >= self._grace_s):
                self._give_up(loss, now)
                return

    def _try_reopen(self, loss: _Loss) -> bool:
        assert self._reopen is not None
        dead = self._route_of(loss.roles[0])
        try:
            bus = self._reopen(loss.roles[0])
        # Whatever the caller's opener raises means "not yet"; it is kept for the report.
        except Exception as error:
            loss.attempts += 1
            loss.last_error = _one_line(error)
            loss.next_attempt = self._clock() + REOPEN_INTERVAL_S
            for role in loss.roles:
                self.stats.reopen_attempts[role] += 1
            log.debug("%s: reopening the %s bus failed: %s", self, loss.roles[0], error)
            return False
        route = _Route(bus, dead.roles, _fileno(bus) >= 0, rx=dead.rx)
        _program_acceptance_filters(route)
        self._dead.remove(dead)
        self._routes.append(route)
        self._routes_changed()
        for role in loss.roles:
            self._buses[role] = bus
        log.info("%s: reopened the %s bus: %s", self, "+".join(loss.roles), bus.channel_info)
        self._bus_back(loss)
        return True

    def _give_up(self, loss: _Loss, now: float) -> None:
        self.failure = BusFailure(
            loss.roles, loss.kind, loss.cause, now - loss.since, loss.attempts, loss.last_error
        )
        log.warning("%s: %s: stopping", self, self.failure)
        self.request_stop()

    def _bus_wait(self) -> float | None:
        """Wall seconds until `_check_buses` has something to do; None when no bus is lost."""
        waits = []
        for loss in self._losses.values():
            if loss.kind == LOST_FAILED and self._reopen is not None:
                waits.append(loss.next_attempt)
            if loss.kind != LOST_NO_ACK:
                waits.append(loss.since + self._grace_s)
        return max(0.0, min(waits) - self._clock()) if waits else None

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
        routes = list(self._routes)
        # Background buses wake nothing, unless the board waits for one of them; where all
        # are, they are read in batches.
        waking = routes
        if not self.board.wake_on_background():
            waking = list(self._waking)
            if not waking:
                batch = BACKGROUND_BATCH_S if wait is None else min(wait, BACKGROUND_BATCH_S)
                self._select([], batch)
                return 0
        selectable = [r.bus for r in waking if r.selectable]
        polled = [r for r in waking if not r.selectable]
        end = None if wait is None else time.monotonic() + max(0.0, wait)
        while not self._stop_requested:
            remaining = None if end is None else end - time.monotonic()
            if (remaining is not None and remaining <= 0) or len(self._routes) != len(routes):
                return 0  # the time is up, or a bus was lost: the caller looks again
            if not polled:
                if self._select(selectable, remaining):
                    return 0
                continue
            if len(self._routes) == 1:
                # A lone bus without a descriptor blocks in its own recv (virtual bus: a
                # queue wait), in bounded slices so that a stop request is seen.
                timeout = MAX_WAIT_S if remaining is None else min(MAX_WAIT_S, remaining)
                route = polled[0]
                try:
                    msg = route.bus.recv(timeout)
                except BUS_ERRORS as error:
                    self._bus_lost(route, LOST_FAILED, f"receive failed: {_one_line(error)}")
                    return 0
                if msg is not None:
                    self._on_message(msg, route)
                    return 1
                continue
            timeout = POLL_SLICE_S if remaining is None else min(POLL_SLICE_S, remaining)
            woke = self._select(selectable, timeout)
            taken = sum(self._peek(route) for route in polled)
            if woke or taken:
                return taken
        return 0

    def _peek(self, route: _Route) -> int:
        msg = self._take(route)
        if msg is None:
            return 0
        self._on_message(msg, route)
        return 1

    def _select(self, buses: list[can.BusABC], timeout: float | None) -> bool:
        try:
            readable, _, _ = select.select([*buses, self._wake_r], [], [], timeout)
        except (*BUS_ERRORS, ValueError):
            # A descriptor broke under the node (closed, or the bus cannot give one now):
            # find which, lose it, and let the caller look again.
            for route in [r for r in self._routes if r.bus in buses]:
                try:
                    select.select([route.bus], [], [], 0)
                except (*BUS_ERRORS, ValueError) as error:
                    self._bus_lost(route, LOST_FAILED, f"its descriptor failed: {error}")
            return True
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
        # Each poll ends with every bus read empty: the wait's select sees anything new, so
        # a first look (one empty receive per bus) is needed only after a capped drain.
        processed = self.drain(MAX_FRAMES_PER_POLL) if self._backlog else 0
        if processed == 0:
            wait = timeout
            if self.mode is Mode.REALTIME:
                deadline = self.next_deadline()
                if deadline is not None:
                    until = max(0.0, deadline - self.now)
                    wait = until if wait is None else min(wait, until)
            if self._losses:
                until = self._bus_wait()
                if until is not None:
                    wait = until if wait is None else min(wait, until)
            processed = self._wait(wait)
            processed += self.drain(MAX_FRAMES_PER_POLL)
        if self.mode is Mode.REALTIME:
            self._run_due(self.now)
        if self._losses:
            self._check_buses()
        return processed

    def run(self, stop: threading.Event | None = None) -> None:
        """Start (if not yet), loop on `poll` until `stop` is set or a stop is requested
        (`request_stop`, SIGINT/SIGTERM, a lost bus given up: then `failure` says why),
        then `stop_node`. Also stops the node cleanly (zero-torque frames, STOPPED
        heartbeat) when a board handler raises."""
        if not self._started:
            self.start()
        try:
            while not self._stop_requested and not (stop is not None and stop.is_set()):
                self.poll(MAX_WAIT_S)
            if self._stop_requested and self.failure is None:
                log.info("%s: stop requested", self)
        finally:
            self.stop_node()

    def request_stop(self) -> None:
        """Ask `run` to stop soon; safe from another thread and from a signal handler."""
        self._stop_requested = True
        # OSError: the buffer is full (a wake-up is pending anyway) or the node stopped.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a clean stop of `run`; a second one raises
        KeyboardInterrupt, for a board stuck in a handler. Main thread only."""
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        # No logging here: the handler may interrupt the main thread inside logging.
        if self._stop_requested:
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
            for route in self._routes:  # the failed ones are shut down already
                try:
                    route.bus.shutdown()
                except BUS_ERRORS as error:
                    log.warning("%s: shutting down %s failed: %s", self, route.bus, error)
            self._wake_r.close()
            self._wake_w.close()
            self._restore_signal_handlers()
            log.info("%s stopped", self)

    def __repr__(self) -> str:
        return f"Node({self.board.node})"

    __str__ = __repr__
