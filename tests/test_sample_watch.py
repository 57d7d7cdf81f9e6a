"""Issue 12 §3, §5 as the master's watch alone: which lapsed watchdog is a fault (the other
half of the hardware RUNNING_TICKS past the silent one), the wheels' 4-bit counters placed
against the IMU's TICK_LOW across its wrap, and no judgement while the board is behind."""

from __future__ import annotations

from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.sample_watch import (
    IMU_WATCHED,
    RUNNING_TICKS,
    STATUS_COUNTER_MODULO,
    TICK_MODULO,
    SampleWatch,
    ticks_past,
)
from firmware.master import MasterConfig

LEFT, RIGHT = "WHEEL_STATUS_L", "WHEEL_STATUS_R"


def watch_at(imu: int, left: int, right: int) -> SampleWatch:
    """A watch that heard the IMU at tick `imu` and each wheel's status at its tick."""
    w = SampleWatch(("L", "R"))
    w.imu_heard(imu % TICK_MODULO)
    w.status_heard("L", left % STATUS_COUNTER_MODULO, late=False)
    w.status_heard("R", right % STATUS_COUNTER_MODULO, late=False)
    return w


def test_the_rule_is_three_ticks() -> None:
    assert RUNNING_TICKS == 3  # the watchdog's 3 periods (issue 12 §3)


def test_a_wheel_three_ticks_behind_the_imu_is_overdue_two_is_not() -> None:
    w = watch_at(imu=40, left=38, right=40)
    w.lapse(LEFT)
    assert w.overdue() == []  # two behind: a master descheduled mid-read, no fault
    w = watch_at(imu=40, left=37, right=40)
    w.lapse(LEFT)
    assert w.overdue() == [LEFT]
    w.status_heard("L", 41 % STATUS_COUNTER_MODULO, late=False)  # heard again: not lapsed
    assert w.overdue() == []


def test_a_lapse_alone_is_no_fault_the_other_half_must_run_on() -> None:
    """Both streams stopped at once (the plant's end), or not lapsed: nothing is overdue."""
    w = watch_at(imu=40, left=40, right=40)
    assert w.overdue() == []  # far behind nobody, and nothing lapsed
    for watched in (IMU_WATCHED, LEFT, RIGHT):
        w.lapse(watched)
    assert w.overdue() == []
    w = watch_at(imu=40, left=35, right=40)
    assert w.overdue() == []  # five ticks behind, but its watchdog has not lapsed


def test_the_imu_is_overdue_when_the_newest_wheel_status_is_three_past_it() -> None:
    w = watch_at(imu=40, left=41, right=42)
    w.lapse(IMU_WATCHED)
    assert w.overdue() == []  # a status read ahead of its tick's sample: two is not enough
    w.status_heard("L", 43 % STATUS_COUNTER_MODULO, late=False)
    assert w.overdue() == [IMU_WATCHED]
    w.imu_heard(43)
    assert w.overdue() == []


def test_the_four_bit_counter_is_placed_against_tick_low_across_its_wrap() -> None:
    top = TICK_MODULO - 1  # TICK_LOW 65535, counter 15
    w = watch_at(imu=top, left=top, right=top)
    w.lapse(LEFT)
    w.imu_heard(1)  # 65537: two ticks on, TICK_LOW wrapped
    assert w.overdue() == []
    w.imu_heard(2)
    assert w.overdue() == [LEFT]
    # A status of tick 65537 (counter 1) read before its IMU sample: two ahead, not 14 behind.
    w = watch_at(imu=top, left=top + 2, right=top)
    w.lapse(IMU_WATCHED)
    assert w.overdue() == []
    w.status_heard("L", (top + 3) % STATUS_COUNTER_MODULO, late=False)
    assert w.overdue() == [IMU_WATCHED]
    # And a status behind an IMU that just wrapped (tick 65534 against TICK_LOW 1).
    w = watch_at(imu=top + 2, left=top - 1, right=top + 2)
    w.lapse(LEFT)
    assert w.overdue() == [LEFT]
    # The counter spans eight ticks either way: ten behind reads as six ahead.
    w = watch_at(imu=40, left=30, right=40)
    w.lapse(LEFT)
    assert w.overdue() == []


def test_ticks_past_wraps_and_never_goes_negative() -> None:
    assert ticks_past(1, TICK_MODULO - 2) == 3
    assert ticks_past(5, 7) == 0  # before, not 65534 after
    assert ticks_past(None, 3) == ticks_past(3, None) == 0


def test_no_judgement_before_the_imu_is_heard() -> None:
    """Statuses without an IMU tick to place them against (the master's boot): nothing
    can be shown silent."""
    w = SampleWatch(("L", "R"))
    w.status_heard("L", 3, late=False)
    w.status_heard("R", 9, late=False)
    w.lapse(IMU_WATCHED)
    w.lapse(LEFT)
    assert w.overdue() == []


def test_a_late_status_keeps_its_watch_alive_but_is_not_placed() -> None:
    w = watch_at(imu=40, left=37, right=40)
    w.lapse(LEFT)
    w.status_heard("L", 12, late=True)  # a backlog's: counter 12 could be tick 44 or 28
    assert w.overdue() == []  # heard: not lapsed
    w.lapse(LEFT)
    assert w.overdue() == [LEFT]  # still at tick 37: the late counter was not placed


def test_nothing_is_judged_while_the_board_is_behind_its_own_samples() -> None:
    w = watch_at(imu=40, left=35, right=40)
    w.lapse(LEFT)
    w.stale(first=True, age=0.012)
    w.stale(first=False, age=0.013)  # IMU_GYRO of the same tick: one period
    w.stale(first=True, age=0.011)
    assert w.overdue() == []
    assert w.stale_periods == 2 and w.longest_stall_s == 0.013
    assert w.caught_up() == (2, 0.012)  # the run a fresh sample ends (IMU_ACCEL's ages)
    assert w.caught_up() is None
    assert w.overdue() == [LEFT]
    assert w.stale_periods == 2  # the count stays: it is the board's total


def test_the_master_judges_no_lapse_before_its_first_control_period() -> None:
    """A wheel overdue by the watch before any period ran is no fault (boot order)."""
    m = MasterBoard(MasterBoardConfig(MasterConfig(calibration_s=0.02)))
    m.start(0.0)
    m._watch.imu_heard(40)
    m._watch.status_heard("L", 37 % STATUS_COUNTER_MODULO, late=False)
    m._last_frame_at = 0.2
    assert m.on_timeout(LEFT, 0.2) == [] and m.faults == set()
    assert m._watch.overdue() == [LEFT]  # the watch says so; the board is not armed
