"""The master's watch on what its controller uses: the IMU sample and each wheel's status
timed out at STATUS_TIMEOUT_PERIODS control periods (issue 12 §3), and the samples read
too late to run (§5).

A lapse alone proves nothing: the plant may have stopped, or this board may have been
descheduled with its buses full. So a lapsed watch is a fault only while the other half of
the hardware shows the plant running: the wheels' statuses (answers to encoder samples)
for the IMU, the IMU for a wheel, gone on RUNNING_TICKS ticks past the last one heard of
the silent stream. A heartbeat alone never keeps a wheel alive.

The IMU sample carries TICK_LOW (the tick mod 2**16), a wheel's status only its 4-bit
rolling counter (the tick mod 16): the status is placed at the tick nearest the IMU's, so
the two can be compared. A status read after its freshness window (from a backlog) keeps
its watch alive but is not placed: its counter may be any number of wraps behind.

A sample read after its freshness window (the board stalled, its buses hold a backlog) is
counted and its period skipped, not run late; while such a run lasts, nothing the board
has read proves a silence, and no lapse is judged.

Pure logic, no clock: the board's timers say when a watch lapsed, the board says whether
it is armed and which frames are late, and makes the faults' frames
(`firmware.boards.master.MasterBoard`).
"""

from __future__ import annotations

from collections.abc import Iterable

from can_db import counter_modulo

IMU_WATCHED = "IMU_ACCEL"  # one of the IMU's two frames stands for the sample's arrival
# What the controller uses times out after this many periods (issue 12 §3); a watchdog
# lapse is a fault only while the other half of the hardware shows the plant running:
# the wheels' statuses (answers to encoder samples) for the IMU, the IMU for a wheel.
STATUS_TIMEOUT_PERIODS = 3
# The ticks the IMU (or the wheels) must have gone on past the silent one: the watchdog's
# 3 periods. Judged when the watchdog lapses, after the node has read all its buses (the
# io bus before the vehicle bus: a status may be read ticks ahead of an IMU sample that
# came in between, so fewer would take a master descheduled for two periods mid-read for
# a silent IMU), and again at each status task while it stays lapsed; never while the
# board itself has heard nothing for its LIVE_PERIODS (it stalled: its buses hold a
# backlog).
RUNNING_TICKS = 3
TICK_MODULO = 1 << 16  # TICK_LOW
STATUS_COUNTER_MODULO = counter_modulo("WHEEL_STATUS_L")  # WHEEL_STATUS_COUNTER


def ticks_past(tick: int | None, since: int | None) -> int:
    """How many ticks `tick` is after `since` (TICK_LOW wraps); 0 when it is not."""
    if tick is None or since is None:
        return 0
    ahead = (tick - since) % TICK_MODULO
    return ahead if ahead < TICK_MODULO // 2 else 0


class SampleWatch:
    """The last tick heard of the IMU and of each wheel's status (unwrapped against the
    IMU's), and which watches have lapsed, named as the board's watches: IMU_WATCHED and
    WHEEL_STATUS_<side>."""

    def __init__(self, sides: Iterable[str]) -> None:
        self._imu_tick: int | None = None
        self._status_tick: dict[str, int | None] = dict.fromkeys(sides)
        self._lapsed: set[str] = set()
        self.stale_periods = 0  # periods skipped, their samples already stale
        self.longest_stall_s = 0.0  # the oldest stale sample's age
        self._stale_run: tuple[int, float] = (0, 0.0)  # skipped in a row, the oldest's age

    def imu_heard(self, tick: int) -> None:
        """An IMU sample of TICK_LOW `tick`, late or not: the IMU is alive."""
        self._imu_tick = tick
        self._lapsed.discard(IMU_WATCHED)

    def status_heard(self, side: str, counter: int, late: bool) -> None:
        """A status of wheel `side` with rolling counter `counter`; `late`: read after its
        freshness window."""
        self._lapsed.discard(f"WHEEL_STATUS_{side}")
        if late:
            return  # a backlog's: its 4-bit counter cannot be placed against the IMU's tick
        if self._imu_tick is None:
            self._status_tick[side] = counter
            return
        # The 4-bit counter is the tick mod 16: the tick nearest the IMU's.
        ahead = (counter - self._imu_tick) % STATUS_COUNTER_MODULO
        if ahead >= STATUS_COUNTER_MODULO // 2:
            ahead -= STATUS_COUNTER_MODULO
        self._status_tick[side] = self._imu_tick + ahead

    def lapse(self, watched: str) -> None:
        """The board's watchdog on `watched` ran out; it stays lapsed until heard again."""
        self._lapsed.add(watched)

    def stale(self, first: bool, age: float) -> None:
        """A sample `age` s old, read after its freshness window; `first`: the first of its
        tick's frames (IMU_ACCEL), which counts the period skipped."""
        if first:
            self.stale_periods += 1
            count, oldest = self._stale_run
            self._stale_run = (count + 1, max(oldest, age))
        self.longest_stall_s = max(self.longest_stall_s, age)

    def caught_up(self) -> tuple[int, float] | None:
        """A fresh first sample of a tick: the run of stale periods it ends, (how many, the
        oldest sample's age), or None if there was none."""
        if not self._stale_run[0]:
            return None
        run, self._stale_run = self._stale_run, (0, 0.0)
        return run

    def overdue(self) -> list[str]:
        """The lapsed watches, in name order, that the other half of the hardware shows
        silent while the plant runs: RUNNING_TICKS or more past their last tick."""
        if self._stale_run[0]:
            return []  # the board is behind its own samples: what it read proves nothing
        return [w for w in sorted(self._lapsed) if self._running_past(w) >= RUNNING_TICKS]

    def _running_past(self, watched: str) -> int:
        """How many ticks the other half has gone on past the last heard of `watched`."""
        if watched == IMU_WATCHED:
            newest = max((t for t in self._status_tick.values() if t is not None), default=None)
            return ticks_past(newest, self._imu_tick)
        return ticks_past(self._imu_tick, self._status_tick[watched[-1]])
