"""The plant as a board in real time: the tick's frames leave at the tick, the emulation's
work for the next period is done once both drives are in, and the latency is measured
from the frames' release (plant/board.py)."""

from __future__ import annotations

import math

import numpy as np

from can_db.frames import tick_low
from escooter.bench import make_boards
from firmware.boards.base import IO, Frame, Received
from firmware.runtime.clock import Mode
from plant.board import PlantBoard
from plant.scenario import builtin

PERIOD_S = 0.005


def plant_board(mode: Mode) -> PlantBoard:
    return make_boards(builtin("push"), mode).plant


def drive(side: str, tick: int, torque: float) -> Received:
    signals = {"DRIVE_TORQUE": torque, "TICK_LOW": tick_low(tick)}
    return Received(Frame(IO, f"MOTOR_DRIVE_{side}", signals))


def tick_of(frames: list[Frame]) -> int:
    (tick,) = [f.signals["TICK"] for f in frames if f.name == "PLANT_TICK"]
    return int(tick)


def test_both_drives_in_integrate_the_period_at_once_and_the_tick_sends_it_unchanged() -> None:
    board = plant_board(Mode.REALTIME)
    first = tick_of(board.start(0.0))
    board.on_frame(drive("L", first, 0.4), 0.0012)
    assert board.tick == first  # one drive: the period waits for the other
    board.on_frame(drive("R", first, -0.2), 0.0015)
    assert board.tick == first + 1  # integrated when the second came, not at the tick
    state = np.array(board.plant.state, copy=True)
    frames = board.on_task("TICK", PERIOD_S)
    assert tick_of(frames) == first + 1
    assert np.array_equal(board.plant.state, state) and board.tick == first + 1  # no second step
    assert board.drive_misses == 0


def test_a_ticks_latency_runs_from_its_release_to_its_second_drive() -> None:
    board = plant_board(Mode.REALTIME)
    first = tick_of(board.start(0.0))
    board.on_frame(drive("L", first, 0.0), 0.0010)
    board.on_frame(drive("R", first, 0.0), 0.0013)
    assert board.latencies_s == [0.0013]
    board.on_task("TICK", 0.0051)
    board.on_frame(drive("R", first + 1, 0.0), 0.0060)
    board.on_frame(drive("L", first + 1, 0.0), 0.0068)
    assert len(board.latencies_s) == 2
    assert math.isclose(board.latencies_s[1], 0.0068 - 0.0051)


def test_a_drive_missing_at_the_tick_integrates_then_with_the_last_torque_and_counts() -> None:
    board = plant_board(Mode.REALTIME)
    first = tick_of(board.start(0.0))
    board.on_frame(drive("L", first, 0.3), 0.001)
    frames = board.on_task("TICK", PERIOD_S)
    assert tick_of(frames) == first + 1 and board.drive_misses == 1
    frames = board.on_task("TICK", 2 * PERIOD_S)
    assert tick_of(frames) == first + 2 and board.drive_misses == 3


def test_real_time_fed_every_drive_steps_as_lock_step_does() -> None:
    """The same drives each tick: the same states, whether the period is integrated when the
    drives come (both modes now) or the tick runs it."""
    realtime, lockstep = plant_board(Mode.REALTIME), plant_board(Mode.LOCKSTEP)
    tick = tick_of(realtime.start(0.0))
    assert tick_of(lockstep.start(0.0)) == tick
    for k in range(40):
        left, right = 0.5 * math.sin(0.3 * k), -0.4 * math.cos(0.2 * k)
        for board in (realtime, lockstep):
            board.on_frame(drive("L", tick + k, left), 0.0)
            board.on_frame(drive("R", tick + k, right), 0.0)
        realtime.on_task("TICK", (k + 1) * PERIOD_S)
        assert np.array_equal(realtime.plant.state, lockstep.plant.state)
    assert realtime.drive_misses == 0
