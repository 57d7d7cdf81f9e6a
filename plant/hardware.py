"""The emulated hardware as one object: body and wheels, BLDC motors, sensors, rider, pushes.

The plant advances in control periods. Inside one it integrates the mechanics with RK4 in
equal steps, the fewest that keep the physics rate at its minimum (1 kHz by default) or
above, the motors' current loops following the demands the wheel drivers hold, and the
rider updating their lean and handlebar once per period (a person does not react faster).
Its sensors give raw counts, as the boards' ADCs and encoder inputs would see them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from firmware.board_config import BoardConfig
from firmware.samples import ImuSample
from plant.dynamics import DELTA, DELTA_DOT, THETA, THETA_DOT, X_DOT, Inputs, X, make_model
from plant.integrator import rk4_floats, rk4_step, solve_ivp_step
from plant.motor import WheelMotor
from plant.params import PlantParams
from plant.rider import Rider
from plant.scenario import Scenario
from plant.sensors import Imu, Potentiometer, WheelEncoder

FALL_TILT_RAD = math.radians(45.0)
INTEGRATORS = ("rk4", "solve_ivp")
_WHOLE_RATIO_TOLERANCE = 1e-9


def physics_substeps(control_rate_hz: float, min_physics_rate_hz: float) -> int:
    """How many physics steps one control period holds: the fewest that keep the physics
    rate at `min_physics_rate_hz` or above (5 at 200 Hz: 1 kHz; 4 at 300 Hz: 1.2 kHz).

    Every control period then holds the same whole number of equal steps, so the torque
    the wheels hold over a period is integrated exactly, whatever the control rate.
    """
    if not (math.isfinite(control_rate_hz) and control_rate_hz > 0.0):
        raise ValueError(f"the control rate must be a positive number, got {control_rate_hz!r}")
    ratio = min_physics_rate_hz / control_rate_hz
    # A ratio a rounding off a whole number (1000/200 = 5.000000000000001) is that number.
    return max(1, math.ceil(ratio - _WHOLE_RATIO_TOLERANCE))


@dataclass(frozen=True)
class PlantSamples:
    """Everything the plant's sensors say at the start of a control period."""

    tick: int
    imu: ImuSample
    pot_counts: int
    encoder_left: int
    encoder_right: int


