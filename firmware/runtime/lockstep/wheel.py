"""The wheel driver board as the lock-step clock runs it: the bus latency the closed loop is
specified with, d ticks between a TORQUE_CMD and the drive that applies it.

The plant is the clock: it sends ENCODER_x(k); the board answers WHEEL_STATUS_x and
WHEEL_POS_x (counter k mod 16) and MOTOR_DRIVE_x(k), driven with the master's command of
k − d (`CommandDelay`). With d ≥ 1 that command came during the previous tick, so the drive
goes out with the status at once and the master computes tick k's command beside the
plant, not in series with it: the control chain is plant → wheels → plant. A drive whose
command is not in yet (d = 0, or a late master) waits for it. A repeated tick whose command
is still missing (a TORQUE_CMD lost) drives the latest command rather than hang the loop,
and is counted (`stale_drives`). A command is never stale here: the plant waits for it.
"""

from __future__ import annotations

from firmware.boards.base import VEHICLE, Frame, Received
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.runtime.lockstep.command_delay import CommandDelay


class LockstepWheel(WheelBoard):
    def __init__(self, config: WheelBoardConfig, delay_periods: int = 1) -> None:
        super().__init__(config)
        self._delay = CommandDelay(delay_periods)
        self.stale_drives = 0  # drives sent without their own command (loss)

    @property
    def command_timeout_s(self) -> float:
        """The command timeout in plant time: the drive of tick k waits for the command of
        k − d, and the plant ticks on once the drives are in, so a command may be read up to
        d + 1 ticks after its tick without the master being any late."""
        return super().command_timeout_s + (self._delay.delay_periods + 1) * self._period_s

    def background_buses(self) -> frozenset[str]:
        # A command is read when the next encoder sample wakes the board, which then drives
        # with it at once; only a drive still waiting wakes on the vehicle bus.
        return frozenset({VEHICLE})

    def wake_on_background(self) -> bool:
        return self._delay.pending

    def _repeat(self) -> list[Frame]:
        if self._delay.pending:
            # Its command never came (lost): drive the latest one, as the master runs a
            # re-sent tick with the latest wheel status, rather than hang the loop.
            self.stale_drives += 1
            self._delay.give_up()
            self._drive_frame(self._command)
        return super()._repeat()

    def _drive_for_sample(self, tick: int) -> list[Frame]:
        if self._cannot_follow():
            self._command = 0.0
            return [self._drive_frame(0.0)]
        torque = self._delay.sample(tick)
        return [] if torque is None else [self._drive_frame(torque)]

    def _holds_status(self) -> bool:
        return False  # the drive goes with the sample: the status with it, before it

    def _stale(self, rx: Received) -> bool:
        return False

    def _apply(
        self, command: float, counter: int, repeated: bool, now: float, valid: list[Frame]
    ) -> list[Frame]:
        self._command = command
        self._timed_out = False
        if self._delay.command(counter, command):
            return [self._drive_frame(command), *valid]
        return valid

    def _go_safe(self) -> list[Frame]:
        self._hold_zero()
        return []  # the next encoder sample drives zero

    def _drop_queued(self, restart: bool = False) -> None:
        self._delay.clear(restart)  # restart: the first d drives zero, as at power-up
