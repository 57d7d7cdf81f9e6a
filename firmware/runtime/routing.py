"""Routing: which bus object carries which roles, and what the node does with each ID.

A frame is decoded with the codec of the bus it came on (where one bus object serves both
roles, with whichever database defines its ID, the first in `ROLE_ORDER`), but only when
this board receives it: its DBC message lists the board's node as a receiver (of the
message or of any signal), or it is the heartbeat of a node in `Board.heartbeats`, a frame
of `Board.watches` or a name of `Board.listens`. Which IDs those are is worked out once,
here, at construction (`Routing`), so a frame meant for other boards costs a dictionary
look-up. Where the interface filters below Python, the same table programs its acceptance
filters (`program_acceptance_filters`), so the others' frames do not even wake the process.

The buses are read in a fixed order: the board's background buses first, then io, then
vehicle: a tick must advance time before the vehicle frames queued with it are handled
(this fixes the order in `Node.drain`, hence in the LockstepScheduler).
"""

from __future__ import annotations

import functools
import queue
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial

import can
from can.interfaces.virtual import VirtualBus

import can_db
from can_db.codec import Codec
from can_db.e2e import FILLED_SUFFIXES, CounterCheck
from firmware.boards.base import IO, VEHICLE, Board
from firmware.runtime.clock import TICK_FRAME, Mode
from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import LoopbackMulticastBus
from firmware.runtime.timers import Lapse, Timers

PLANT_NODE = "PLANT"
ROLE_ORDER: tuple[str, ...] = (IO, VEHICLE)


@dataclass(frozen=True)
class MessageInfo:
    """What the node needs per message, looked up once instead of per frame."""

    signals: frozenset[str]
    required: frozenset[str]  # what encode needs: all but the CRC
    counter: str | None
    counter_bits: int
    own: bool  # this board is the DBC sender
    # required minus the counter: what a board gives when the runtime fills the counter.
    without_counter: frozenset[str] = frozenset()


@dataclass(frozen=True, slots=True)
class RxEntry:
    """How the node handles one arbitration ID of one bus object, decided at construction."""

    role: str
    name: str
    codec: Codec
    info: MessageInfo
    key: tuple[str, str]  # (role, name)
    own: bool  # this board sent it: counted as ignored_own, never decoded
    tick: bool  # lock-step and the io bus's PLANT_TICK: it sets the node's time
    watches: tuple[Lapse, ...] = ()  # the watchdogs a good frame of it feeds
    consumer: Lapse | None = None  # the heartbeat consumer entry it feeds
    check: CounterCheck | None = None  # its rolling-counter check, made here, not per frame


@dataclass(frozen=True)
class Route:
    """One bus object and the roles (with codecs) it carries, in ROLE_ORDER."""

    bus: can.BusABC
    roles: tuple[tuple[str, Codec], ...]
    selectable: bool
    # Standard-frame ID → what to do with it: the frames this board sends (to count and
    # drop) and the ones it receives (to decode). Any other ID is foreign.
    rx: dict[int, RxEntry] = field(default_factory=dict)
    # The next queued frame or None, without waiting: `bus.recv(0)` or its fast path.
    take: Callable[[], can.Message | None] = field(init=False)
    names: tuple[str, ...] = field(init=False)  # the roles' names

    def __post_init__(self) -> None:
        object.__setattr__(self, "take", nonblocking_receiver(self.bus))
        object.__setattr__(self, "names", tuple(role for role, _ in self.roles))


