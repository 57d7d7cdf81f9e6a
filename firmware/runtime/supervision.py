"""Bus supervision: a bus lost, back, reopened or given up; error frames.

A bus is lost when (a) its receive raises (``can.CanError``, ``OSError``: an adapter
unplugged, a driver gone), (b) an error frame carries SocketCAN's bus-off class bit
(``CAN_ERR_BUSOFF`` in the ID, as python-can's socketcan hands it over), or (c) every send
on it has failed for `firmware.runtime.transmit.SEND_FAILURE_LOST_S` (a transmit queue
that never drains: no ACK, nobody else on the bus). The node logs one line naming the role
and the cause, counts it (``bus_losses``) and calls `Board.on_bus_lost` for every role of
that bus object, whose frames make the board safe (zero torque, a fault bit, an emergency
frame on whatever still works). Then, per cause: (a) the bus object is shut down, frames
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
once per `ERROR_FRAME_LOG_INTERVAL_S`, with the count since the last such line.

The board's answers (`on_bus_lost`, `on_bus_back`) go to the outbox like every handler's:
a bus lost while sending is reported after the frames being sent, never in their middle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can

from firmware.boards.base import Board
from firmware.runtime.receive import Receiver
from firmware.runtime.routing import Route, Routing
from firmware.runtime.stats import NodeStats
from firmware.runtime.transmit import BUS_ERRORS, Outbox, one_line

# A child of the node's logger: what a service logs, it logs for its node.
log = logging.getLogger("firmware.runtime.node.supervision")

BUS_GRACE_S = 2.0  # default: how long a lost bus may take to come back before the node stops
REOPEN_INTERVAL_S = 0.1  # between attempts to reopen a failed bus
ERROR_FRAME_LOG_INTERVAL_S = 5.0
# SocketCAN error classes (linux/can/error.h), in the ID of an error frame.
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100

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
        self._error_log_at: float | None = None  # wall time of the last error-frame line
        self._error_frames_logged = 0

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
        self._stats.error_frames += 1
        now = self.wall()
        if self._error_log_at is None or now - self._error_log_at >= ERROR_FRAME_LOG_INTERVAL_S:
            log.warning(
                "%s: error frame on the %s bus (ID 0x%03X, data %s), %d in all since the "
                "last such line; further ones are counted for %.0f s before the next line",
                self._name,
                "+".join(route.names),
                msg.arbitration_id,
                bytes(msg.data).hex() or "none",
                self._stats.error_frames - self._error_frames_logged,
                ERROR_FRAME_LOG_INTERVAL_S,
            )
            self._error_log_at, self._error_frames_logged = now, self._stats.error_frames
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self.lost(route, LOST_BUS_OFF, "the controller went bus-off (error frame)")
        elif msg.arbitration_id & CAN_ERR_RESTARTED:
            self.frame_seen(route)

    # -- lost and back --------------------------------------------------------------------

    def lost(self, route: Route, kind: str, cause: str) -> None:
        """Take note of a lost bus, make the board safe, and (failed) drop the bus object."""
        roles = route.names
        loss = self.losses.get(roles[0])
        if loss is not None and (loss.kind == LOST_FAILED or kind != LOST_FAILED):
            return  # already lost, and the bus object is no worse off than known
        now = self.wall()
        fresh = loss is None
        if loss is None:
            loss = Loss(roles, kind, cause, now)
            for role in roles:
                self.losses[role] = loss
                self._stats.bus_losses[role] += 1
        else:  # a kept bus (bus-off, no ACK) has now failed outright; the board knows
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
            self._name,
            "+".join(roles),
            cause,
            plan,
        )
        if fresh:
            for role in roles:
                self._outbox.put(self._board.on_bus_lost(role, self._now()))

    def back(self, loss: Loss) -> None:
        for role in loss.roles:
            del self.losses[role]
        self._receiver.restart_roles(loss.roles)
        log.warning(
            "%s: the %s bus is back after %.2f s",
            self._name,
            "+".join(loss.roles),
            self.wall() - loss.since,
        )
        for role in loss.roles:
            self._outbox.put(self._board.on_bus_back(role, self._now()))

    # -- the poll's step ------------------------------------------------------------------

    def check(self) -> None:
        """Reopen failed buses when due; give up on those past their grace."""
        if self.failure is not None:
            return  # given up already: the stop is on its way
        now = self.wall()
        for loss in {id(x): x for x in self.losses.values()}.values():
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
            if loss.kind != LOST_NO_ACK:
                waits.append(loss.since + self._grace_s)
        return max(0.0, min(waits) - self.wall()) if waits else None
