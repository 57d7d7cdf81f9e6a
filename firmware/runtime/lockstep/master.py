"""The master board as the lock-step clock runs it: one control period per plant tick, in
tick order, each with the wheels' statuses of the tick before it.

A control period of tick k needs k's three samples (io bus) and both wheels' status of
k − 1 (rolling counter k − 1 mod 16, vehicle bus). The statuses were sent before the plant
could start tick k, but on the other bus, so they may be read after k's samples; and the
wheels drive with a command of an earlier tick, so the plant may publish k + 1 before this
board has read k's statuses. So samples wait per tick, and the periods run in tick order,
each with the statuses of the tick before it, whatever order the two buses are read in:
the same trajectory as ``escooter sim``, float for float. A sample of a tick repeated
while that tick still waits means a status was lost: the tick runs (and any before it)
with the latest statuses, rather than hang the loop (counted in `waits`); a tick whose own
sample was lost is skipped (`skipped`: the wheels drive it with the latest command).

The reports go with the control periods, not as timers: MASTER_STATUS with every fourth
(its 20 ms at 200 Hz) and MASTER_ADAPT with every eighth (40 ms), carrying that period's
estimates, before its TORQUE_CMD, and MASTER_YAW after it (a diagnostic frame need not
delay the command).
"""

from __future__ import annotations

from collections.abc import Mapping

from firmware.boards.base import VEHICLE, Frame
from firmware.boards.master import (
    COUNTER_MODULO,
    SAMPLES,
    SIDES,
    MasterBoard,
    MasterBoardConfig,
    wheel_status,
)
from firmware.samples import WheelStatus

STATUS_EVERY_TICKS = 4  # the 20 ms of MASTER_STATUS and MASTER_YAW at the 200 Hz rate
ADAPT_EVERY_TICKS = 8  # the 40 ms of MASTER_ADAPT


class LockstepMaster(MasterBoard):
    def __init__(self, config: MasterBoardConfig) -> None:
        super().__init__(config)
        # The samples of the ticks not run yet, by TICK_LOW, oldest first.
        self._waiting: dict[int, dict[str, Mapping[str, float]]] = {}
        self.waits = 0  # control periods run without a wheel status of the previous tick
        self.skipped = 0  # ticks never run, a sample of theirs lost

    def tasks(self) -> Mapping[str, float]:
        return {}  # the reports go with the control periods (`_with_reports`)

    def background_buses(self) -> frozenset[str]:
        # The wheels' frames are read when the samples wake the board (before them): the
        # statuses a period needs came before its samples, and the master need not take a
        # core from the plant and the wheels for each.
        return frozenset({VEHICLE})

    def wake_on_background(self) -> bool:
        # A tick whose samples are in waits for a status not read yet.
        return any(len(samples) == len(SAMPLES) for samples in self._waiting.values())

    def _heard_lately(self, now: float) -> bool:
        return True  # time moves only with the plant's ticks: this board cannot stall

    def _collect(self, tick: int, name: str, signals: Mapping[str, float]) -> list[Frame]:
        samples = self._waiting.setdefault(tick, {})
        repeated = name in samples
        samples[name] = signals
        # A repeated sample of a tick still waiting: a wheel status was lost. Run it (and
        # any tick before it) with the latest statuses rather than hang.
        return self._run_waiting(force=tick if repeated else None)

    def _maybe_control(self) -> list[Frame]:
        return self._run_waiting(force=None)

    def _run_waiting(self, force: int | None) -> list[Frame]:
        out: list[Frame] = []
        while self._waiting:
            tick, samples = next(iter(self._waiting.items()))
            if len(samples) < len(SAMPLES):
                if force is None or tick == force:
                    break
                # A sample of this tick was lost and the plant has moved on: the tick is
                # skipped (the wheels drive it with the latest command).
                del self._waiting[tick]
                self.skipped += 1
                continue
            if self._done_tick is None:
                del self._waiting[tick]
                self._samples = samples
                out += self._control(tick)  # the first period: no status before it
                continue
            want = (tick - 1) % COUNTER_MODULO
            entries = [self._heard[side].get(want, {}) for side in SIDES]
            statuses: tuple[WheelStatus, ...] = ()
            if all(len(entry) == 3 for entry in entries):
                statuses = tuple(wheel_status(e) for e in entries)
            elif force is not None:
                self.waits += 1
            else:
                break
            del self._waiting[tick]
            self._samples = samples
            out += self._control(tick, *statuses)
            if tick == force:
                force = None
        return out

    def _with_reports(self, tick: int, command: Frame) -> list[Frame]:
        out = []
        if tick % STATUS_EVERY_TICKS == 0:
            out += self._status_frames()
        if tick % ADAPT_EVERY_TICKS == 0:
            out += self._adapt_frames()
        out.append(command)
        if tick % STATUS_EVERY_TICKS == 0:
            out += self._yaw_frames()
        return out
