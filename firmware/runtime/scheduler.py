"""Every node in one process, in lock-step, deterministically (`escooter sim`, tests).

The nodes run on in-process buses (`firmware.runtime.inproc.InProcBus`, `inproc_buses`)
or on python-can ``virtual`` buses (`virtual_buses`, for tests that put their own virtual
bus objects on the same channels): one channel per role per run, each node with its own
bus objects on those channels. Both queue a frame at every other bus object of the channel
before `send` returns, in the sender's thread (python-can 4.6's ``VirtualBus.send`` puts a
copy into every other queue; `InProcBus.send` appends one shared read-only frame to every
other deque), and ``recv(0)`` takes from the bus's own queue without blocking. So a frame
sent by one node is waiting for every other node the moment `send` returns, and the only
ordering left to fix is the order in which the nodes read their queues: the order given to
`LockstepScheduler`.

Time is the plant's (`Mode.LOCKSTEP`): the PLANT node's own PLANT_TICK frames set its time
and every other node's, so the run is as deterministic as the boards are.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import can
from can.interfaces.virtual import VirtualBus

from firmware.boards.base import IO, VEHICLE
from firmware.runtime.clock import Mode
from firmware.runtime.inproc import InProcBus
from firmware.runtime.node import Node

log = logging.getLogger(__name__)


class SchedulerError(RuntimeError):
    """The nodes did not go quiet within the allowed rounds."""


@dataclass
class VirtualBusFactory:
    """Hands each node its own `VirtualBus` objects on this run's shared channels.

    ``factory()`` gives one bus per role; ``factory(["vehicle"])`` only some. Every call
    opens new bus objects (one queue each), so call it once per node.
    """

    roles: tuple[str, ...] = (VEHICLE, IO)
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)

    def channel(self, role: str) -> str:
        """The virtual channel of `role` in this run, e.g. ``vehicle-1f3a…``."""
        if role not in self.roles:
            raise ValueError(f"role {role!r} is not one of this run's roles {list(self.roles)}")
        return f"{role}-{self.run_id}"

    def __call__(self, roles: Iterable[str] | None = None) -> dict[str, can.BusABC]:
        wanted = self.roles if roles is None else tuple(roles)
        # receive_own_messages=False: a CAN controller does not receive its own frames.
        return {
            role: VirtualBus(channel=self.channel(role), receive_own_messages=False)
            for role in wanted
        }


def virtual_buses(
    roles: Sequence[str] = (VEHICLE, IO), run_id: str | None = None
) -> VirtualBusFactory:
    """A factory of virtual buses on fresh channels (``run_id`` defaults to a new UUID)."""
    if not roles:
        raise ValueError("virtual_buses needs at least one role")
    return VirtualBusFactory(tuple(roles), run_id if run_id is not None else uuid.uuid4().hex)


@dataclass
class InProcBusFactory(VirtualBusFactory):
    """As `VirtualBusFactory`, with `InProcBus` objects: the lock-step run's transport."""

    def __call__(self, roles: Iterable[str] | None = None) -> dict[str, can.BusABC]:
        wanted = self.roles if roles is None else tuple(roles)
        return {role: InProcBus(channel=self.channel(role)) for role in wanted}


def inproc_buses(
    roles: Sequence[str] = (VEHICLE, IO), run_id: str | None = None
) -> InProcBusFactory:
    """A factory of in-process buses on fresh channels (``run_id`` defaults to a new UUID)."""
    if not roles:
        raise ValueError("inproc_buses needs at least one role")
    return InProcBusFactory(tuple(roles), run_id if run_id is not None else uuid.uuid4().hex)


class LockstepScheduler:
    """Runs lock-step nodes that share in-process or virtual buses, one round after another.

    A round visits the nodes in the given order and lets each process every frame queued
    on its buses at that moment (`Node.drain`: io bus first, then vehicle). Frames a node
    sends during its turn are queued for the others at once; the nodes after it see them
    in the same round, the nodes before it in the next.
    """

    def __init__(self, nodes: Sequence[Node]) -> None:
        if not nodes:
            raise ValueError("LockstepScheduler needs at least one node")
        if len({id(node) for node in nodes}) != len(nodes):
            raise ValueError("LockstepScheduler got the same node twice")
        for node in nodes:
            if node.mode is not Mode.LOCKSTEP:
                raise ValueError(
                    f"{node} is in {node.mode.name}; the scheduler runs lock-step nodes only "
                    "(build it with mode=Mode.LOCKSTEP)"
                )
            for role, bus in node.buses.items():
                if not isinstance(bus, (InProcBus, VirtualBus)):
                    raise ValueError(
                        f"{node}'s {role} bus is {type(bus).__name__}; the scheduler's "
                        "determinism rests on buses that queue a frame at every receiver "
                        "before send returns (see inproc_buses(), virtual_buses())"
                    )
        self._nodes = list(nodes)
        self.rounds = 0  # rounds run so far, over all calls

    @property
    def nodes(self) -> list[Node]:
        return list(self._nodes)

    def start(self) -> None:
        """Start, in order, every node not started yet."""
        for node in self._nodes:
            if not node.started:
                node.start()

    def step(self) -> int:
        """One round; returns the frames processed in it."""
        self.rounds += 1
        return sum(node.drain() for node in self._nodes)

    def run_until_quiet(self, max_rounds: int | None = 1000) -> int:
        """Start the nodes if needed, then run rounds until one processes nothing.

        Returns the frames processed. Raises `SchedulerError` after `max_rounds` busy
        rounds (None: no limit), which means the nodes keep answering each other, e.g. a
        plant that ticks on by itself: raise the limit or stop it from the plant board.
        """
        if max_rounds is not None and max_rounds < 1:
            raise ValueError(f"max_rounds must be ≥ 1 or None, got {max_rounds}")
        self.start()
        total = 0
        rounds = 0
        while True:
            processed = self.step()
            total += processed
            rounds += 1
            if processed == 0:
                log.debug("quiet after %d rounds, %d frames", rounds, total)
                return total
            if max_rounds is not None and rounds >= max_rounds:
                raise SchedulerError(
                    f"still busy after {rounds} rounds ({total} frames): the nodes keep "
                    "answering each other; pass a larger max_rounds (or None) if the run "
                    "is meant to be that long"
                )

    def stop(self, max_rounds: int = 1000) -> None:
        """Stop the nodes in order (`Node.stop_node`: final frames, STOPPED heartbeat);
        after each, the nodes still running process what it sent until quiet, as they
        would on a real bus (a wheel sees the master's last frames)."""
        for index, node in enumerate(self._nodes):
            if node.stopped:
                continue
            node.stop_node()
            if not node.started:
                continue  # never started: it sent nothing, only its buses were shut
            running = [n for n in self._nodes[index + 1 :] if n.started and not n.stopped]
            for _ in range(max_rounds):
                if sum(n.drain() for n in running) == 0:
                    break
            else:
                log.warning("nodes still busy %d rounds after %s stopped", max_rounds, node)

    def __enter__(self) -> LockstepScheduler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
