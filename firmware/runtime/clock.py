"""The node's clock: what ``now`` is, in real time or in lock-step.

`Mode.REALTIME`: ``now = clock() - t0`` with t0 taken at `NodeClock.start`.

`Mode.LOCKSTEP`: ``now = TICK * TICK_PERIOD_US * 1e-6`` of the latest good PLANT_TICK on
the io bus (for the PLANT itself: of the latest PLANT_TICK it sent). Nothing runs between
ticks: a tick advances the clock (`NodeClock.advance`), which runs every deadline due by
then once at the tick's time (`firmware.runtime.timers.Timers.run_due`). The first tick
re-anchors every timer at its time, so a node that joins a running plant does not see a
burst of stale deadlines; a tick that goes back in time (the plant restarted) re-anchors
them there.

The wall clock stays the supervision's in both modes: a lost bus's grace is wall time.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from enum import IntEnum
from typing import Any, Protocol

# A child of the node's logger: what a service logs, it logs for its node.
log = logging.getLogger("firmware.runtime.node.clock")


class Mode(IntEnum):
    """How the nodes are clocked: the wall clock, or the plant's ticks."""

    REALTIME = 0
    LOCKSTEP = 1


TICK_FRAME = "PLANT_TICK"
# Deadlines are anchor + n·T while plant time is TICK·TICK_PERIOD_US·1e-6: the two roundings
# differ by ~1e-17 s, which must not push a deadline one tick late.
TIME_EPSILON_S = 1e-9


def tick_time(signals: Mapping[str, Any]) -> float:
    """The plant time [s] a PLANT_TICK's signals stand for."""
    return int(signals["TICK"]) * int(signals["TICK_PERIOD_US"]) * 1e-6


class Deadlines(Protocol):
    """What the clock drives: the node's timers."""

    def rebase(self, now: float) -> None: ...

    def run_due(self, now: float) -> None: ...


class NodeClock:
    """Real time from a monotonic clock, or the plant's time from its ticks."""

    def __init__(self, mode: Mode, clock: Callable[[], float], name: str) -> None:
        self.mode = mode
        self.wall = clock  # monotonic seconds; also the lost-bus grace's clock
        self._name = name  # for the log
        self._t0 = clock()
        self._lockstep_now = 0.0
        self._ticked = False  # lock-step: a first tick has set the time

    @property
    def now(self) -> float:
        """Seconds: since `start` (real time), or the plant's time (lock-step)."""
        if self.mode is Mode.LOCKSTEP:
            return self._lockstep_now
        return self.wall() - self._t0

    def start(self) -> None:
        """Real time starts now; lock-step time starts with the first tick."""
        if self.mode is Mode.REALTIME:
            self._t0 = self.wall()

    def advance(self, target: float, timers: Deadlines) -> None:
        """Lock-step: set plant time to `target` and run what is due by then."""
        if not self._ticked:
            self._ticked = True
            self._lockstep_now = target
            timers.rebase(target)
            log.debug("%s: first tick at %.6f s, timers anchored there", self._name, target)
            return
        if target < self._lockstep_now - TIME_EPSILON_S:
            log.warning(
                "%s: plant time went back from %.6f s to %.6f s (plant restarted?); "
                "restarting the node's timers from there",
                self._name,
                self._lockstep_now,
                target,
            )
            self._lockstep_now = target
            timers.rebase(target)
            return
        self._lockstep_now = max(self._lockstep_now, target)
        timers.run_due(self._lockstep_now)
