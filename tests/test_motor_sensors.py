"""The wheel motors' envelope and lag, and the sensors' raw counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware.board_config import EncoderScale, ImuScale, PotScale
from plant.dynamics import DELTA_DOT, THETA, THETA_DOT, X_DOT
from plant.motor import WheelMotor
from plant.params import MotorParams, SensorParams, VehicleParams
from plant.sensors import STANDARD_GRAVITY, Imu, ImuSample, Potentiometer, WheelEncoder

QUIET = SensorParams(gyro_bias_dps=(0.0, 0.0, 0.0), noise=False)

# --- Motor --------------------------------------------------------------------------------


def no_load_speed(p: MotorParams) -> float:
    return p.pack_voltage_v / p.back_emf_v_per_rad_s


def test_current_loop_reaches_63_percent_in_one_time_constant():
    params = MotorParams()
    steps = 15
    motor = WheelMotor(params, dt=params.current_loop_tau_s / steps)
    torques = [motor.step(10.0, 0.0) for _ in range(steps * 5)]
    assert torques[steps - 1] == pytest.approx(10.0 * (1.0 - math.exp(-1.0)), rel=1e-9)
    assert all(b > a for a, b in zip(torques, torques[1:], strict=False))  # monotone rise
    assert torques[-1] == pytest.approx(10.0, rel=0.01)  # 5 τ: within 1 %


def test_peak_torque_caps_at_standstill():
    motor = WheelMotor(MotorParams(), dt=1e-3)
    for _ in range(50):
        motor.step(500.0, 0.0)
    assert motor.torque_nm == pytest.approx(MotorParams().peak_torque_nm)
    for _ in range(50):
        motor.step(-500.0, 0.0)
    assert motor.torque_nm == pytest.approx(-MotorParams().peak_torque_nm)


def test_back_emf_caps_torque_near_no_load_speed():
    params = MotorParams()
    omega = 0.95 * no_load_speed(params)
    expected = params.back_emf_v_per_rad_s * (
        params.pack_voltage_v - params.back_emf_v_per_rad_s * omega
    )
    expected /= params.phase_resistance_ohm
    assert expected < 0.2 * params.peak_torque_nm  # well inside the back-EMF region
    for sign in (1.0, -1.0):  # motoring in either direction of travel
        motor = WheelMotor(params, dt=1e-3)
        for _ in range(50):
            motor.step(sign * 80.0, sign * omega)
        assert motor.torque_nm == pytest.approx(sign * expected, rel=1e-9)
    # At and above no-load speed the motor can no longer drive.
    motor = WheelMotor(params, dt=1e-3)
    for _ in range(50):
        motor.step(80.0, 1.1 * no_load_speed(params))
    assert motor.torque_nm == 0.0


def test_braking_is_allowed_above_no_load_speed():
    params = MotorParams()
    omega = 1.1 * no_load_speed(params)
    motor = WheelMotor(params, dt=1e-3)
    for _ in range(50):
        motor.step(-50.0, omega)  # against the spin: regenerating
    assert motor.torque_nm == pytest.approx(-50.0, rel=1e-6)
    assert motor.limit_nm(omega, -1.0) == params.peak_torque_nm
    assert motor.limit_nm(omega, +1.0) == 0.0


def test_envelope_clips_a_lagging_torque_when_speed_rises():
    params = MotorParams()
    motor = WheelMotor(params, dt=1e-3)
    for _ in range(50):
        motor.step(80.0, 0.0)
    omega = 0.9 * no_load_speed(params)
    torque = motor.step(80.0, omega)
    assert torque == pytest.approx(motor.limit_nm(omega, 1.0))
    assert torque < 80.0


def test_nan_demand_is_rejected():
    motor = WheelMotor(MotorParams(), dt=1e-3)
    with pytest.raises(ValueError, match="NaN"):
        motor.step(float("nan"), 0.0)
    with pytest.raises(ValueError):
        WheelMotor(MotorParams(), dt=0.0)


# --- IMU ----------------------------------------------------------------------------------


def make_imu(sensors: SensorParams = QUIET, seed: int = 0, vehicle: VehicleParams | None = None):
    return Imu(sensors, ImuScale(), vehicle or VehicleParams(), np.random.default_rng(seed))


def state_of(theta=0.0, x_dot=0.0, theta_dot=0.0, delta_dot=0.0) -> np.ndarray:
    state = np.zeros(6)
    state[THETA], state[X_DOT], state[THETA_DOT], state[DELTA_DOT] = (
        theta,
        x_dot,
        theta_dot,
        delta_dot,
    )
    return state


def accel_of(x_ddot=0.0, theta_ddot=0.0, delta_ddot=0.0, base: np.ndarray | None = None):
    """A state derivative carrying the given accelerations (rates copied from `base`)."""
    state_dot = np.zeros(6)
    if base is not None:
        state_dot[:3] = base[3:]
    state_dot[X_DOT], state_dot[THETA_DOT], state_dot[DELTA_DOT] = x_ddot, theta_ddot, delta_ddot
    return state_dot


@pytest.mark.parametrize("theta", [-0.5, -0.1, 0.0, 0.05, 0.3])
def test_accelerometer_at_rest_gives_the_tilt(theta):
    sample = make_imu().sample(state_of(theta), np.zeros(6))
    assert math.atan2(-sample.accel_x, sample.accel_z) == pytest.approx(theta, abs=2e-4)
    assert sample.accel_y == 0
    # It feels the plant's gravity, in units of standard g.
    magnitude = math.hypot(sample.accel_x, sample.accel_z) / ImuScale().accel_lsb_per_g
    assert magnitude == pytest.approx(VehicleParams().gravity_mps2 / STANDARD_GRAVITY, abs=2e-4)


def test_accelerometer_feels_forward_acceleration():
    scale = ImuScale()
    a = 2.0
    sample = make_imu().sample(state_of(), accel_of(x_ddot=a))
    assert sample.accel_x == pytest.approx(a / STANDARD_GRAVITY * scale.accel_lsb_per_g, abs=1)
    # Which a tilt estimate from the accelerometer alone mistakes for a backward tilt.
    assert math.atan2(-sample.accel_x, sample.accel_z) < -0.1


def test_accelerometer_feels_pitch_acceleration_at_its_height():
    """At θ = 0 the IMU, h above the axle, moves forward at ẍ + h θ̈."""
    vehicle = VehicleParams(imu_height_m=0.3)
    sample = make_imu(vehicle=vehicle).sample(state_of(), accel_of(x_ddot=1.0, theta_ddot=-4.0))
    expected = (1.0 - 0.3 * 4.0) / STANDARD_GRAVITY * ImuScale().accel_lsb_per_g
    assert sample.accel_x == pytest.approx(expected, abs=1)


def test_accelerometer_feels_the_turn():
    """Forward at 3 m/s turning counter-clockwise (δ̇ < 0, eq. 6): the centripetal
    acceleration, ẋ |δ̇|, points to the left (+y)."""
    state = state_of(x_dot=3.0, delta_dot=-0.5)
    sample = make_imu(vehicle=VehicleParams(imu_height_m=0.0)).sample(state, accel_of(base=state))
    assert sample.accel_y == pytest.approx(1.5 / STANDARD_GRAVITY * 8192.0, abs=1)


@pytest.mark.parametrize("seed", range(5))
def test_accelerometer_matches_differentiated_kinematics(seed):
    """Independent of the sensor's closed form: take the IMU point's velocity in the world,
    v = ẋ e_f + h (c θ̇ e_f + s ψ̇ e_l − s θ̇ e_z) with the heading ψ = −δ, differentiate it
    numerically along constant-acceleration paths, add gravity and project on body axes."""
    rng = np.random.default_rng(seed)
    vehicle = VehicleParams(imu_height_m=0.4)
    h, g = vehicle.imu_height_m, vehicle.gravity_mps2
    q0 = rng.uniform(-0.5, 0.5, 3)  # x (unused), θ, ψ
    rates = rng.uniform(-2.0, 2.0, 3)  # ẋ, θ̇, ψ̇
    accels = rng.uniform(-3.0, 3.0, 3)  # ẍ, θ̈, ψ̈

    def frame(theta: float, psi: float):
        e_f = np.array([math.cos(psi), math.sin(psi), 0.0])
        e_l = np.array([-math.sin(psi), math.cos(psi), 0.0])
        return e_f, e_l, np.array([0.0, 0.0, 1.0])

    def imu_velocity(t: float) -> np.ndarray:
        _, theta, psi = q0 + rates * t + 0.5 * accels * t * t
        x_dot, theta_dot, psi_dot = rates + accels * t
        e_f, e_l, e_z = frame(theta, psi)
        s, c = math.sin(theta), math.cos(theta)
        return x_dot * e_f + h * (c * theta_dot * e_f + s * psi_dot * e_l - s * theta_dot * e_z)

    dt = 1e-5
    accel = (imu_velocity(dt) - imu_velocity(-dt)) / (2 * dt)
    specific = accel + np.array([0.0, 0.0, g])
    theta, psi = q0[1], q0[2]
    e_f, e_l, e_z = frame(theta, psi)
    s, c = math.sin(theta), math.cos(theta)
    body = [specific @ (c * e_f - s * e_z), specific @ e_l, specific @ (s * e_f + c * e_z)]

    state = np.array([0.0, theta, -psi, rates[0], rates[1], -rates[2]])
    state_dot = np.concatenate([state[3:], [accels[0], accels[1], -accels[2]]])
    sample = make_imu(vehicle=vehicle).sample(state, state_dot)
    counts_per_mps2 = ImuScale().accel_lsb_per_g / STANDARD_GRAVITY
    for measured, expected in zip(
        (sample.accel_x, sample.accel_y, sample.accel_z), body, strict=True
    ):
        assert measured == pytest.approx(expected * counts_per_mps2, abs=1.0)


def test_gyro_reads_body_rates_and_its_bias():
    bias = (0.8, -0.6, 0.3)
    scale = ImuScale()
    imu = make_imu(SensorParams(gyro_bias_dps=bias, noise=False))
    at_rest = imu.sample(state_of(), np.zeros(6))
    assert (at_rest.gyro_x, at_rest.gyro_y, at_rest.gyro_z) == tuple(
        round(b * scale.gyro_lsb_per_dps) for b in bias
    )
    theta, theta_dot, delta_dot = 0.2, 1.0, 0.5
    sample = make_imu().sample(
        state_of(theta, theta_dot=theta_dot, delta_dot=delta_dot), np.zeros(6)
    )
    dps = scale.gyro_lsb_per_dps * 180.0 / math.pi
    assert sample.gyro_y == pytest.approx(theta_dot * dps, abs=1)
    # Yaw of eq. (6) is clockwise; the gyro's z (up) reads the counter-clockwise rate −δ̇,
    # shared with its x axis as the body tilts.
    assert sample.gyro_z == pytest.approx(-math.cos(theta) * delta_dot * dps, abs=1)
    assert sample.gyro_x == pytest.approx(math.sin(theta) * delta_dot * dps, abs=1)


def test_imu_saturates_at_full_scale():
    sample = make_imu().sample(state_of(theta_dot=50.0), accel_of(x_ddot=-100.0))
    assert sample.gyro_y == ImuScale().full_scale_counts
    assert sample.accel_x == -ImuScale().full_scale_counts


def test_imu_noise_is_deterministic_per_seed_and_of_the_stated_size():
    sensors = SensorParams()
    state, state_dot = state_of(0.1), np.zeros(6)

    def samples(seed: int) -> list[ImuSample]:
        imu = make_imu(sensors, seed)
        return [imu.sample(state, state_dot) for _ in range(2000)]

    first = samples(11)
    assert first == samples(11)
    assert first != samples(12)
    accel_x = np.array([s.accel_x for s in first], dtype=float)
    gyro_y = np.array([s.gyro_y for s in first], dtype=float)
    scale = ImuScale()
    assert accel_x.std() == pytest.approx(sensors.accel_noise_g * scale.accel_lsb_per_g, rel=0.1)
    assert gyro_y.std() == pytest.approx(sensors.gyro_noise_dps * scale.gyro_lsb_per_dps, rel=0.15)
    assert gyro_y.mean() == pytest.approx(sensors.gyro_bias_dps[1] * scale.gyro_lsb_per_dps, abs=1)


def test_imu_without_noise_draws_nothing():
    rng = np.random.default_rng(3)
    imu = Imu(QUIET, ImuScale(), VehicleParams(), rng)
    imu.sample(state_of(0.1), np.zeros(6))
    assert rng.standard_normal() == np.random.default_rng(3).standard_normal()


# --- Potentiometer and encoder ------------------------------------------------------------


def test_potentiometer_counts():
    scale = PotScale()
    pot = Potentiometer(QUIET, scale, np.random.default_rng(0))
    assert pot.sample(0.0) == scale.centre_count
    assert pot.sample(scale.travel_rad) == scale.centre_count + scale.span_counts
    assert pot.sample(-scale.travel_rad) == scale.centre_count - scale.span_counts
    assert pot.sample(math.radians(90.0)) == scale.adc_counts - 1
    assert pot.sample(-math.radians(90.0)) == 0
    half_count = 0.5 / scale.counts_per_rad  # rounds to the nearest count
    assert pot.sample(0.9 * half_count) == scale.centre_count
    assert pot.sample(1.1 * half_count) == scale.centre_count + 1


def test_potentiometer_noise_is_deterministic_per_seed():
    sensors = SensorParams()

    def read(seed: int) -> list[int]:
        pot = Potentiometer(sensors, PotScale(), np.random.default_rng(seed))
        return [pot.sample(0.1) for _ in range(500)]

    counts = read(5)
    assert counts == read(5)
    assert np.std(counts) == pytest.approx(sensors.pot_noise_counts, rel=0.15)


def test_encoder_quantises_down():
    scale = EncoderScale()
    encoder = WheelEncoder(scale)
    one_count = 1.0 / scale.counts_per_rad
    assert encoder.sample(2.0 * math.pi) == scale.counts_per_rev
    assert encoder.sample(0.0) == 0
    assert encoder.sample(0.99 * one_count) == 0
    assert encoder.sample(1.01 * one_count) == 1
    assert encoder.sample(-0.01 * one_count) == -1  # floor, not truncation toward zero
