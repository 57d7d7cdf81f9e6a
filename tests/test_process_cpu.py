"""The CPU monitor (escooter/process_cpu.py): a process's CPU is read from its
/proc/<pid>/stat, and what it spent in the plant's run window is taken off the samples at
the window's two ends, start-up before it left out."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from escooter.process_cpu import CpuMonitor, CpuSamples, read_cpu_s


def _write_stat(proc: Path, pid: int, utime: int, stime: int) -> None:
    # A command name with a space and a ")" in it, as the kernel allows.
    fields = ["S", "1", "1", "1", "0", "-1", "0", "0", "0", "0", "0", str(utime), str(stime)]
    (proc / str(pid)).mkdir(parents=True, exist_ok=True)
    partial = proc / str(pid) / "stat.new"  # whole, as the kernel's: never half a file
    partial.write_text(f"{pid} (python -m x) ) " + " ".join(fields) + " 0 0\n")
    partial.replace(proc / str(pid) / "stat")


def test_read_cpu_s_adds_user_and_system_time_after_the_command_name(tmp_path: Path) -> None:
    _write_stat(tmp_path, 42, utime=300, stime=50)
    assert read_cpu_s(42, tmp_path) == pytest.approx(350 / os.sysconf("SC_CLK_TCK"))
    assert read_cpu_s(43, tmp_path) is None  # gone


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_read_cpu_s_of_this_process_grows_with_its_work() -> None:
    before = read_cpu_s(os.getpid())
    end = time.process_time() + 0.1
    while time.process_time() < end:
        pass
    after = read_cpu_s(os.getpid())
    assert before is not None and after is not None
    assert 0.05 <= after - before <= 1.0


def test_the_window_is_read_off_the_samples_at_its_two_ends() -> None:
    samples = CpuSamples()
    for at, cpu in [(0.0, 0.0), (1.0, 1.5), (2.0, 1.6), (3.0, 2.6), (4.0, 2.7)]:
        samples.add("master", at, cpu)  # 1.5 s of start-up, then the run from t = 2 to 3
    assert samples.spent("master", 2.0, 3.0) == pytest.approx(1.0)
    assert samples.spent("master", 2.5, 3.5) == pytest.approx(1.0)  # the samples at or before
    samples.add("hmi", 2.2, 0.9)  # started after the window opened: from its first sample
    samples.add("hmi", 3.0, 1.0)
    assert samples.spent("hmi", 2.0, 3.0) == pytest.approx(0.1)
    assert samples.spent("hmi", 2.0, 2.1) is None  # nothing at or before the end
    assert samples.spent("plant", 2.0, 3.0) is None


def test_the_monitor_gives_each_process_its_ms_per_tick_and_the_total(tmp_path: Path) -> None:
    pids = {"plant": 10, "master": 11}
    _write_stat(tmp_path, 10, utime=100, stime=0)
    _write_stat(tmp_path, 11, utime=100, stime=100)
    (tmp_path / "self").mkdir()
    (tmp_path / "self" / "stat").write_text("")
    monitor = CpuMonitor(lambda: pids, proc=tmp_path, period_s=0.005)
    monitor.start()
    time.sleep(0.03)
    start = time.monotonic()
    time.sleep(0.02)
    hz = os.sysconf("SC_CLK_TCK")
    _write_stat(tmp_path, 10, utime=100 + hz, stime=0)  # one CPU second each in the window
    _write_stat(tmp_path, 11, utime=100 + hz // 2, stime=100 + hz // 2)
    time.sleep(0.03)
    end = time.monotonic()
    time.sleep(0.02)
    monitor.stop()
    per_tick = monitor.per_tick_ms(start, end, ticks=200)
    assert per_tick == pytest.approx({"plant": 5.0, "master": 5.0, "total": 10.0}, abs=0.1)
    assert monitor.per_tick_ms(end, start, ticks=200) is None
    assert monitor.per_tick_ms(start, end, ticks=0) is None


def test_without_proc_nothing_is_measured(tmp_path: Path) -> None:
    monitor = CpuMonitor(lambda: {"plant": 1}, proc=tmp_path / "absent")
    monitor.start()
    monitor.stop()
    assert monitor.per_tick_ms(0.0, 1.0, ticks=200) is None
