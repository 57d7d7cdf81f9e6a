"""What a run cost: the CPU time of every node process over the plant's run, per tick.

A node's start-up (Python, numpy, filterpy's import of scipy.stats: about a second each)
is no part of what a tick costs, so the figure is taken over the plant's run alone: the
plant writes the window it ticked in (``run_window``: CLOCK_MONOTONIC, one clock for every
process of the machine), and `CpuMonitor` samples each child's user + system time from
``/proc/<pid>/stat`` through the run. The CPU a process spent in the window is read off
the samples on either side of its two ends; a process that exits at the window's end (the
lock-step plant) is counted to its last sample, at most one period short.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

log = logging.getLogger(__name__)

PROC = Path("/proc")
SAMPLE_PERIOD_S = 0.02
UTIME_INDEX = 11  # utime, field 14 of proc(5)'s stat, counted from the state (field 3)


def read_cpu_s(pid: int, proc: Path = PROC) -> float | None:
    """User + system CPU seconds of process `pid` so far; None once it is gone (or without
    /proc)."""
    try:
        text = (proc / str(pid) / "stat").read_text()
    except OSError:
        return None
    # The command name may hold spaces and parentheses: the fields start after the last ")".
    fields = text[text.rfind(")") + 2 :].split()
    try:
        ticks = int(fields[UTIME_INDEX]) + int(fields[UTIME_INDEX + 1])  # + stime
    except (IndexError, ValueError):
        return None
    return ticks / os.sysconf("SC_CLK_TCK")


class CpuSamples:
    """Each process's CPU seconds at the sample times, and the CPU spent in a window."""

    def __init__(self) -> None:
        self._samples: dict[str, list[tuple[float, float]]] = {}  # name → [(t, cpu_s)]

    def add(self, name: str, at: float, cpu_s: float) -> None:
        self._samples.setdefault(name, []).append((at, cpu_s))

    def spent(self, name: str, start: float, end: float) -> float | None:
        """CPU seconds between `start` and `end`: the last sample at or before each end
        (the first one after `start` if none came before it); None without two samples
        around the window."""
        samples = self._samples.get(name, [])
        before = [cpu for at, cpu in samples if at <= start] or [
            cpu for at, cpu in samples if at > start
        ][:1]
        until = [cpu for at, cpu in samples if at <= end]
        if not before or not until:
            return None
        return max(0.0, until[-1] - before[-1])

    def names(self) -> list[str]:
        return list(self._samples)


class CpuMonitor:
    """Samples the CPU time of `pids()` (name → pid, the processes started so far) in a
    thread of its own, from `start` to `stop`."""

    def __init__(
        self,
        pids: Callable[[], Mapping[str, int]],
        proc: Path = PROC,
        period_s: float = SAMPLE_PERIOD_S,
    ) -> None:
        self._pids = pids
        self._proc = proc
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.samples = CpuSamples()

    def start(self) -> None:
        if not (self._proc / "self" / "stat").exists():
            log.info("no %s: the CPU per tick is not measured", self._proc)
            return
        self._thread = threading.Thread(target=self._sample, name="cpu-monitor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def per_tick_ms(self, start: float, end: float, ticks: int) -> dict[str, float] | None:
        """Each process's CPU ms per tick over the window, and their sum as "total"; None
        when the window or a process's samples are missing."""
        if ticks <= 0 or end <= start:
            return None
        spent = {name: self.samples.spent(name, start, end) for name in self.samples.names()}
        if not spent or any(cpu is None for cpu in spent.values()):
            return None
        out = {name: 1e3 * cpu / ticks for name, cpu in spent.items() if cpu is not None}
        out["total"] = sum(out.values())
        return out

    def _sample(self) -> None:
        while True:
            at = time.monotonic()
            for name, pid in self._pids().items():
                cpu = read_cpu_s(pid, self._proc)
                if cpu is not None:
                    self.samples.add(name, at, cpu)
            if self._stop.wait(self._period_s):
                return
