"""The bench: the scooter's boards and the plant node, wired over CAN buses.

`make_boards` builds the five boards of a scenario exactly as they run in their own
processes; `run_lockstep` runs them in this process on python-can `virtual` buses under
the deterministic `LockstepScheduler`: the same frames, codecs and board logic as the
multi-process run, one tick per scheduler round.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware.board_config import BoardConfig
from firmware.boards.base import Board, Mode
from firmware.boards.hmi import HmiBoard
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.runtime.node import Node
from firmware.runtime.scheduler import LockstepScheduler, virtual_buses
from firmware.wheel_driver import WheelDriverConfig
from plant.board import PlantBoard
from plant.hardware import Plant
from plant.scenario import Scenario
from plant.sim import master_config
from plant.trajectory import Trajectory

NODE_NAMES = ("plant", "master", "wheel_left", "wheel_right", "hmi")


@dataclass
class Boards:
    plant: PlantBoard
    master: MasterBoard
    wheel_left: WheelBoard
    wheel_right: WheelBoard
    hmi: HmiBoard

    def in_order(self) -> list[Board]:
        """The lock-step scheduler's fixed order: the clock first."""
        return [getattr(self, name) for name in NODE_NAMES]


def make_boards(scenario: Scenario, mode: Mode, integrator: str = "rk4") -> Boards:
    config = master_config(scenario)
    rate = scenario.controller.rate_hz
    plant = Plant(
        scenario, rate, board=BoardConfig(), integrator=integrator, hold_s=config.calibration_s
    )
    # Real time has the bus's own latency; lock-step emulates the specified one.
    delay = scenario.controller.delay_periods if mode is Mode.LOCKSTEP else 0

    def wheel(side: str) -> WheelBoard:
        driver = WheelDriverConfig(side=side, rate_hz=rate, torque_limit_nm=config.torque_limit_nm)
        return WheelBoard(WheelBoardConfig(driver, mode, delay))

    return Boards(
        plant=PlantBoard(plant, mode, config.torque_limit_nm),
        master=MasterBoard(MasterBoardConfig(config, mode)),
        wheel_left=wheel("left"),
        wheel_right=wheel("right"),
        hmi=HmiBoard(),
    )


def run_lockstep(
    scenario: Scenario,
    progress: Callable[[float], None] | None = None,
    integrator: str = "rk4",
) -> tuple[Trajectory, Boards, list[Node]]:
    """Run a scenario to its end (or the fall) with every board in this process."""
    boards = make_boards(scenario, Mode.LOCKSTEP, integrator)
    buses = virtual_buses()
    nodes = [Node(board, buses(), Mode.LOCKSTEP) for board in boards.in_order()]
    scheduler = LockstepScheduler(nodes)
    scheduler.start()
    plant = boards.plant
    report_every = round(scenario.controller.rate_hz)
    while not plant.finished:
        if scheduler.step() == 0:
            raise RuntimeError(f"the lock-step loop stalled at tick {plant.tick}")
        if progress is not None and plant.tick % report_every == 0:
            progress(plant.plant.t)
    scheduler.stop()
    return plant.trajectory, boards, nodes
