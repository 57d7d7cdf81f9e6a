"""The emulated dsPIC runtime: one `Board` bound to its CAN buses.

A `Node` owns everything a board must not touch (`firmware.boards.base`): the clock, the
codecs, the event loop, the periodic tasks, the heartbeat producer and consumer and the
command watchdogs. It is the wiring of the runtime's services, one module each, as
CANopenNode has one file per service, all run from one documented ``CO_process``:

- `firmware.runtime.routing`: the bus objects in drain order, the receive tables compiled
  once at construction, the acceptance filters programmed from them;
- `firmware.runtime.receive`: decoding and the E2E checks (CRC, range, rolling counter) of
  a received frame, into the board's `Received`, and the E2E supervision a board asks for
  (`supervise_board`);
- `firmware.runtime.transmit`: the outbox, encoding with the rolling counters, bursts,
  send failures;
- `firmware.runtime.timers`: periodic tasks, heartbeat producer and consumer, watchdogs;
- `firmware.runtime.clock`: real time, or the plant's time from its ticks (lock-step);
- `firmware.runtime.supervision`: a bus lost, back, reopened or given up; error frames;
- `firmware.runtime.waiting`: the select on the buses and the wake-up of a stop request;
- `firmware.runtime.stop_request`: SIGINT/SIGTERM, a stop asked from another thread;
- `firmware.runtime.stats`: what the node counts (`NodeStats`).

The poll
    `poll` runs the services in this fixed order:

    1. receive: wait (`waiting`) for a frame, the next deadline (real time), the next
       reopen or grace of a lost bus, or the timeout, whichever comes first, unless the
       last drain stopped at its cap; then drain every bus, the board's background buses
       first (in real time last, after step 2), then io, then vehicle (a tick must advance
       time before the vehicle frames queued with it are handled), each frame one step:
       supervision (a bus-off bus heard again is back), receive (decode and check), for a
       good lock-step PLANT_TICK the clock (which runs the timers due by it), the timers
       fed (watchdogs, heartbeat consumer), then `Board.on_frame`;
    2. timers, in real time: heartbeat-consumer checks, watchdogs, tasks by name,
       heartbeat producer, each due one at ``now`` and each a step of its own; then, in
       real time, the background buses step 1 left: what a board only records never
       delays a frame it acts on or a deadline;
    3. supervision, while a bus is lost: reopen when due, give up past the grace.

    `drain` (the lock-step scheduler's turn) is step 1 without the wait; `start`,
    `stop_node` and `send` are steps of their own.

One step, one send
    Handlers return frames; nothing transmits from inside a receive or a timer. The services
    put what the board's handlers return into the outbox, and when the step is over the node
    sends its batches in the order the handlers were called, each batch's frames per bus in
    one burst (`transmit`). For a received frame that order is: `on_bus_back` (bus-off
    over), the timers due by a tick (as in 2.), `on_node_back`, `on_frame`: the order in
    which the runtime sent them when it still sent every answer the moment it came, so the
    wire sees the same frames in the same order (the lock-step run equals ``escooter sim``
    float for float). A bus found lost while sending reports `on_bus_lost` once the
    step's other frames are out, not between them.

    The PLANT is the lock-step clock: a PLANT_TICK it sends sets its own time once the
    step's frames are all out (the tick and its samples), so its timers never split a
    tick's frames; what that time makes due is sent the same way, and so on, in a loop,
    not by re-entering the send.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import can

import can_db
from can_db.codec import Codec
from firmware.boards.base import IO, VEHICLE, Board, Frame, NmtState, Received
from firmware.runtime.clock import TICK_FRAME, Mode, NodeClock, tick_time
from firmware.runtime.e2e_supervision import E2EState
from firmware.runtime.receive import Receiver, supervise_board
from firmware.runtime.routing import (
    PLANT_NODE,
    ROLE_ORDER,
    Route,
    Routing,
    default_codec,
    nonblocking_receiver,
)
from firmware.runtime.stats import NodeStats
from firmware.runtime.stop_request import StopRequest
from firmware.runtime.supervision import BUS_GRACE_S, BusFailure, BusSupervisor
from firmware.runtime.timers import Timers, positive
from firmware.runtime.transmit import BUS_ERRORS, Outbox, Transmitter
from firmware.runtime.waiting import BACKGROUND_BATCH_S, MAX_WAIT_S, Waiter

# What other modules import from here (the node is the runtime's front door).
__all__ = [
    "BACKGROUND_BATCH_S",
    "BUS_ERRORS",
    "BUS_GRACE_S",
    "BusFailure",
    "Node",
    "NodeStats",
    "nonblocking_receiver",
]

log = logging.getLogger(__name__)

MAX_FRAMES_PER_POLL = 1000  # per bus: a flooded bus must not starve the timers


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
        bus failed (see `firmware.runtime.supervision`). None: a failed bus is given up at
        once.
    :param bus_grace_s: how long (wall time) a lost bus may take to come back before the
        node gives up and stops.
    :param e2e_overrides: `firmware.runtime.e2e_supervision.E2EConfig` fields for every
        supervised message (a bench of threads in one process may widen the tolerances).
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
        e2e_overrides: Mapping[str, Any] | None = None,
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
        given = dict(codecs or {})
        codecs = {
            role: given[role] if role in given else default_codec(role)
            for role in ROLE_ORDER
            if role in buses
        }
        known_nodes = {n.name for codec in codecs.values() for n in codec.db.nodes}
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
        grace_s = positive(board.node, "bus_grace_s", bus_grace_s)
        if self.mode is Mode.LOCKSTEP and IO not in buses:
            raise ValueError(
                f"node {board.node} is in lock-step but has no {IO!r} bus, so no PLANT_TICK "
                f"and no clock: give it the io bus (the same bus object as {VEHICLE!r} "
                "where one bus carries both databases)"
            )

        # The services, each given only what it works with.
        self._outbox = Outbox()
        self._clock = NodeClock(self.mode, clock, str(self))
        self._receiver = Receiver(self.stats, node=board.node, realtime=self.mode is Mode.REALTIME)
        self._timers = Timers(
            board,
            self._outbox,
            self.stats,
            known_names={name for codec in codecs.values() for name in codec.names},
            roles=list(codecs),
            heartbeat_period_s=heartbeat_period_s,
            restart_counters=self._receiver.restart_message,
        )
        self._routing = Routing(
            board, buses, codecs, self.mode, self._timers, self._receiver.checks
        )
        supervise_board(board, codecs, self._receiver, e2e_overrides)
        self._supervisor = BusSupervisor(
            board.node,
            board,
            self._outbox,
            self._routing,
            self._receiver,
            self.stats,
            now=lambda: self.now,
            wall=clock,
            reopen=reopen,
            grace_s=grace_s,
            request_stop=self.request_stop,
        )
        self._transmitter = Transmitter(
            board.node,
            self._routing.buses,
            codecs,
            self._routing.info,
            self.stats,
            self._supervisor,
        )
        self._waiter = Waiter(
            self._routing,
            self._supervisor,
            board.wake_on_background,
            take=self._take,
            handle=self._receive,
            stopping=lambda: self._stop.requested,
        )
        # In lock-step a PLANT_TICK the node sends (the PLANT's) sets its own time.
        self._sends_time = self.mode is Mode.LOCKSTEP
        self._backlog = True  # a drain stopped at its cap: frames may wait unseen by select
        self._started = False
        self._stopped = False
        # A plain flag, not a threading.Event: a signal handler sets it, and Event.set takes a
        # lock that the handler may have interrupted (a second signal inside the first
        # handler's Event.set deadlocked a node for good).
        self._stop = StopRequest(self._waiter.wake)

    # -- what the node shows --------------------------------------------------------------

    @property
    def now(self) -> float:
        """Seconds: since `start` (real time), or the plant's time (lock-step)."""
        return self._clock.now

    @property
    def started(self) -> bool:
        return self._started

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def buses(self) -> Mapping[str, can.BusABC]:
        return dict(self._routing.buses)

    @property
    def lost_buses(self) -> Mapping[str, str]:
        """Role → why it is lost, for every role lost now (`firmware.runtime.supervision`)."""
        return self._supervisor.lost_buses

    @property
    def failure(self) -> BusFailure | None:
        """The bus the node gave up on, and why; None while it has not."""
        return self._supervisor.failure

    def next_deadline(self) -> float | None:
        """The earliest pending deadline in node time, None when nothing is pending."""
        return self._timers.next_deadline()

    # -- one step, one send ---------------------------------------------------------------

    def _flush(self) -> None:
        """Send what the step's handlers returned, in order (see "One step, one send")."""
        batches = self._outbox.batches
        send = self._transmitter.send
        while batches:
            own_tick: float | None = None
            while batches:
                sent = send(batches.popleft())
                if self._sends_time:
                    for frame in sent:
                        if frame.name == TICK_FRAME and frame.bus == IO:
                            tick = tick_time(frame.signals)
                            own_tick = tick if own_tick is None else max(own_tick, tick)
            if own_tick is not None:
                self._clock.advance(own_tick, self._timers)  # may fill the outbox again

    def _receive(self, msg: can.Message, route: Route) -> None:
        """One step: one received frame, in the order of the module docstring."""
        if msg.is_error_frame:
            self._supervisor.error_frame(msg, route)
        else:
            if self._supervisor.losses:
                self._supervisor.frame_seen(route)
            accepted = self._receiver.accept(msg, route, self._clock.now)
            if accepted is not None and accepted.entry.own and accepted.duplicate_of:
                # A frame of this board's own id from another sender: the board's only.
                name = accepted.entry.name
                self._outbox.put(
                    self.board.on_duplicate(name, accepted.duplicate_of, self.now, accepted.proven)
                )
            elif accepted is not None:
                entry, signals, fault = accepted.entry, accepted.signals, accepted.fault
                e2e = accepted.e2e
                usable = e2e is None or e2e.usable
                if fault is None and usable:
                    if entry.tick:
                        self._clock.advance(tick_time(signals), self._timers)
                    now = self._clock.now
                    if entry.watches or entry.consumer is not None:
                        self._timers.heard(entry.watches, entry.consumer, now)
                else:
                    now = self._clock.now
                board = self.board
                if accepted.duplicate_of is not None:
                    self._outbox.put(
                        board.on_duplicate(entry.name, accepted.duplicate_of, now, accepted.proven)
                    )
                if e2e is not None and e2e.state is not e2e.before:
                    if e2e.state is E2EState.INVALID:
                        cause = self._receiver.supervisors[entry.name][0].cause
                        log.warning(
                            "%s: %s is INVALID (%s): its frames are not used",
                            self,
                            entry.name,
                            cause.value if cause else "?",
                        )
                        self._outbox.put(
                            board.on_e2e_invalid(entry.name, cause.value if cause else "", now)
                        )
                    elif e2e.before is E2EState.INVALID:
                        log.warning("%s: %s is VALID again", self, entry.name)
                        self._outbox.put(board.on_e2e_valid(entry.name, now))
                received = Received(
                    Frame(entry.role, entry.name, signals),
                    fault,
                    accepted.lost,
                    None if e2e is None else e2e.status.value,
                    usable,
                    accepted.age,
                    accepted.authenticated,
                    accepted.source,
                )
                self._outbox.put(board.on_frame(received, now))
        if self._outbox.batches:
            self._flush()

    def _take(self, route: Route) -> can.Message | None:
        """The route's next frame, or None; a receive that fails loses the bus."""
        try:
            return route.take()
        except BUS_ERRORS as error:
            self._supervisor.receive_failed(route, error)
            self._flush()  # the board's safe-state frames
            return None

    def send(self, frames: Iterable[Frame]) -> None:
        """Send frames from outside a board handler, exactly as if a handler had returned
        them (e.g. the plant's runner re-sending a tick after a lock-step timeout)."""
        self._require_running("send")
        self._outbox.put(list(frames))
        self._flush()

    # -- the poll -------------------------------------------------------------------------

    def _drain_route(self, route: Route, limit: int | None) -> int:
        count = 0
        take = self._take
        receive = self._receive
        while limit is None or count < limit:
            msg = take(route)
            if msg is None:
                return count
            count += 1
            receive(msg, route)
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
        if self._routing.all_background:
            return self._drain_merged(limit_per_bus)
        return self._drain_routes(self._routing.live, limit_per_bus)

    def _read(self, background_later: bool) -> int:
        """Step 1's drain: every bus, or (`background_later`) the buses that wake it."""
        if not background_later:
            return self.drain(MAX_FRAMES_PER_POLL)
        self._backlog = False
        return self._drain_routes(self._routing.waking, MAX_FRAMES_PER_POLL)

    def _drain_routes(self, routes: list[Route], limit: int | None) -> int:
        # A copy: a bus that fails here leaves the list.
        return sum(self._drain_route(route, limit) for route in list(routes))

    def _drain_merged(self, limit: int | None) -> int:
        """A batch off several buses, processed in time-stamp order: read one bus after
        the other, a lock-step tick on the io bus would otherwise run the timers before
        the vehicle frames sent before it are seen (a status watchdog would lapse)."""
        batch: list[tuple[float, int, can.Message, Route]] = []
        for route in list(self._routing.live):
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
            self._receive(msg, route)
        return len(batch)

    def poll(self, timeout: float | None = 0.0) -> int:
        """Wait up to `timeout` s (None: until something happens) for frames, process all
        available, then (real time) run the due timers, then supervise lost buses: the
        fixed order of the module docstring. Returns the frames processed.

        In real time the wait never extends past the next deadline.
        """
        self._require_running("poll")
        # Each poll ends with every bus read empty: the wait's select sees anything new, so
        # a first look (one empty receive per bus) is needed only after a capped drain.
        # In real time what a board only records never delays a deadline: its background
        # buses are read once the timers due have run (the plant's tick waited behind the
        # master's reports, its jitter p99 0.22–0.29 ms, 0.06–0.09 ms after).
        background_later = self.mode is Mode.REALTIME and bool(self._routing.waking)
        processed = self._read(background_later) if self._backlog else 0
        supervisor = self._supervisor
        if processed == 0:
            wait = timeout
            if self.mode is Mode.REALTIME:
                deadline = self._timers.next_deadline()
                if deadline is not None:
                    until = max(0.0, deadline - self.now)
                    wait = until if wait is None else min(wait, until)
            if supervisor.losses:
                until = supervisor.wait_s()
                if until is not None:
                    wait = until if wait is None else min(wait, until)
            processed = self._waiter.wait(wait)
            self._flush()  # a bus lost in the wait: the board's safe-state frames
            processed += self._read(background_later)
        if self.mode is Mode.REALTIME:
            # Each timer is a step of its own here: a task's frames leave when it returns,
            # not behind the tasks after it (a TORQUE_CMD must not wait for a status task).
            self._timers.run_due(self.now, each=self._flush)
        if background_later:
            processed += self._drain_routes(self._routing.background, MAX_FRAMES_PER_POLL)
        if supervisor.losses:
            supervisor.check()
            self._flush()
        return processed

    # -- life cycle -----------------------------------------------------------------------

    def _require_running(self, what: str) -> None:
        if not self._started:
            raise RuntimeError(f"{self}: call start() before {what}()")
        if self._stopped:
            raise RuntimeError(f"{self}: {what}() after stop_node(); build a new Node")

    def start(self) -> None:
        """Start the board: `board.start(now)`'s frames, then the first heartbeat."""
        if self._started:
            raise RuntimeError(f"{self}: start() called twice")
        self._clock.start()
        now = self.now
        self._timers.rebase(now)
        self._started = True
        log.info(
            "%s up in %s on %s",
            self,
            self.mode.name.lower(),
            ", ".join(f"{role}={bus.channel_info}" for role, bus in self._routing.buses.items()),
        )
        self._outbox.put(self.board.start(now))
        self._flush()  # the PLANT's first tick sets its time before the boot-up
        self._timers.send_heartbeat(self.board.nmt)  # the boot-up message, at once (CiA 301)
        self._flush()

    def run(self, stop: threading.Event | None = None) -> None:
        """Start (if not yet), loop on `poll` until `stop` is set or a stop is requested
        (`request_stop`, SIGINT/SIGTERM, a lost bus given up: then `failure` says why),
        then `stop_node`. Also stops the node cleanly (zero-torque frames, STOPPED
        heartbeat) when a board handler raises."""
        if not self._started:
            self.start()
        try:
            while not self._stop.requested and not (stop is not None and stop.is_set()):
                self.poll(MAX_WAIT_S)
            if self._stop.requested and self.failure is None:
                log.info("%s: stop requested", self)
        finally:
            self.stop_node()

    def request_stop(self) -> None:
        """Ask `run` to stop soon; safe from another thread and from a signal handler."""
        self._stop.request()

    @property
    def stop_requested(self) -> bool:
        return self._stop.requested

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a clean stop of `run`; a second one raises
        KeyboardInterrupt, for a board stuck in a handler. Main thread only."""
        self._stop.install_signal_handlers()

    def stop_node(self) -> None:
        """Send `board.stop(now)`'s frames, then a heartbeat saying STOPPED, then shut the
        buses down. Sends are synchronous on every backend used here, so nothing is left
        queued in this process; safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self._started:
                self._outbox.put(self.board.stop(self.now))
                self._flush()
                self._timers.send_heartbeat(NmtState.STOPPED)
                self._flush()
        finally:
            for route in self._routing.live:  # the failed ones are shut down already
                try:
                    route.bus.shutdown()
                except BUS_ERRORS as error:
                    log.warning("%s: shutting down %s failed: %s", self, route.bus, error)
            self._waiter.close()
            self._stop.restore_signal_handlers()
            log.info("%s stopped", self)

    def __repr__(self) -> str:
        return f"Node({self.board.node})"

    __str__ = __repr__
