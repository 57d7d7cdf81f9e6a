"""Whole closed-loop runs (`escooter sim`: the boards on virtual buses): rigorous plant,
real sensors and filters in the loop, noise on.

The `robust` controller at 200 Hz with one period of delay, as the issue asks; the
`paper` controller where the published law holds.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from escooter.bench import LockstepBench
from escooter.sim import run_scenario
from plant.metrics import compute_metrics
from plant.params import VehicleParams
from plant.scenario import Push, builtin, with_overrides


def run(scenario):
    traj = run_scenario(scenario)
    return traj, compute_metrics(traj, scenario)


@pytest.fixture(scope="module")
def balance():
    return run(builtin("balance"))


@pytest.fixture(scope="module")
def push():
    return run(builtin("push"))


@pytest.fixture(scope="module")
def ride():
    return run(builtin("ride"))


def test_default_loop_is_what_the_issue_specifies():
    s = builtin("push")
    assert (s.model, s.controller.kind, s.controller.rate_hz, s.controller.delay_periods) == (
        "rigorous",
        "robust",
        200.0,
        1,
    )
    assert s.noise


def test_balance_holds_within_0p3_deg_without_chattering(balance):
    traj, m = balance
    assert not m["fell"]
    after = traj["t"] >= 2.0
    assert np.max(np.abs(np.degrees(traj["theta"][after]))) <= 0.3
    assert m["saturated_fraction"] < 0.01


def test_push_recovers_within_one_second(push):
    _, m = push
    assert not m["fell"]
    assert m["settled"]
    assert m["settle_time_s"] <= 1.0


@pytest.mark.parametrize(("force_n", "height_m"), [(500.0, 1.6), (600.0, 1.8)])
def test_hard_push_at_shoulder_height_recovers_within_one_second(force_n, height_m):
    """The default push acts near the centre of gravity and barely tilts the scooter; a push
    high on the rider's body does, and must be caught as quickly."""
    s = replace(builtin("push"), pushes=(Push(2.0, force_n, 0.2, height_m),))
    traj, m = run(s)
    assert not m["fell"]
    assert m["max_tilt_deg"] > 0.5  # it did leave the band...
    assert m["settled"] and m["settle_time_s"] <= 1.0  # ...and came back in time


def test_ride_follows_speed_and_turns(ride):
    traj, m = ride
    assert not m["fell"]
    # The rider reaches the top speed and rides backward.
    assert np.max(traj["v"]) > 1.8
    assert np.min(traj["v"]) < -0.8
    assert m["speed_rms_error_mps"] < 0.35
    assert m["yaw_rate_rms_error_dps"] < 6.0
    # Both turns happen, each way round (the sign convention of eq. 6: + is clockwise).
    t = traj["t"]
    left = (t > 25.0) & (t < 27.0)
    right = (t > 29.0) & (t < 31.0)
    assert np.mean(np.degrees(traj["delta_dot"][left])) < -20.0
    assert np.mean(np.degrees(traj["delta_dot"][right])) > 20.0


def test_tilt_estimate_stays_close_while_accelerating(ride):
    traj, _ = ride
    accel = np.gradient(traj["v"], traj["t"])
    hard = np.abs(accel) > 0.3
    assert hard.sum() > 100, "the ride should contain accelerations"
    err_deg = np.degrees(np.abs(traj["theta_est"] - traj["theta"]))
    assert np.max(err_deg[hard]) < 0.5


def test_pitch_filter_finds_the_true_gyro_bias_while_balancing():
    """Forget the bias the calibration measured: the filter alone must find it in the loop."""
    bench = LockstepBench(with_overrides(builtin("balance"), duration_s=10.0))
    plant = bench.boards.plant.plant
    start = plant.hold_ticks + 1
    bench.advance_to(start)
    pitch_filter = bench.boards.master.controller.pitch_filter
    pitch_filter.reset(pitch_filter.angle, 0.0)
    bench.advance_to(start + int(8 * bench.scenario.controller.rate_hz))
    assert not plant.fell
    true_bias = math.radians(plant.params.sensors.gyro_bias_dps[1])
    assert pitch_filter.bias == pytest.approx(true_bias, abs=math.radians(0.05))


@pytest.mark.slow
@pytest.mark.parametrize("rider_kg", [40.0, 70.0, 100.0])
@pytest.mark.parametrize("L", [0.65, 0.85, 1.05])
def test_riders_and_heights_survive_the_default_push(rider_kg, L):
    base = builtin("push")
    s = replace(base, vehicle=VehicleParams(rider_mass_kg=rider_kg, body_cog_height_m=L))
    _, m = run(s)
    assert not m["fell"], m


def test_same_seed_same_trajectory():
    s = with_overrides(builtin("push"), duration_s=2.5)
    a, b = run_scenario(s), run_scenario(s)
    assert a.rows == b.rows
    c = run_scenario(with_overrides(s, seed=s.seed + 1))
    assert c.rows != a.rows
