"""How a node's process runs on a shared host: its scheduling class and priority, and a
garbage collector that does not stall its loop. `escooter.runner` applies both once a
node's buses are open.
"""

from __future__ import annotations

import gc
import logging
import os

from firmware.runtime.clock import Mode

log = logging.getLogger(__name__)

# Real time on a shared machine: the control chain (plant → master → wheels → plant) runs
# under SCHED_FIFO, as a HIL rig runs its real-time tasks: a display, a recorder or any other
# program then never delays a frame on its way (they get the rest, and the kernel's RT
# throttling keeps 5 % of each second for them whatever happens). The master, one step
# above the wheels: the plant's samples wake it and both wheels at once (one burst of
# frames), and the tick's chain goes through the master first. The plant above every board:
# the hardware it emulates never waits for a board's processor, so its tick goes out on time
# and a drive is taken in as it comes, not after the master's reading of the wheels'
# statuses (which follow the drives) or a wheel's sending of them (docs/performance.md,
# stop 20: latency p99 1.55–1.93 ms against 1.85–2.15 at the wheels' step, alternating).
# In lock-step the chain is plant → wheels → plant, the master runs beside it and the
# display reads in batches: plain priorities, so that the recorder and the display keep up.
# Both need root; without it the nodes run as they are.
# The hot-standby master one step below the chain until it takes over (then the master's:
# `_run_standby`): it must never delay the primary's chain on a 2-core host (at the
# master's priority both masters took both cores while the wheels waited, and the primary
# timed their statuses out); it must still read its samples within the period to count the
# primary's silence (firmware/boards/standby.py), which at nice -10 on a loaded host it did
# not (5 s behind its bus). A real standby has a processor of its own; here it shares the
# kernel's RT budget (95 % of each second) with the chain.
REALTIME_FIFO_PRIORITY = {
    "plant": 12,
    "master": 11,
    "wheel_left": 10,
    "wheel_right": 10,
    "master_standby": 9,
}
NICENESS = {
    Mode.REALTIME: {"hmi": 5},
    Mode.LOCKSTEP: {"plant": -10, "master": -5, "wheel_left": -10, "wheel_right": -10, "hmi": 10},
}
GC_YOUNG_THRESHOLD = 20_000  # objects allocated between young collections (CPython: 700)


def prioritise(name: str, mode: Mode) -> None:
    fifo = REALTIME_FIFO_PRIORITY.get(name) if mode is Mode.REALTIME else None
    if fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
            return
        except (OSError, AttributeError) as exc:
            log.info("%s: no SCHED_FIFO (%s), a raised priority instead", name, exc)
            increment = -10
    else:
        increment = NICENESS[mode].get(name, 0)
    try:
        os.nice(increment)
    except OSError as exc:
        log.info("%s: runs at normal priority (%s)", name, exc.strerror)


def quiet_garbage_collector() -> None:
    """A full collection scans every object the process holds (numpy, cantools'
    databases, filterpy, the plant's record) and stalls the control loop for milliseconds,
    a missed deadline. What exists after start-up lives as long as the process, so it is
    frozen out of the collector's scans, and the youngest generation is collected less
    often: the loops allocate short-lived frames, not cycles."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(GC_YOUNG_THRESHOLD, *gc.get_threshold()[1:])
