"""`escooter sim`: a scenario run by the scooter's boards in one process.

There is one closed loop in the code: the plant node and the four boards exchanging DBC
frames (`escooter.bench`). Here they run on python-can ``virtual`` buses under the
deterministic lock-step scheduler, so a run is reproducible to the last float, and a
lock-step run of the same scenario over the multi-process bus (`escooter run`) gives the
same trajectory.

Order within control period k, as the bus carries it: the plant samples its sensors at t_k
(PLANT_TICK, IMU, POT, ENCODER frames); each wheel driver answers with its status; the
master runs on the IMU and potentiometer samples of tick k and the wheel statuses of tick
k − 1; its TORQUE_CMD reaches the wheel drivers `delay_periods` periods later; the plant
integrates [t_k, t_k+1] with the MOTOR_DRIVE torques the drivers then send.
"""

from __future__ import annotations

from collections.abc import Callable

from escooter.bench import LockstepBench
from plant.scenario import Scenario
from plant.trajectory import Trajectory


def run_scenario(
    scenario: Scenario,
    progress: Callable[[float], None] | None = None,
    integrator: str = "rk4",
) -> Trajectory:
    """Run a scenario to its end, or until the scooter falls."""
    return LockstepBench(scenario, integrator).run(progress)
