"""The lock-step wheel's line of commands: d ticks between a TORQUE_CMD and the drive that
applies it (`firmware.runtime.lockstep.wheel`).

The plant is the clock: encoder sample k asks for the command of tick k − d, which the
master tagged with rolling counter (k − d) mod 16. With d ≥ 1 that command came during an
earlier tick and the drive goes out at once; with d = 0, or a late master, the drive waits
for it (`pending`). The first d drives after power-up or a reset are zero: no command can
have been sent before them. Real time has the bus's own latency and no line.
"""

from __future__ import annotations

from can_db import counter_modulo

COUNTER_MODULO = counter_modulo("TORQUE_CMD")
ZERO = 0.0


class CommandDelay:
    """The commands by rolling counter, for the few ticks still to drive."""

    def __init__(self, delay_periods: int) -> None:
        self.delay_periods = delay_periods
        self._commands: dict[int, float] = {}
        self._ticks = 0  # encoder ticks since power-up or a reset
        self._tick: int | None = None  # the encoder sample's tick being driven
        self.pending = False  # the drive of that tick waits for its command

    def sample(self, tick: int) -> float | None:
        """Encoder sample `tick` came: the torque to drive it with now (zero for the first
        d), or None while its command has not come (`pending`)."""
        self._ticks += 1
        self._tick = tick
        keep = {(tick - back) % COUNTER_MODULO for back in range(-1, self.delay_periods + 2)}
        for counter in [c for c in self._commands if c not in keep]:
            del self._commands[counter]
        want = self._wanted()
        self.pending = want is not None and want not in self._commands
        if want is None:
            return ZERO
        return self._commands.get(want)

    def command(self, counter: int, torque: float) -> bool:
        """A valid command came: True when it is the one the pending drive waited for."""
        self._commands[counter] = torque
        if self.pending and counter == self._wanted():
            self.pending = False
            return True
        return False

    def give_up(self) -> None:
        """The pending drive goes out without its command (lost): stop waiting for it."""
        self.pending = False

    def clear(self, restart: bool = False) -> None:
        """Forget every command (the board went safe or stopped); `restart`: as at
        power-up, the next d drives are zero."""
        self._commands.clear()
        self.pending = False
        if restart:
            self._ticks = 0

    def _wanted(self) -> int | None:
        """The rolling counter of the command the current tick drives; None: zero torque
        (the first d ticks, before any command could have been sent)."""
        if self._tick is None or self._ticks <= self.delay_periods:
            return None
        return (self._tick - self.delay_periods) % COUNTER_MODULO
