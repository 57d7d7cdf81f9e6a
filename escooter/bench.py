"""The bench: the scooter's boards and the plant node, wired over CAN buses.

`make_boards` builds the five boards of a scenario exactly as they run in their own
processes; `LockstepBench` (and `run_lockstep`, to the end) runs them in this process on
in-process python-can buses (`firmware.runtime.inproc`) under the deterministic
`LockstepScheduler`: the same frames,
codecs and board logic as the multi-process run. This is the one closed loop of the code:
`escooter sim` is this bench, `escooter run` the same boards as processes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware.board_config import BoardConfig
from firmware.boards.base import Board
from firmware.boards.hmi import HmiBoard
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.standby import StandbyMasterBoard
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.master import MasterConfig
from firmware.runtime.clock import Mode
from firmware.runtime.lockstep.hmi import LockstepHmi
from firmware.runtime.lockstep.master import LockstepMaster
from firmware.runtime.lockstep.wheel import LockstepWheel
from firmware.runtime.node import Node
from firmware.runtime.scheduler import LockstepScheduler, inproc_buses
from firmware.wheel_driver import WheelDriverConfig
from plant.board import PlantBoard
from plant.hardware import Plant
from plant.params import PlantParams
from plant.scenario import Scenario
from plant.trajectory import Trajectory

NODE_NAMES = ("plant", "master", "wheel_left", "wheel_right", "hmi")


def master_config(scenario: Scenario, plant_params: PlantParams | None = None) -> MasterConfig:
    c = scenario.controller
    return MasterConfig(
        controller=c.kind,
        rate_hz=c.rate_hz,
        delay_periods=c.design_delay_periods,
        torque_limit_nm=(plant_params or PlantParams()).motor.peak_torque_nm,
    )


@dataclass
class Boards:
    plant: PlantBoard
    master: MasterBoard
    wheel_left: WheelBoard
    wheel_right: WheelBoard
    hmi: HmiBoard
    # The optional hot-standby master (`escooter node master_standby`): real time only.
    master_standby: StandbyMasterBoard | None = None

    def in_order(self) -> list[Board]:
        """The lock-step scheduler's fixed order: the clock first."""
        return [getattr(self, name) for name in NODE_NAMES]


def make_boards(scenario: Scenario, mode: Mode, integrator: str = "rk4") -> Boards:
    """The boards of `scenario`: as firmware runs them in real time, and in lock-step as
    the plant's ticks clock them (`firmware.runtime.lockstep`)."""
    config = master_config(scenario)
    rate = scenario.controller.rate_hz
    plant = Plant(
        scenario, rate, board=BoardConfig(), integrator=integrator, hold_s=config.calibration_s
    )
    plant_board = PlantBoard(plant, mode, config.torque_limit_nm)
    master = MasterBoardConfig(config)

    def driver(side: str) -> WheelBoardConfig:
        return WheelBoardConfig(
            WheelDriverConfig(side=side, rate_hz=rate, torque_limit_nm=config.torque_limit_nm)
        )

    if mode is Mode.LOCKSTEP:
        # Real time has the bus's own latency; lock-step emulates the specified one.
        delay = scenario.controller.delay_periods
        return Boards(
            plant=plant_board,
            master=LockstepMaster(master),
            wheel_left=LockstepWheel(driver("left"), delay),
            wheel_right=LockstepWheel(driver("right"), delay),
            hmi=LockstepHmi(),
        )
    return Boards(
        plant=plant_board,
        master=MasterBoard(master),
        wheel_left=WheelBoard(driver("left")),
        wheel_right=WheelBoard(driver("right")),
        hmi=HmiBoard(),
        master_standby=StandbyMasterBoard(MasterBoard(master)),
    )


class LockstepBench:
    """The five boards on in-process buses under the lock-step scheduler, tick by tick.

    Build, then `run` to the end, or `advance_to` a tick to look inside the boards between
    ticks (tests do); `stop` ends the run as the multi-process one ends: final frames and
    STOPPED heartbeats.
    """

    def __init__(self, scenario: Scenario, integrator: str = "rk4") -> None:
        self.scenario = scenario
        self.boards = make_boards(scenario, Mode.LOCKSTEP, integrator)
        buses = inproc_buses()
        self.nodes = [Node(board, buses(), Mode.LOCKSTEP) for board in self.boards.in_order()]
        self.scheduler = LockstepScheduler(self.nodes)
        self.scheduler.start()

    @property
    def finished(self) -> bool:
        """The scenario's end, or the fall."""
        return self.boards.plant.finished

    def advance_to(self, tick: int) -> None:
        """Run scheduler rounds until the plant has published `tick` (or finished)."""
        plant = self.boards.plant
        while plant.tick < tick and not plant.finished:
            if self.scheduler.step() == 0:
                raise RuntimeError(f"the lock-step loop stalled at tick {plant.tick}")

    def run(self, progress: Callable[[float], None] | None = None) -> Trajectory:
        """To the end; `progress(t)` once per simulated second."""
        plant = self.boards.plant
        every = max(1, round(self.scenario.controller.rate_hz))
        while not plant.finished:
            self.advance_to(plant.tick + every)
            if progress is not None:
                progress(plant.plant.t)
        self.stop()
        return plant.trajectory

    def stop(self) -> None:
        self.scheduler.stop()


def run_lockstep(
    scenario: Scenario,
    progress: Callable[[float], None] | None = None,
    integrator: str = "rk4",
) -> tuple[Trajectory, Boards, list[Node]]:
    """Run a scenario to its end (or the fall) with every board in this process."""
    bench = LockstepBench(scenario, integrator)
    trajectory = bench.run(progress)
    return trajectory, bench.boards, bench.nodes
