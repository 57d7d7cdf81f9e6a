"""The boards as the lock-step clock runs them (the plant's ticks are the time).

A board in `firmware.boards` is the firmware as a dsPIC runs it, on a clock it cannot see
and a bus with its own latency. A lock-step run must give the same trajectory as
``escooter sim``, float for float, whatever order the processes read their buses in; what
that takes is here, one subclass per board, and nowhere in the boards:

- `master.LockstepMaster`: one control period per tick, in tick order, each with the
  wheels' statuses of the tick before (a reorder buffer), and the reports sent with the
  control periods instead of as timers;
- `wheel.LockstepWheel`: the specified bus latency, d ticks from a command to its drive
  (`command_delay.CommandDelay`);
- `hmi.LockstepHmi`: a display that reads its buses in batches.

`escooter.bench.make_boards` picks them for `Mode.LOCKSTEP`.
"""
