"""The steal monitor (escooter/host_steal.py): a stall is the steal one CPU gained over
consecutive samples, timed from when it began; the monitor's thread reads a /proc/stat of
the test's own."""

from __future__ import annotations

import time
from pathlib import Path

from escooter.cli.run import _host_stalls
from escooter.host_steal import HostStall, StallTracker, StealMonitor, read_steal
from firmware.boards.wheel import COMMAND_TIMEOUT_S


def _write_stat(path: Path, steal: tuple[int, int]) -> None:
    lines = [f"cpu  10 0 10 1000 0 0 0 {sum(steal)} 0 0"]
    lines += [f"cpu{n} 5 0 5 500 0 0 0 {ticks} 0 0" for n, ticks in enumerate(steal)]
    partial = path.with_suffix(".new")  # whole, as the kernel's: the monitor never sees half
    partial.write_text("\n".join([*lines, "intr 0", ""]))
    partial.replace(path)


def test_read_steal_takes_the_eighth_field_of_each_cpu_line(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    _write_stat(stat, (7, 42))
    assert read_steal(stat) == {0: 7, 1: 42}
    assert read_steal(tmp_path / "absent") is None


def test_a_stall_is_summed_over_consecutive_samples_of_its_cpu() -> None:
    tracker = StallTracker({0: 100, 1: 200}, ms_per_tick=10.0)
    tracker.feed({0: 100, 1: 200}, at=1.00)
    tracker.feed({0: 100, 1: 204}, at=1.02)  # CPU 1 stopped: 40 ms seen here...
    tracker.feed({0: 101, 1: 210}, at=1.04)  # ...60 more here; CPU 0 loses one tick
    tracker.feed({0: 101, 1: 210}, at=1.06)  # both run again
    tracker.feed({0: 101, 1: 213}, at=1.08)  # a second stall of CPU 1
    tracker.close()
    assert tracker.stalls == [
        HostStall(at=1.02 - 0.04, cpu=1, ms=100.0),
        HostStall(at=1.04 - 0.01, cpu=0, ms=10.0),
        HostStall(at=1.08 - 0.03, cpu=1, ms=30.0),
    ]
    assert tracker.total_ms == 140.0


def test_the_monitor_samples_in_its_thread_and_reports_stalls_of_20_ms_or_more(
    tmp_path: Path,
) -> None:
    stat = tmp_path / "stat"
    _write_stat(stat, (100, 200))
    monitor = StealMonitor(stat, period_s=0.005)
    monitor.start()
    time.sleep(0.02)
    _write_stat(stat, (101, 200 + 1000))  # far more than 20 ms, at any USER_HZ
    time.sleep(0.05)
    monitor.stop()
    assert [s.cpu for s in monitor.reported()] == [1]  # CPU 0's one tick is below 20 ms
    assert monitor.total_ms is not None and monitor.total_ms > 1000


def test_without_proc_stat_nothing_is_measured(tmp_path: Path) -> None:
    monitor = StealMonitor(tmp_path / "absent")
    monitor.start()
    monitor.stop()
    assert monitor.total_ms is None and monitor.reported() == []


def test_a_failed_run_names_a_stall_past_the_command_timeout_and_no_shorter_one() -> None:
    shorter = 0.8e3 * COMMAND_TIMEOUT_S  # below the wheels' command timeout
    said = _host_stalls({"host_stalls": [[1.0, 0, shorter], [2.0, 1, 100.0]]})
    assert "CPU 1 for 100 ms" in said and "1 stall(s)" in said
    assert _host_stalls({"host_stalls": [[1.0, 0, shorter]]}) == ""
    assert _host_stalls({}) == ""  # a run from before the metric, or no /proc/stat
