"""The closed loop in one process: plant → wheel drivers and master → plant, period by period.

Order within control period k (what a CAN bus would carry, in the order it would):
the plant's sensors are sampled at t_k; each wheel driver turns its encoder count into a
status; the master runs on the IMU and potentiometer samples of tick k and the wheel
statuses of tick k − 1 (they reach it over the bus after it has started its period);
its torque command reaches the wheel drivers `delay_periods` periods later; the plant
integrates [t_k, t_k+1] with what the drivers then hold.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from firmware.board_config import BoardConfig
from firmware.master import MasterConfig, MasterController, MasterOutput
from firmware.samples import STANDSTILL
from firmware.wheel_driver import WheelDriver, WheelDriverConfig
from plant.hardware import Plant
from plant.params import PlantParams
from plant.scenario import Scenario
from plant.trajectory import Trajectory


def master_config(scenario: Scenario, plant_params: PlantParams | None = None) -> MasterConfig:
    c = scenario.controller
    return MasterConfig(
        controller=c.kind,
        rate_hz=c.rate_hz,
        delay_periods=c.delay_periods,
        torque_limit_nm=(plant_params or PlantParams()).motor.peak_torque_nm,
    )


class ClosedLoop:
    """The plant, both wheel drivers and the master, wired as the bus would wire them."""

    def __init__(self, scenario: Scenario, integrator: str = "rk4") -> None:
        self.scenario = scenario
        rate = scenario.controller.rate_hz
        self.config = master_config(scenario)
        self.plant = Plant(
            scenario,
            rate,
            board=BoardConfig(),
            integrator=integrator,
            hold_s=self.config.calibration_s,
        )
        self.master = MasterController(self.config)
        self.wheels = [
            WheelDriver(
                WheelDriverConfig(
                    side=side, rate_hz=rate, torque_limit_nm=self.config.torque_limit_nm
                )
            )
            for side in ("left", "right")
        ]
        self._in_flight: deque[tuple[float, float]] = deque(
            [(0.0, 0.0)] * scenario.controller.delay_periods
        )
        self._statuses = [STANDSTILL, STANDSTILL]
        self.trajectory = Trajectory(torque_limit_nm=self.config.torque_limit_nm)

    def step(self) -> None:
        """One control period, recorded in `trajectory`."""
        plant, wheels, scenario = self.plant, self.wheels, self.scenario
        s = plant.sample()
        out: MasterOutput = self.master.step(s.imu, s.pot_counts, *self._statuses)
        self._statuses = [
            wheels[0].read_encoder(s.encoder_left),
            wheels[1].read_encoder(s.encoder_right),
        ]
        self._in_flight.append((out.torque_left_nm, out.torque_right_nm))
        cmd_left, cmd_right = self._in_flight.popleft()
        demand_left, demand_right = wheels[0].command(cmd_left), wheels[1].command(cmd_right)

        t = plant.t
        y = plant.state
        push_force, _ = scenario.push_at(t)
        plant.advance(demand_left, demand_right)
        if t < 0.0:
            return  # held at power-up: not part of the scenario
        self.trajectory.append(
            **plant.truth(t, y, push_force),
            theta_est=out.theta,
            theta_dot_est=out.theta_dot,
            delta_est=out.delta,
            delta_dot_est=out.delta_dot,
            delta_ref=out.delta_ref,
            delta_dot_ref=out.delta_dot_ref,
            C_theta=out.C_theta,
            C_delta=out.C_delta,
            C_L_cmd=out.torque_left_nm,
            C_R_cmd=out.torque_right_nm,
            saturated=float(out.saturated),
            ghat=out.ghat,
            tauhat=out.tauhat,
            hhat=out.ghat * out.tauhat,
        )


def run_scenario(
    scenario: Scenario,
    progress: Callable[[float], None] | None = None,
    integrator: str = "rk4",
) -> Trajectory:
    """Run a scenario to its end, or until the scooter falls."""
    loop = ClosedLoop(scenario, integrator)
    rate = scenario.controller.rate_hz
    report_every = max(1, round(rate))
    for k in range(loop.plant.hold_ticks + round(scenario.duration_s * rate)):
        loop.step()
        if loop.plant.fell:
            break
        if progress is not None and k % report_every == 0:
            progress(loop.plant.t)
    return loop.trajectory
