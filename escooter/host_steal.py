"""What the hypervisor took from a real-time run: the steal time of this machine's CPUs.

On a virtual machine the host may deschedule a virtual CPU for a while; whatever ran on
it stops, whatever its priority in here (SCHED_FIFO is the guest's, not the host's). On
the shared 2-core VMs this project is built on, such stalls come in pieces of about
100 ms, most often when both CPUs are busy (docs/performance.md). A stall that long on
the master's CPU is, for the wheels, a master silent past their 50 ms command timeout:
they go safe, as they must, and the rider falls. The kernel counts the stolen time per
CPU in /proc/stat (its 8th field); `StealMonitor` samples it through a run, so that a fall
or a safety stop can be told from one the host caused.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware.boards.wheel import COMMAND_TIMEOUT_S

log = logging.getLogger(__name__)

PROC_STAT = Path("/proc/stat")
SAMPLE_PERIOD_S = 0.02
REPORTED_STALL_MS = 20.0  # four control periods: shorter ones the boards ride through
STEAL_FIELD = 8  # cpuN user nice system idle iowait irq softirq steal ...


@dataclass(frozen=True)
class HostStall:
    """Steal time on one CPU in consecutive samples: `at` when it began, in wall-clock
    time (the recorder's time base): the first sample that saw it, less what it saw."""

    at: float
    cpu: int
    ms: float


def stalls_past_watchdog(metrics: Mapping[str, Any]) -> list[list[float]]:
    """The host stalls of a run's metrics (``host_stalls``: [at, cpu, ms]) as long as the
    wheels' command watchdog or longer: those that make them go safe, whatever the boards
    do."""
    return [s for s in metrics.get("host_stalls") or [] if s[2] >= 1e3 * COMMAND_TIMEOUT_S]


def read_steal(stat: Path = PROC_STAT) -> dict[int, int] | None:
    """Each CPU's steal time so far, in clock ticks; None where the kernel does not say
    (not Linux, or no /proc)."""
    try:
        text = stat.read_text()
    except OSError:
        return None
    steal = {}
    for line in text.splitlines():
        fields = line.split()
        if fields and fields[0].startswith("cpu") and fields[0] != "cpu":
            try:
                steal[int(fields[0][3:])] = int(fields[STEAL_FIELD])
            except (IndexError, ValueError):
                return None
    return steal or None


class StallTracker:
    """Steal counters in, stalls out: a CPU's stall lasts while each sample sees its
    counter grow (a stolen CPU's steal is counted when it runs again, so a stall of
    100 ms mostly shows in one sample, at most two)."""

    def __init__(self, first: dict[int, int], ms_per_tick: float) -> None:
        self._last = first
        self._ms_per_tick = ms_per_tick
        self._open: dict[int, HostStall] = {}  # a stall still growing, per CPU
        self.stalls: list[HostStall] = []
        self.total_ms = 0.0

    def feed(self, steal: dict[int, int], at: float) -> None:
        for cpu, ticks in steal.items():
            ms = (ticks - self._last.get(cpu, ticks)) * self._ms_per_tick
            self.total_ms += ms
            stall = self._open.get(cpu)
            if ms > 0:
                start, before = (stall.at, stall.ms) if stall else (at - ms / 1e3, 0.0)
                self._open[cpu] = HostStall(start, cpu, before + ms)
            elif stall is not None:
                self.stalls.append(self._open.pop(cpu))
        self._last = steal

    def close(self) -> None:
        self.stalls.extend(self._open.values())
        self._open.clear()
        self.stalls.sort(key=lambda s: s.at)


class StealMonitor:
    """Samples every CPU's steal time in a thread of its own, from `start` to `stop`."""

    def __init__(self, stat: Path = PROC_STAT, period_s: float = SAMPLE_PERIOD_S) -> None:
        self._stat = stat
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tracker: StallTracker | None = None

    @property
    def total_ms(self) -> float | None:
        """All steal time since `start`; None where the kernel does not count it."""
        return None if self._tracker is None else self._tracker.total_ms

    def start(self) -> None:
        first = read_steal(self._stat)
        if first is None:
            log.info("no steal time in %s: host stalls are not measured", self._stat)
            return
        self._tracker = StallTracker(first, 1e3 / os.sysconf("SC_CLK_TCK"))
        self._thread = threading.Thread(target=self._sample, name="steal-monitor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._tracker is not None:
            self._tracker.close()

    def reported(self) -> list[HostStall]:
        """The stalls long enough to matter to a 5 ms control period."""
        stalls = [] if self._tracker is None else self._tracker.stalls
        return [s for s in stalls if s.ms >= REPORTED_STALL_MS]

    def _sample(self) -> None:
        assert self._tracker is not None
        while not self._stop.wait(self._period_s):
            steal = read_steal(self._stat)
            if steal is None:
                return
            self._tracker.feed(steal, time.time())