@functools.cache
def default_codec(role: str) -> Codec:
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
    reader, its own blocking `recv` in the same thread (`firmware.runtime.waiting`, the
    recorder's wait for a batch) never overlapping this. The loopback fallback has its own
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


def program_acceptance_filters(route: Route) -> None:
    """Where the interface filters below Python (SocketCAN's CAN_RAW_FILTER, the loopback
    fallback's BPF program, an adapter's acceptance filters: it overrides
    `BusABC._apply_filters`), let it drop the frames this board neither receives nor sends:
    a process then does not wake up for the other boards' traffic. Elsewhere (python-can's
    virtual bus filters in `recv`, after the copy is made) the receive table alone does it."""
    bus = route.bus
    if type(bus)._apply_filters is can.BusABC._apply_filters or bus.filters:
        return  # no filters below Python, or the user's own: leave them
    # Its own IDs too: its echo never comes up (SocketCAN, the fallback's BPF program and
    # the in-process bus drop it below Python), so what does is another sender's, a
    # duplicate node id (firmware.runtime.receive).
    accepted = sorted(route.rx)
    if accepted:
        bus.set_filters(
            [{"can_id": frame_id, "can_mask": 0x7FF, "extended": False} for frame_id in accepted]
        )


def fileno(bus: can.BusABC) -> int:
    """The bus's descriptor for select, or -1 where it has none."""
    try:
        return bus.fileno()
    except (NotImplementedError, OSError, AttributeError):
        return -1


def message_info(codec: Codec, name: str, node: str) -> MessageInfo:
    """What the send and receive paths need of message `name`, seen from `node`."""
    message = codec.message(name)
    names = frozenset(s.name for s in message.signals)
    protected = codec.is_protected(name)
    crc = {s.name for s in message.signals if protected and s.name.endswith(FILLED_SUFFIXES)}
    counter = codec.counter_signal(name)
    bits = message.get_signal_by_name(counter).length if counter else 0
    required = names - crc
    # A message several nodes send (the NMT command: whichever is NMT master) carries no
    # node id of its sender, so another's frame is no duplicate of this board: not its own.
    own = message.senders == [node]
    return MessageInfo(names, required, counter, bits, own, required - {counter})


class Routing:
    """The node's bus objects, in drain order, with their receive tables.

    :param checks: (role, name) → the rolling-counter check of a received message; the
        tables fill it, the receive path and the supervision use it.
    """

    def __init__(
        self,
        board: Board,
        buses: Mapping[str, can.BusABC],
        codecs: Mapping[str, Codec],
        mode: Mode,
        timers: Timers,
        checks: dict[tuple[str, str], CounterCheck],
    ) -> None:
        self._board = board
        self._mode = mode
        self.buses: dict[str, can.BusABC] = {r: buses[r] for r in ROLE_ORDER if r in buses}
        self.codecs = dict(codecs)
        self._background = frozenset(board.background_buses())
        self.info: dict[tuple[str, str], MessageInfo] = {
            (role, name): message_info(codec, name, board.node)
            for role, codec in self.codecs.items()
            for name in codec.names
        }
        self.live = self._build_routes()
        self.dead: list[Route] = []  # routes of failed buses, until reopened
        self._changed()
        listened = self._build_listened(board.listens(), timers)
        for route in self.live:
            route.rx.update(self._build_rx(route, listened, timers, checks))
            program_acceptance_filters(route)

    def _build_routes(self) -> list[Route]:
        routes: list[Route] = []
        for role, bus in self.buses.items():
            for index, route in enumerate(routes):
                if route.bus is bus:
                    roles = (*route.roles, (role, self.codecs[role]))
                    routes[index] = Route(bus, roles, route.selectable)
                    break
            else:
                routes.append(Route(bus, ((role, self.codecs[role]),), fileno(bus) >= 0))
        return routes

    def _build_listened(self, listens: Iterable[str], timers: Timers) -> set[tuple[str, str]]:
        """The (role, name) this board receives: the messages whose DBC receivers (of the
        message or of any signal) include it, the heartbeats it consumes, what it watches
        and what `Board.listens` asks for beyond that."""
        if isinstance(listens, str):
            raise TypeError(
                f"{type(self._board).__name__}.listens() returned the string {listens!r}; "
                "return a set of message names"
            )
        node = self._board.node
        listened = {
            (role, message.name)
            for role, codec in self.codecs.items()
            for message in codec.db.messages
            if node in message.receivers or any(node in s.receivers for s in message.signals)
        }
        if self._mode is Mode.REALTIME:
            # The plant's tick is the lock-step clock; in real time the wall clock rules,
            # and a board that woke for it each period would take a core from the master
            # at the moment the tick's samples come. Listening to it still gets it.
            listened.discard((IO, TICK_FRAME))
        if VEHICLE in self.codecs:
            listened.update((VEHICLE, name) for name in timers.heartbeats)
        extra = set(listens)
        unknown = {n for n in extra if not any((role, n) in self.info for role in self.codecs)}
        if unknown:
            raise ValueError(
                f"node {node} listens to {sorted(unknown)}, in none of its buses' "
                f"databases ({sorted(self.buses)}); fix the name in listens() or give the "
                "node the bus that carries it"
            )
        extra.update(watch.name for watch in timers.watches)
        extra.update(self._board.supervised())
        listened.update((role, n) for n in extra for role in self.codecs if (role, n) in self.info)
        return listened

    def _build_rx(
        self,
        route: Route,
        listened: set[tuple[str, str]],
        timers: Timers,
        checks: dict[tuple[str, str], CounterCheck],
    ) -> dict[int, RxEntry]:
        """The receive table of one bus object: an ID goes to the first of its roles (in
        ROLE_ORDER) whose database defines it, as `Codec.name_of` would find it."""
        table: dict[int, RxEntry] = {}
        claimed: set[int] = set()
        lockstep = self._mode is Mode.LOCKSTEP
        for role, codec in route.roles:
            for message in codec.db.messages:
                if message.is_extended_frame or message.frame_id in claimed:
                    continue
                claimed.add(message.frame_id)
                key = (role, message.name)
                info = self.info[key]
                if not info.own and key not in listened:
                    continue  # foreign to this board, though its database defines it
                table[message.frame_id] = RxEntry(
                    role=role,
                    name=message.name,
                    codec=codec,
                    info=info,
                    key=key,
                    own=info.own,
                    tick=lockstep and role == IO and message.name == TICK_FRAME,
                    watches=tuple(w for w in timers.watches if w.name == message.name),
                    consumer=timers.heartbeats.get(message.name) if role == VEHICLE else None,
                    # A sporadic message's counter (an EMCY's) is only its truncated
                    # freshness, +1 a frame and 0 again when its sender restarts: SecOC
                    # judges its freshness, and there is no stream to count losses in.
                    check=(
                        checks.setdefault(key, CounterCheck(info.counter_bits))
                        if info.counter is not None and not info.own and message.cycle_time
                        else None
                    ),
                )
        return table

    # -- the live set ---------------------------------------------------------------------

    def _in_background(self, route: Route) -> bool:
        return all(role in self._background for role in route.names)

    def _changed(self) -> None:
        """After a route came or went: the drain order, and what the hot paths ask of it."""
        self.live.sort(key=self._drain_rank)
        # The buses whose frames wake the node; where none do, they are read in batches.
        self.waking = [r for r in self.live if not self._in_background(r)]
        self.background = [r for r in self.live if self._in_background(r)]
        self.all_background = len(self.live) > 1 and not self.waking

    def _drain_rank(self, route: Route) -> tuple[bool, int]:
        """Drain order: the board's background buses first, then ROLE_ORDER."""
        return (not self._in_background(route), ROLE_ORDER.index(route.names[0]))

    def route_of(self, role: str) -> Route:
        return next(r for r in (*self.live, *self.dead) if role in r.names)

    def fail(self, route: Route) -> None:
        """`route`'s bus object failed: no longer read, kept for its tables until reopened."""
        self.live.remove(route)
        self._changed()
        self.dead.append(route)

    def reopened(self, dead: Route, bus: can.BusABC) -> None:
        """A new bus object for the roles of a failed route, with the same tables."""
        route = Route(bus, dead.roles, fileno(bus) >= 0, rx=dead.rx)
        program_acceptance_filters(route)
        self.dead.remove(dead)
        self.live.append(route)
        self._changed()
        for role in route.names:
            self.buses[role] = bus
