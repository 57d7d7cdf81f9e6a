"""Bus supervision: a bus lost, back, reopened or given up; error frames.

A bus is lost when (a) its receive raises (``can.CanError``, ``OSError``: an adapter
unplugged, a driver gone), (b) its own controller went bus-off for longer than
`BUS_OFF_GRACE_S` (an error frame with SocketCAN's ``CAN_ERR_BUSOFF`` class bit in the ID
that `firmware.runtime.bus.error_frame_is_own` says is the bus's own, and no frame or
``CAN_ERR_RESTARTED`` since), or (c) every send on it has failed for
`firmware.runtime.transmit.SEND_FAILURE_LOST_S` (a transmit queue that never drains: no
ACK, nobody else on the bus). The node logs one line naming the role and the cause, counts
it (``bus_losses``) and calls `Board.on_bus_lost` for every role of that bus object, whose
frames make the board safe (zero torque, a fault bit, an emergency frame on whatever still
works). A bus-off back within `BUS_OFF_GRACE_S` is logged and counted
(``brief_bus_offs``), and the board never hears of it: shorter than the wheels' command
timeout, it cost no board a frame it acts on, and a balance loop latched for it would drop
the rider for nothing. Then, per cause: (a) the bus object is shut down, frames
for it are dropped and counted (``dropped_bus_lost``), and the node calls ``reopen(role)``
every `REOPEN_INTERVAL_S`; (b) the bus object is kept, and any frame received on it again
(or SocketCAN's ``CAN_ERR_RESTARTED``) means it is back; (c) the node keeps sending, and
the first send that succeeds means it is back. A bus back calls `Board.on_bus_back` (the
rolling-counter checks of its frames start afresh). A bus of cause (a) or (b) not back
within ``bus_grace_s`` of wall time (at once for (a) without ``reopen``) is given up:
`BusSupervisor.failure` says which and why, and the node stops (`run` returns through
`stop_node`: the board's stop frames, a STOPPED heartbeat, on the buses that still work).
Cause (c) never stops the node: a board alone on its bus waits for the others, safe, as a
CAN controller in error-passive keeps retrying.

Error frames never reach the board. They are counted (``error_frames``) and logged at most
once per `ERROR_FRAME_LOG_INTERVAL_S`, with the count since the last such line. One that
is not the bus's own (another sender's, on a bus with no controller behind it: the loopback
fallback, in-process and virtual buses, vcan) says nothing of this node's controller: it is
counted apart (``remote_error_frames``), logged apart, as a frame no genuine node sends,
and changes nothing else.

The board's answers (`on_bus_lost`, `on_bus_back`) go to the outbox like every handler's:
a bus lost while sending is reported after the frames being sent, never in their middle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can

from firmware.boards.base import Board
from firmware.boards.wheel import COMMAND_TIMEOUT_S
from firmware.runtime.bus import error_frame_is_own
from firmware.runtime.can_errors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, error_classes
from firmware.runtime.receive import Receiver
from firmware.runtime.routing import Route, Routing
from firmware.runtime.stats import NodeStats
from firmware.runtime.transmit import BUS_ERRORS, Outbox, one_line

# A child of the node's logger: what a service logs, it logs for its node.
log = logging.getLogger("firmware.runtime.node.supervision")

BUS_GRACE_S = 2.0  # default: how long a lost bus may take to come back before the node stops
REOPEN_INTERVAL_S = 0.1  # between attempts to reopen a failed bus
ERROR_FRAME_LOG_INTERVAL_S = 5.0
# How long the own controller may stay bus-off before the board is told (`on_bus_lost`):
# the wheels' command timeout (they judge the master by its TORQUE_CMD stream alone). A
# controller back from bus-off within it has cost no wheel a command it would act on.
BUS_OFF_GRACE_S = COMMAND_TIMEOUT_S

# Why a bus was lost (see the module docstring).
LOST_FAILED = "failed"  # receive raised: the bus object is shut down and reopened
LOST_BUS_OFF = "bus-off"  # the controller left the bus: kept, back on its next frame
LOST_NO_ACK = "no-ack"  # sends keep failing: kept, back on the next good send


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
class Loss:
    """A lost bus object, while the node waits for it to come back."""

    roles: tuple[str, ...]
    kind: str
    cause: str
    since: float  # wall clock
    next_attempt: float = 0.0
    attempts: int = 0
    last_error: str | None = None
    told: bool = False  # the board had `on_bus_lost` (a bus-off: only past the grace)


class _Throttle:
    """At most one log line per interval, saying how many events it stands for."""

    def __init__(self, interval_s: float) -> None:
        self._interval_s = interval_s
        self._at: float | None = None
        self._count = 0  # events since the last line, this one included

    def due(self, now: float) -> int:
        """Count one event; the events the line stands for when one is due now, else 0."""
        self._count += 1
        if self._at is not None and now - self._at < self._interval_s:
            return 0
        count, self._at, self._count = self._count, now, 0
        return count


class BusSupervisor:
    """Watches the node's buses and makes the board safe when one goes.

    :param now: the node's time, given to the board's handlers.
    :param wall: monotonic seconds, for the grace and the log's rate limit.
    :param request_stop: called once a bus is given up.
    """

    def __init__(
        self,
        node: str,
        board: Board,
        outbox: Outbox,
        routing: Routing,
        receiver: Receiver,
        stats: NodeStats,
        now: Callable[[], float],
        wall: Callable[[], float],
        reopen: Callable[[str], can.BusABC] | None,
        grace_s: float,
        request_stop: Callable[[], None],
    ) -> None:
        self._name = f"Node({node})"  # for the log, as the node names itself
        self._board = board
        self._outbox = outbox
        self._routing = routing
        self._receiver = receiver
        self._stats = stats
        self._now = now
        self.wall = wall
        self._reopen = reopen
        self._grace_s = grace_s
        self._request_stop = request_stop
        self.losses: dict[str, Loss] = {}  # by role: every role of a lost bus object
        self.failure: BusFailure | None = None
        self._bus_off_grace_s = BUS_OFF_GRACE_S
        # Separate lines: a flood of other senders' error frames must not hide the
        # controller's own, nor a storm of short bus-offs the rest.
        self._own_errors_log = _Throttle(ERROR_FRAME_LOG_INTERVAL_S)
        self._remote_errors_log = _Throttle(ERROR_FRAME_LOG_INTERVAL_S)
        self._brief_bus_off_log = _Throttle(ERROR_FRAME_LOG_INTERVAL_S)

    @property
    def lost_buses(self) -> Mapping[str, str]:
        """Role → why it is lost, for every role lost now."""
        return {role: f"{loss.kind}: {loss.cause}" for role, loss in self.losses.items()}

    # -- what the other services report ---------------------------------------------------

    def failed(self, role: str) -> bool:
        """True while `role`'s bus object is shut down, waiting to be reopened."""
        loss = self.losses.get(role)
        return loss is not None and loss.kind == LOST_FAILED

    def receive_failed(self, route: Route, error: BaseException, what: str = "receive") -> None:
        self.lost(route, LOST_FAILED, f"{what} failed: {one_line(error)}")

    def no_ack(self, role: str, cause: str) -> None:
        """Sends on `role` have kept failing (see the transmitter)."""
        if role not in self.losses:
            self.lost(self._routing.route_of(role), LOST_NO_ACK, cause)

    def sent_again(self, role: str) -> None:
        """A send on `role` succeeded after failures."""
        loss = self.losses.get(role)
        if loss is not None and loss.kind == LOST_NO_ACK:
            self.back(loss)

    def frame_seen(self, route: Route) -> None:
        """A frame came on `route`: a controller that went bus-off is back on the bus."""
        loss = self.losses.get(route.names[0])
        if loss is not None and loss.kind == LOST_BUS_OFF:
            self.back(loss)

    def error_frame(self, msg: can.Message, route: Route) -> None:
        """An error frame received on `route`: counted and logged; the bus's own bus-off
        starts a loss (told to the board past `BUS_OFF_GRACE_S`), its own restart ends one;
        another sender's changes nothing."""
        self._stats.error_frames += 1
        now = self.wall()
        bus = "+".join(route.names)
        classes = error_classes(msg)
        data = bytes(msg.data).hex() or "none"
        if not error_frame_is_own(route.bus, msg):
            self._stats.remote_error_frames += 1
            count = self._remote_errors_log.due(now)
            if count:
                log.warning(
                    "%s: error frame from another sender on the %s bus (ID 0x%03X: %s, data "
                    "%s): no node sends one, and it says nothing of this node's controller, "
                    "so it changes nothing; %d such in all since the last such line, further "
                    "ones are counted for %.0f s before the next line",
                    self._name,
                    bus,
                    msg.arbitration_id,
                    classes,
                    data,
                    count,
                    ERROR_FRAME_LOG_INTERVAL_S,
                )
            return
        count = self._own_errors_log.due(now)
        if count:
            log.warning(
                "%s: error frame on the %s bus (ID 0x%03X: %s, data %s), %d in all since the "
                "last such line; further ones are counted for %.0f s before the next line",
                self._name,
                bus,
                msg.arbitration_id,
                classes,
                data,
                count,
                ERROR_FRAME_LOG_INTERVAL_S,
            )
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self.lost(route, LOST_BUS_OFF, "the controller went bus-off (error frame)")
        elif msg.arbitration_id & CAN_ERR_RESTARTED:
            self.frame_seen(route)

    # -- lost and back --------------------------------------------------------------------

    def lost(self, route: Route, kind: str, cause: str) -> None:
        """Take note of a lost bus, make the board safe (a bus-off: once past its grace),
        and (failed) drop the bus object."""
        roles = route.names
        loss = self.losses.get(roles[0])
        if loss is not None and (loss.kind == LOST_FAILED or kind != LOST_FAILED):
            return  # already lost, and the bus object is no worse off than known
        now = self.wall()
        if loss is None:
            loss = Loss(roles, kind, cause, now)
            for role in roles:
                self.losses[role] = loss
        else:  # a kept bus (bus-off, no ACK) has now failed outright
            loss.kind, loss.cause = kind, cause
        if kind == LOST_FAILED:
            self._routing.fail(route)
            loss.next_attempt = now  # the first reopen at the next poll
            try:
                route.bus.shutdown()
            except BUS_ERRORS as error:  # e.g. slcan writes its close command to a dead port
                log.debug(
                    "%s: shutting down the failed %s bus: %s", self._name, "+".join(roles), error
                )
        if kind == LOST_BUS_OFF:
            log.warning(
                "%s: the controller of the %s bus went bus-off: the board is told if it is "
                "not back within %.0f ms",
                self._name,
                "+".join(roles),
                1e3 * self._bus_off_grace_s,
            )
            return  # `check` tells the board once the grace is over
        self._tell(loss)

    def _tell(self, loss: Loss) -> None:
        """Log the loss, count it, and (once) have the board make itself safe."""
        plan = {
            LOST_FAILED: (
                f"reopening it for up to {self._grace_s:.1f} s"
                if self._reopen is not None
                else "nothing can reopen it: stopping"
            ),
            LOST_BUS_OFF: f"waiting up to {self._grace_s:.1f} s for it to come back",
            LOST_NO_ACK: "waiting for a send to succeed",
        }[loss.kind]
        log.warning(
            "%s: lost the %s bus (%s): board in safe state, %s",
            self._name,
            "+".join(loss.roles),
            loss.cause,
            plan,
        )
        if loss.told:
            return  # the board knows: a kept bus that has now failed outright
        loss.told = True
        for role in loss.roles:
            self._stats.bus_losses[role] += 1
        for role in loss.roles:
            self._outbox.put(self._board.on_bus_lost(role, self._now()))

    def back(self, loss: Loss) -> None:
        for role in loss.roles:
            del self.losses[role]
        # Frames were missed while the bus was down, not lost in transit.
        self._receiver.restart_roles(loss.roles)
        lasted = self.wall() - loss.since
        if not loss.told and lasted >= self._bus_off_grace_s:
            self._tell(loss)  # past its grace before a poll's `check` saw it (a stall)
        if not loss.told:  # a bus-off back within its grace: the board never knew
            for role in loss.roles:
                self._stats.brief_bus_offs[role] += 1
            count = self._brief_bus_off_log.due(self.wall())
            if count:
                log.warning(
                    "%s: the controller of the %s bus is back from bus-off after %.1f ms, "
                    "within %.0f ms: the board was not told; %d such in all since the last "
                    "such line",
                    self._name,
                    "+".join(loss.roles),
                    1e3 * lasted,
                    1e3 * self._bus_off_grace_s,
                    count,
                )
            return
        log.warning("%s: the %s bus is back after %.2f s", self._name, "+".join(loss.roles), lasted)
        for role in loss.roles:
            self._outbox.put(self._board.on_bus_back(role, self._now()))

    # -- the poll's step ------------------------------------------------------------------

    def check(self) -> None:
        """Reopen failed buses when due; give up on those past their grace."""
        if self.failure is not None:
            return  # given up already: the stop is on its way
        now = self.wall()
        for loss in {id(x): x for x in self.losses.values()}.values():
            if not loss.told and now - loss.since >= self._bus_off_grace_s:
                self._tell(loss)  # a bus-off past its grace
            if loss.kind == LOST_FAILED and self._reopen is not None and now >= loss.next_attempt:
                if self._try_reopen(loss):
                    continue
                now = self.wall()
            stuck = loss.kind == LOST_FAILED and self._reopen is None
            if loss.kind != LOST_NO_ACK and (stuck or now - loss.since >= self._grace_s):
                self._give_up(loss, now)
                return

    def _try_reopen(self, loss: Loss) -> bool:
        assert self._reopen is not None
        dead = self._routing.route_of(loss.roles[0])
        try:
            bus = self._reopen(loss.roles[0])
        # Whatever the caller's opener raises means "not yet"; it is kept for the report.
        except Exception as error:
            loss.attempts += 1
            loss.last_error = one_line(error)
            loss.next_attempt = self.wall() + REOPEN_INTERVAL_S
            for role in loss.roles:
                self._stats.reopen_attempts[role] += 1
            log.debug("%s: reopening the %s bus failed: %s", self._name, loss.roles[0], error)
            return False
        self._routing.reopened(dead, bus)
        log.info("%s: reopened the %s bus: %s", self._name, "+".join(loss.roles), bus.channel_info)
        self.back(loss)
        return True

    def _give_up(self, loss: Loss, now: float) -> None:
        self.failure = BusFailure(
            loss.roles, loss.kind, loss.cause, now - loss.since, loss.attempts, loss.last_error
        )
        log.warning("%s: %s: stopping", self._name, self.failure)
        self._request_stop()

    def wait_s(self) -> float | None:
        """Wall seconds until `check` has something to do; None when no bus is lost."""
        waits = []
        for loss in self.losses.values():
            if loss.kind == LOST_FAILED and self._reopen is not None:
                waits.append(loss.next_attempt)
            if not loss.told:
                waits.append(loss.since + self._bus_off_grace_s)
            if loss.kind != LOST_NO_ACK:
                waits.append(loss.since + self._grace_s)
        return max(0.0, min(waits) - self.wall()) if waits else None
