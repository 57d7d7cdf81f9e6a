"""The estimators of Section 4 on synthetic, seeded signals whose truth is known.

Noise levels are the plant's defaults (gyro 0.05 °/s and accelerometer 4 mg per sample, 1.5
ADC counts on the handlebar); each bound below is stated with the figure it was measured at.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware.board_config import STANDARD_GRAVITY, EncoderScale
from firmware.pitch_filter import (
    DEG2_TO_RAD2,
    ImuNoise,
    PitchFilter,
    PitchFilterParams,
    TiltWindow,
    accel_tilt,
)
from firmware.yaw_filter import (
    DEFAULT_HANDLEBAR_R,
    DEFAULT_YAW_R,
    HandlebarFilter,
    YawFilter,
    encoder_yaw_variance,
    q_for_bandwidth,
)

DT = 0.005  # 200 Hz
GYRO_NOISE = math.radians(0.05)  # [rad/s], one sigma per sample
ACCEL_ANGLE_NOISE = 0.004  # [rad]: 4 mg of f_x noise at 1 g


def tkj_kalman_degrees(gyro_dps, accel_deg, dt, p: PitchFilterParams):
    """TKJ Electronics' KalmanFilter::getAngle, transcribed, in its own units (degrees),
    P starting at diag(p0_angle, p0_bias) (TKJ's own start is P = 0)."""
    angle, bias = 0.0, 0.0
    P = [[p.p0_angle, 0.0], [0.0, p.p0_bias]]
    out = []
    for new_rate, new_angle in zip(gyro_dps, accel_deg, strict=True):
        rate = new_rate - bias
        angle += dt * rate
        P[0][0] += dt * (dt * P[1][1] - P[0][1] - P[1][0] + p.q_angle)
        P[0][1] -= dt * P[1][1]
        P[1][0] -= dt * P[1][1]
        P[1][1] += p.q_bias * dt
        S = P[0][0] + p.r_measure
        K = [P[0][0] / S, P[1][0] / S]
        y = new_angle - angle
        angle += K[0] * y
        bias += K[1] * y
        P00, P01 = P[0][0], P[0][1]
        P[0][0] -= K[0] * P00
        P[0][1] -= K[0] * P01
        P[1][0] -= K[1] * P00
        P[1][1] -= K[1] * P01
        out.append((angle, bias))
    return np.array(out)


def slow_sine(duration: float, amplitude_deg: float = 3.0, freq_hz: float = 0.3):
    t = np.arange(0.0, duration, DT)
    w = 2 * math.pi * freq_hz
    a = math.radians(amplitude_deg)
    return t, a * np.sin(w * t), a * w * np.cos(w * t)


@pytest.mark.parametrize("p0", [0.0, 1.0], ids=["TKJ P0=0", "P0=1"])
def test_pitch_filter_in_radians_is_tkj_filter_in_degrees(p0):
    rng = np.random.default_rng(11)
    t, theta, theta_dot = slow_sine(3.0)
    gyro = theta_dot + math.radians(0.5) + rng.normal(0, GYRO_NOISE, t.size)
    accel = theta + rng.normal(0, ACCEL_ANGLE_NOISE, t.size)
    params = PitchFilterParams.tkj(p0_angle=p0, p0_bias=p0)
    f = PitchFilter(params, DT)
    ours = np.array([f.update(g, a)[0] for g, a in zip(gyro, accel, strict=True)])
    ref = tkj_kalman_degrees(np.degrees(gyro), np.degrees(accel), DT, params)
    np.testing.assert_allclose(np.degrees(ours), ref[:, 0], rtol=0, atol=1e-9)
    assert math.degrees(f.bias) == pytest.approx(ref[-1, 1], abs=1e-9)
    assert params.q_angle_rad == pytest.approx(0.001 * DEG2_TO_RAD2)


def test_pitch_filter_finds_the_gyro_bias_and_tracks_the_angle():
    rng = np.random.default_rng(3)
    true_bias = math.radians(0.8)
    t, theta, theta_dot = slow_sine(20.0)
    gyro = theta_dot + true_bias + rng.normal(0, GYRO_NOISE, t.size)
    accel = theta + rng.normal(0, ACCEL_ANGLE_NOISE, t.size)
    f = PitchFilter(PitchFilterParams(), DT)
    est = np.array([(*f.update(g, a), f.bias) for g, a in zip(gyro, accel, strict=True)])
    bias_err = np.degrees(np.abs(est[:, 2] - true_bias))
    angle_err = np.degrees(np.abs(est[:, 0] - theta))
    settled = t >= 3.0
    # Measured (seed 3, R = 1 deg²): |b̂ − b| ≤ 0.096 °/s from 3 s on, ≤ 0.029 °/s from 5 s,
    # 0.011 °/s rms in steady state; the angle error ≤ 0.05° from 5 s on, 0.015° rms (the
    # accelerometer alone: 0.23° rms).
    assert bias_err[settled].max() < 0.15
    assert abs(np.mean(np.degrees(est[t >= 5.0, 2] - true_bias))) < 0.03
    assert angle_err[t >= 5.0].max() < 0.15
    assert np.sqrt(np.mean(angle_err[t >= 5.0] ** 2)) < 0.05
    # The rate handed on is the gyro less the bias after the update.
    assert f.rate == pytest.approx(gyro[-1] - f.bias)
    assert est[-1, 1] == pytest.approx(f.rate)


def test_pitch_filter_starts_in_its_steady_state():
    # The default P0 is the Riccati solution: updates leave P where it is, and the gain is
    # the small steady one from the first sample (a wide P0 would give K ≈ 1).
    f = PitchFilter(PitchFilterParams(), DT)
    P0 = f.P
    for _ in range(5):
        f.update(0.01, 0.02)
    np.testing.assert_allclose(f.P, P0, rtol=1e-9)
    f.reset(0.0)
    f.update(0.0, 1.0)
    assert 0.0 < f.angle < 0.02  # K₀ ≈ 0.0066 per sample at 200 Hz


def test_pitch_filter_reset_and_validation():
    f = PitchFilter(PitchFilterParams(), DT)
    f.reset(0.2, bias=0.01)
    assert (f.angle, f.bias) == (0.2, 0.01)
    with pytest.raises(ValueError, match="finite"):
        f.update(float("nan"), 0.0)
    with pytest.raises(ValueError, match="q_bias"):
        PitchFilterParams(q_bias=0.0)
    with pytest.raises(ValueError, match="r_measure"):
        PitchFilterParams(r_measure=float("inf"))
    with pytest.raises(ValueError, match="p0_bias"):
        PitchFilterParams(p0_bias=-1.0)
    with pytest.raises(ValueError, match="dt"):
        PitchFilter(PitchFilterParams(), -1.0)


def test_estimate_noise_is_what_the_filter_leaves_on_white_sensor_noise():
    """`estimate_noise` (which sets the robust dead-zone) against the measured spread of θ̂
    and θ̇̂ on a still platform with the IMU's white noise: σ_θ̂ ≈ 0.016°, σ_θ̇̂ = 0.05 °/s."""
    imu = ImuNoise()
    f = PitchFilter(PitchFilterParams(), DT)
    sigma_theta, sigma_rate = f.estimate_noise(imu)
    rng = np.random.default_rng(5)
    n = 30000  # θ̂'s error is correlated over ~150 periods: ~200 independent spans
    gyro = rng.normal(0.0, math.radians(imu.gyro_noise_dps), n)
    accel = rng.normal(0.0, imu.accel_noise_g, n)
    out = np.array([f.update(w, a) for w, a in zip(gyro, accel, strict=True)])
    assert np.std(out[2000:, 0]) == pytest.approx(sigma_theta, rel=0.12)
    assert np.std(out[2000:, 1]) == pytest.approx(sigma_rate, rel=0.05)
    assert math.degrees(sigma_theta) == pytest.approx(0.016, abs=0.001)
    # The accelerometer's share dominates σ_θ̂ (the gyro's random walk adds ~1 %), and K is
    # the filter's own: twice the accelerometer's noise gives twice the angle's.
    noisier = f.estimate_noise(ImuNoise(accel_noise_g=2 * imu.accel_noise_g))[0]
    assert noisier / sigma_theta == pytest.approx(2.0, rel=0.02)


def test_estimate_noise_is_computed_once_per_configuration():
    """A sweep builds a master per run: the 0.05–0.35 s of the noise's fixed point is paid
    once per (params, dt, imu), and a different configuration is not served another's."""
    from firmware.pitch_filter import _output_noise

    imu = ImuNoise(accel_noise_g=0.0041)
    first = PitchFilter(PitchFilterParams(), DT).estimate_noise(imu)
    hits = _output_noise.cache_info().hits
    again = PitchFilter(PitchFilterParams(), DT).estimate_noise(imu)
    assert again == first
    assert _output_noise.cache_info().hits == hits + 1
    other_rate = PitchFilter(PitchFilterParams(), 0.002).estimate_noise(imu)
    other_r = PitchFilter(PitchFilterParams(r_measure=3.0), DT).estimate_noise(imu)
    assert other_rate[0] != first[0] and other_r[0] != first[0]


def test_pitch_filter_without_a_measurement_follows_the_gyro_and_holds_the_bias():
    f = PitchFilter(PitchFilterParams(), DT)
    f.reset(0.01, bias=0.002)
    for _ in range(100):
        angle, rate = f.update_with_window(0.052, None)
    assert f.bias == 0.002
    assert rate == pytest.approx(0.05)
    assert angle == pytest.approx(0.01 + 100 * DT * 0.05)
    with pytest.raises(ValueError, match="gyro"):
        f.update_with_window(float("inf"), None)


@pytest.mark.slow
def test_pitch_estimate_stays_within_a_degree_of_the_truth_while_the_torque_chatters():
    """The paper's law at 200 Hz in `balance` falls into a limit cycle, the torque bang-bang
    at the wheels' limit most of the time. The accelerometer's angle then reads tens of
    degrees (the chatter's accelerations, which the lagging odometry cannot compensate), with
    an error that follows the chatter: not noise. Before, the filter kept using it with R
    inflated ~1550×, and its bias estimate ran from the gyro's −0.6 °/s to −1.4 °/s: θ̂ went
    5.4° from the true tilt (measured). Now such samples are not used at all: the gyro
    carries θ̂, corrected every 0.25 s by the tilt of a window in which the chatter cancels
    (`TiltWindow`; measured: 0.31° at most with the gyro alone, 0.07° with the window)."""
    from escooter.bench import LockstepBench
    from plant.dynamics import THETA
    from plant.scenario import builtin

    scenario = builtin("balance")
    scenario = dataclasses.replace(
        scenario, controller=dataclasses.replace(scenario.controller, kind="paper")
    )
    bench = LockstepBench(scenario)
    plant = bench.boards.plant.plant
    truth: dict[int, float] = {}
    sample = plant.sample

    def sample_and_record():
        s = sample()
        truth[s.tick] = float(plant.state[THETA])
        return s

    plant.sample = sample_and_record
    master = bench.boards.master.controller
    update = master.pitch_filter.update
    estimates: list[float] = []

    def update_and_record(*args, **kwargs):
        angle, rate = update(*args, **kwargs)
        estimates.append(angle)
        return angle, rate

    master.pitch_filter.update = update_and_record
    update_with_window = master.pitch_filter.update_with_window

    def window_update_and_record(*args, **kwargs):
        angle, rate = update_with_window(*args, **kwargs)
        estimates.append(angle)
        return angle, rate

    master.pitch_filter.update_with_window = window_update_and_record
    trajectory = bench.run()
    assert not plant.fell
    assert np.mean(trajectory["saturated"]) > 0.5  # the limit cycle is there
    # The filter runs once per sampled tick after the calibration: align with the last ticks.
    true_tilt = np.array([truth[k] for k in sorted(truth)])[-len(estimates) :]
    error = np.degrees(np.array(estimates) - true_tilt)
    assert np.max(np.abs(error)) < 1.0
    bias_true = math.radians(-0.6)  # plant.params.SensorParams' gyro bias on the pitch axis
    assert master.pitch_filter.bias == pytest.approx(bias_true, abs=math.radians(0.1))


def chattering_platform(seed: int, duration: float = 8.0, lag: int = 1):
    """A platform tilting slowly (2° at 0.4 Hz) while a bang-bang torque chatters: the axle's
    acceleration switches between ±15 m/s² every 1 to 3 periods through a 1.5 ms current-loop
    lag (integrated at 20 sub-steps), sampled once per period as the boards see it: the
    accelerometer (4 mg), the gyro with a bias (0.05 °/s), and the wheel's angle against the
    platform on a 16384-count encoder, `lag` periods late."""
    rng = np.random.default_rng(seed)
    sub, tau, radius = 20, 0.0015, 0.2
    n = round(duration / DT)
    t = np.arange(n) * DT
    w = 2 * math.pi * 0.4
    theta, theta_dot = math.radians(2.0) * np.sin(w * t), math.radians(2.0) * w * np.cos(w * t)
    demand, accel, v, x = 15.0, 0.0, 0.0, 0.0
    x_s, a_s, hold = np.empty(n), np.empty(n), 0
    for k in range(n):
        x_s[k], a_s[k] = x, accel
        if hold == 0:
            demand, hold = -demand, int(rng.integers(1, 4))
        hold -= 1
        for _ in range(sub):
            h = DT / sub
            accel += (demand - v * 0.5 - accel) * (1.0 - math.exp(-h / tau))
            v += accel * h
            x += v * h
    g = 9.8
    noise = 0.004 * STANDARD_GRAVITY
    f_x = a_s * np.cos(theta) - g * np.sin(theta) + rng.normal(0, noise, n)
    f_z = a_s * np.sin(theta) + g * np.cos(theta) + rng.normal(0, noise, n)
    bias = math.radians(-0.6)
    gyro = theta_dot + bias + rng.normal(0, GYRO_NOISE, n)
    step = 2 * math.pi / EncoderScale().counts_per_rev
    rel = np.round((x_s / radius - theta) / step) * step
    rel_late = np.concatenate([np.full(lag, rel[0]), rel[: n - lag]])
    return t, theta, bias, f_x, f_z, gyro, rel_late


@pytest.mark.parametrize("seed", [1, 2])
def test_tilt_window_sees_the_tilt_through_a_chattering_torque(seed):
    t, theta, bias, f_x, f_z, gyro, rel = chattering_platform(seed)
    # Sample by sample the accelerometer's angle is useless: tens of degrees off.
    per_sample = np.array([accel_tilt(a, b) for a, b in zip(f_x, f_z, strict=True)]) - theta
    assert np.degrees(np.abs(per_sample)).max() > 45.0
    window = TiltWindow(DT, 0.25, 0.004, odometry_lag_periods=1)
    f = PitchFilter(PitchFilterParams(), DT)
    f.reset(0.0, bias + math.radians(0.2))  # as a calibration at rest would leave it, and worse
    errors, observations = [], []
    for k in range(t.size):
        obs = window.push(f_x[k], f_z[k], gyro[k], rel[k], 0.2)
        angle, _ = f.update_with_window(gyro[k], obs)
        errors.append(angle - theta[k])
        if obs is not None:
            # What the observation says: θ(now) + b·lever, to within its own R.
            observations.append((obs.tilt_now_rad - theta[k] - bias * obs.bias_lever_s, obs))
    assert len(observations) == pytest.approx(t.size / 50 - 2, abs=1)
    obs_error = np.degrees([e for e, _ in observations])
    sigma = np.degrees([math.sqrt(o.variance_rad2) for _, o in observations])
    # Measured (seeds 1, 2): the observation within 0.16° of its truth, R about (0.27°)²
    # here (the chatter's share dominates); the filter within 0.2° from 2 s on, and b̂
    # started 0.2 °/s off ends within 0.012 °/s (through H = [1, lever]).
    assert np.abs(obs_error).max() < 0.3
    assert np.all(np.abs(obs_error) < 3 * sigma)
    assert np.degrees(np.abs(errors)[t >= 2.0]).max() < 0.3
    assert math.degrees(abs(f.bias - bias)) < 0.05


def test_tilt_window_validation():
    with pytest.raises(ValueError, match="half_width_s"):
        TiltWindow(DT, 0.0)
    with pytest.raises(ValueError, match="odometry_lag_periods"):
        TiltWindow(DT, 0.25, odometry_lag_periods=-1)
    with pytest.raises(ValueError, match="gyro"):
        PitchFilter(PitchFilterParams(), DT).update_with_window(float("nan"), None)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ride", "scripts/scenarios/hard-stop.toml"])
def test_pitch_estimate_stays_within_a_degree_under_the_paper_laws_limit_cycle(name):
    """`paper` in a ride or a hard stop: before the windowed tilt, the gated filter held b̂
    from the onset of the cycle and θ̂ drifted 17.6° (ride) and 8.8° (hard stop) from the
    true tilt, the body following it; with it, 0.53° at most in both (measured)."""
    from pathlib import Path

    from escooter.sim import run_scenario
    from plant.scenario import load

    path = Path(__file__).resolve().parents[1] / name
    scenario = load(str(path) if name.endswith(".toml") else name)
    scenario = dataclasses.replace(
        scenario, controller=dataclasses.replace(scenario.controller, kind="paper")
    )
    traj = run_scenario(scenario)
    after = traj["t"] >= 2.0
    assert np.mean(traj["saturated"]) > 0.1  # the torque does chatter
    error = np.degrees(np.abs(traj["theta_est"] - traj["theta"]))[after]
    assert error.max() < 1.0


# ---------------------------------------------------------------------------------------
# The accelerometer's tilt
# ---------------------------------------------------------------------------------------


def specific_force(theta: float, a: float, g: float = STANDARD_GRAVITY) -> tuple[float, float]:
    """What the accelerometer reads tilted by θ while accelerating forward at a."""
    return a * math.cos(theta) - g * math.sin(theta), a * math.sin(theta) + g * math.cos(theta)


@pytest.mark.parametrize("theta_deg", [-30.0, -7.5, -1.0, 0.0, 0.3, 5.0, 20.0, 45.0])
def test_accel_tilt_exact_at_rest(theta_deg):
    theta = math.radians(theta_deg)
    f_x, f_z = specific_force(theta, 0.0)
    assert accel_tilt(f_x, f_z) == pytest.approx(theta, abs=1e-12)
    # Only the direction counts: a 5 % scale error changes nothing.
    assert accel_tilt(1.05 * f_x, 1.05 * f_z) == pytest.approx(theta, abs=1e-12)


@pytest.mark.parametrize("a", [-3.0, -0.5, 0.2, 1.0, 2.5])
@pytest.mark.parametrize("theta_deg", [-5.0, 0.0, 3.0])
def test_accel_tilt_compensates_forward_acceleration(a, theta_deg):
    theta = math.radians(theta_deg)
    f_x, f_z = specific_force(theta, a)
    uncompensated = accel_tilt(f_x, f_z) - theta
    compensated = accel_tilt(f_x, f_z, forward_accel_mps2=a) - theta
    # Without the odometry the angle is off by atan(a/g) ≈ a/g — speeding up looks like
    # leaning back; with it, exact.
    assert uncompensated == pytest.approx(-math.atan2(a, STANDARD_GRAVITY), rel=1e-9)
    assert abs(compensated) < 1e-9 * abs(a / STANDARD_GRAVITY)


def test_accel_tilt_validation():
    with pytest.raises(ValueError, match="f_x"):
        accel_tilt(float("nan"), 9.8)
    with pytest.raises(ValueError, match="g"):
        accel_tilt(0.0, 9.8, 0.0, g=0.0)


# ---------------------------------------------------------------------------------------
# Yaw and handlebar
# ---------------------------------------------------------------------------------------

TRACK = 0.6
WHEEL_R = 0.2


def quantise(x_m: np.ndarray, counts_per_rev: int) -> np.ndarray:
    step = 2 * math.pi * WHEEL_R / counts_per_rev
    return np.round(x_m / step) * step


@pytest.mark.parametrize("counts_per_rev", [EncoderScale().counts_per_rev, 4096])
def test_yaw_filter_tracks_a_constant_rate_turn(counts_per_rev):
    """Straight at 2 m/s for 1 s, then a 0.5 rad/s turn, wheels quantised to encoder counts."""
    rate, t_turn = 0.5, 1.0
    t = np.arange(0.0, 3.0, DT)
    delta = rate * np.clip(t - t_turn, 0.0, None)
    x_left = quantise(2.0 * t + 0.5 * TRACK * delta, counts_per_rev)
    x_right = quantise(2.0 * t - 0.5 * TRACK * delta, counts_per_rev)
    r = encoder_yaw_variance(counts_per_rev, WHEEL_R, TRACK)
    f = YawFilter(DT, q=q_for_bandwidth(50.0, r, DT), r=r)
    est = np.array([f.update(xl, xr, TRACK) for xl, xr in zip(x_left, x_right, strict=True)])
    in_turn = t >= t_turn + 0.2
    # Measured at 16384 counts: |δ̂ − δ| ≤ 4.6e-5 rad (0.9 σ_δ), δ̇̂ noise 0.55 mrad/s; at
    # 4096 counts 3.2e-4 rad (1.5 σ_δ) and 4.7 mrad/s. The model is type 2: no steady lag on
    # a constant rate (mean δ̇̂ error measured < 1e-4 rad/s).
    sigma_delta = math.sqrt(r)
    assert np.abs(est[in_turn, 0] - delta[in_turn]).max() < 6 * sigma_delta
    assert abs(np.mean(est[in_turn, 1]) - rate) < 0.01 * rate
    assert np.std(est[in_turn, 1]) < 0.02 * rate
    # The turn's onset: δ̇̂ reaches 90 % of the rate in 55 ms (≈ 2.75/ω_f at ω_f = 50 rad/s).
    reached = t[(t >= t_turn) & (est[:, 1] >= 0.9 * rate)][0]
    assert reached - t_turn < 0.07
    assert (f.delta, f.delta_dot) == tuple(est[-1])


def test_yaw_filter_defaults_follow_the_board_encoder():
    assert (
        pytest.approx(encoder_yaw_variance(EncoderScale().counts_per_rev, WHEEL_R, TRACK))
        == DEFAULT_YAW_R
    )
    with pytest.raises(ValueError, match="track_m"):
        YawFilter().update(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="q"):
        YawFilter(DT, q=-1.0)


def test_handlebar_filter_reduces_noise_and_follows_the_rider():
    rng = np.random.default_rng(5)
    sigma = math.sqrt(DEFAULT_HANDLEBAR_R)
    # Held still: the variance falls by ≥ 8× (measured 12.5× at the 15 rad/s bandwidth).
    raw = 0.1 + rng.normal(0.0, sigma, 4000)
    f = HandlebarFilter(DT)
    out = np.array([f.update(z) for z in raw])
    assert np.var(raw[400:]) / np.var(out[400:]) > 8.0
    assert np.mean(out[400:]) == pytest.approx(0.1, abs=3 * sigma)
    # A rider swinging the bar ±0.2 rad at 0.5 Hz: followed within 8 % (measured 4 %).
    t = np.arange(0.0, 10.0, DT)
    bar = 0.2 * np.sin(2 * math.pi * 0.5 * t)
    f = HandlebarFilter(DT)
    out = np.array([f.update(z) for z in bar + rng.normal(0.0, sigma, t.size)])
    assert np.abs(out - bar)[t > 1.0].max() < 0.08 * 0.2
    # The first sample is taken as it is: no false transient at boot with the bar turned.
    assert HandlebarFilter(DT).update(0.15) == 0.15