class Plant:
    def __init__(
        self,
        scenario: Scenario,
        control_rate_hz: float,
        params: PlantParams | None = None,
        board: BoardConfig | None = None,
        integrator: str = "rk4",
        hold_s: float = 0.0,
    ) -> None:
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        base = params or PlantParams()
        self.params = PlantParams(
            vehicle=scenario.vehicle,
            motor=base.motor,
            sensors=(
                base.sensors.with_imu_noise_scaled(scenario.noise_scale)
                if scenario.noise
                else replace(base.sensors, noise=False)
            ),
            physics_rate_hz=base.physics_rate_hz,
        )
        self.scenario = scenario
        board = board or BoardConfig()
        self.substeps = physics_substeps(control_rate_hz, self.params.physics_rate_hz)
        self.dt_control = 1.0 / control_rate_hz
        self.dt_physics = self.dt_control / self.substeps
        self._step = rk4_step if integrator == "rk4" else solve_ivp_step

        vehicle = self.params.vehicle
        self.model = make_model(scenario.model, vehicle)
        imu_seed, pot_seed = np.random.SeedSequence(scenario.seed).spawn(2)
        self.imu = Imu(self.params.sensors, board.imu, vehicle, np.random.default_rng(imu_seed))
        self.pot = Potentiometer(self.params.sensors, board.pot, np.random.default_rng(pot_seed))
        self.encoder = WheelEncoder(board.encoder)
        self.motor_left = WheelMotor(self.params.motor, self.dt_physics)
        self.motor_right = WheelMotor(self.params.motor, self.dt_physics)
        self.rider = Rider(vehicle, board.turn)

        self.state = np.zeros(6)
        self.state[THETA] = math.radians(scenario.initial_tilt_deg)
        self.tick = 0
        # Before t = 0 the rider holds the scooter still (the master calibrates meanwhile).
        self.hold_ticks = round(hold_s / self.dt_control)
        self.inputs = Inputs(0.0, 0.0)
        self.fell = False
        self._encoder_zero = (self._wheel_angles()[0], self._wheel_angles()[1])

    @property
    def t(self) -> float:
        """Scenario time: negative while the scooter is held at power-up."""
        return (self.tick - self.hold_ticks) * self.dt_control

    @property
    def held(self) -> bool:
        return self.tick < self.hold_ticks

    def _wheel_angles(self) -> tuple[float, float]:
        """Each wheel's angle against the platform (φ − θ), what its encoder measures."""
        v = self.params.vehicle
        half = 0.5 * v.track_m * self.state[2]
        x = self.state[X]
        theta = self.state[THETA]
        return (x + half) / v.wheel_radius_m - theta, (x - half) / v.wheel_radius_m - theta

    def _wheel_rel_speeds(self) -> tuple[float, float]:
        v = self.params.vehicle
        half = 0.5 * v.track_m * self.state[DELTA_DOT]
        xd, thd = self.state[X_DOT], self.state[THETA_DOT]
        return (xd + half) / v.wheel_radius_m - thd, (xd - half) / v.wheel_radius_m - thd

    def truth(self, t: float, state: np.ndarray, push_force: float) -> dict[str, float]:
        """The trajectory's plant-side columns for the period that began at `t` in `state`
        (the motors' torque and the rider's lean as they were over that period)."""
        sc = self.scenario
        return {
            "t": t,
            "x": state[X],
            "v": state[X_DOT],
            "theta": state[THETA],
            "theta_dot": state[THETA_DOT],
            "delta": state[DELTA],
            "delta_dot": state[DELTA_DOT],
            "speed_ref": sc.speed.at(t),
            "yaw_rate_ref": sc.steer.at(t),
            "C_L": self.inputs.torque_left_nm,
            "C_R": self.inputs.torque_right_nm,
            "lean": self.rider.lean_rad,
            "handlebar": self.rider.handlebar_rad,
            "push_force": push_force,
        }

    def sample(self) -> PlantSamples:
        if self.held:
            state_dot = np.zeros_like(self.state)
        else:
            state_dot = self.model.derivatives(self.state, self.inputs)
        left, right = self._wheel_angles()
        return PlantSamples(
            tick=self.tick,
            imu=self.imu.sample(self.state, state_dot),
            pot_counts=self.pot.sample(self.rider.handlebar_rad),
            encoder_left=self.encoder.sample(left - self._encoder_zero[0]),
            encoder_right=self.encoder.sample(right - self._encoder_zero[1]),
        )

    def advance(self, demand_left_nm: float, demand_right_nm: float) -> None:
        """Integrate one control period with the wheel drivers' demands held (zero-order hold)."""
        if self.held:
            self.tick += 1
            return
        sc = self.scenario
        t0 = self.t
        # The rider sees the acceleration coming: the slope of the target over the window
        # they look ahead and behind, so that the lean changes around a corner of the
        # profile instead of after it.
        h = max(0.5 * self.dt_control, 0.5 * self.rider.params.anticipation_s)
        target_accel = (sc.speed.at(t0 + h) - sc.speed.at(t0 - h)) / (2.0 * h)
        self.rider.step(
            self.dt_control,
            speed_mps=self.state[X_DOT],
            target_mps=sc.speed.at(t0),
            target_accel_mps2=target_accel,
            yaw_rate=self.state[DELTA_DOT],
            target_yaw_rate=sc.steer.at(t0),
        )
        model = self.model
        state = self.state.tolist()
        for i in range(self.substeps):
            t = t0 + i * self.dt_physics
            rel_left, rel_right = self._wheel_rel_speeds()
            push_force, push_height = sc.push_at(t)
            self.inputs = inputs = Inputs(
                torque_left_nm=self.motor_left.step(demand_left_nm, rel_left),
                torque_right_nm=self.motor_right.step(demand_right_nm, rel_right),
                push_force_n=push_force,
                push_height_m=push_height,
                lean_rad=self.rider.lean_rad,
            )
            if self._step is rk4_step:  # on floats: the same step, without numpy's overhead
                state = rk4_floats(lambda y, u=inputs: model.rates(y, u), state, self.dt_physics)
            else:
                state = self._step(
                    lambda y, u=inputs: model.derivatives(y, u), np.array(state), self.dt_physics
                ).tolist()
            self.state = np.array(state)
        self.tick += 1
        if not np.isfinite(self.state).all() or abs(self.state[THETA]) > FALL_TILT_RAD:
            self.fell = True
