"""The plant's time steps: any control rate in range, each period the same whole number of
equal physics steps no longer than the slowest physics step allows."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from escooter.sim import run_scenario
from plant.hardware import Plant, physics_substeps
from plant.metrics import compute_metrics
from plant.params import PlantParams
from plant.scenario import ControllerSpec, Profile, builtin, with_overrides


@pytest.mark.parametrize(
    ("rate_hz", "substeps"),
    [(1000, 1), (500, 2), (300, 4), (250, 4), (200, 5), (150, 7), (100, 10), (50, 20)],
)
def test_substeps_are_the_fewest_that_reach_the_physics_rate(rate_hz, substeps):
    assert physics_substeps(rate_hz, 1000.0) == substeps
    # The fewest: one fewer would step slower than 1 kHz.
    assert (substeps - 1) * rate_hz < 1000.0 <= substeps * rate_hz * (1 + 1e-12)


@pytest.mark.parametrize("rate_hz", [0.0, -200.0, float("nan"), float("inf")])
def test_substeps_reject_a_rate_that_is_not_one(rate_hz):
    with pytest.raises(ValueError, match="control rate must be a positive number"):
        physics_substeps(rate_hz, 1000.0)


@pytest.mark.parametrize("rate_hz", [200.0, 300.0, 333.3, 70.0])
def test_plant_periods_hold_equal_steps_of_at_most_1_ms(rate_hz):
    s = dataclasses.replace(builtin("balance"), controller=ControllerSpec(rate_hz=rate_hz))
    plant = Plant(s, rate_hz, PlantParams())
    assert plant.dt_control == pytest.approx(1.0 / rate_hz, rel=1e-15)
    assert plant.substeps * plant.dt_physics == pytest.approx(plant.dt_control, rel=1e-15)
    assert plant.dt_physics <= 1e-3 * (1 + 1e-12)
    for _ in range(3):
        plant.advance(0.0, 0.0)
    assert plant.t == pytest.approx(3.0 / rate_hz)


def test_300_hz_balances_and_catches_the_push():
    """A rate that is no divisor of 1 kHz (it used to end in a traceback)."""
    s = with_overrides(builtin("push"), duration_s=3.5)
    s = dataclasses.replace(s, controller=ControllerSpec(rate_hz=300.0))
    traj = run_scenario(s)
    m = compute_metrics(traj, s)
    assert not m["fell"]
    assert m["settled"]
    assert len(traj) == pytest.approx(3.5 * 300, abs=1)
    assert np.allclose(np.diff(traj["t"]), 1.0 / 300.0)


def test_the_rider_sees_a_change_of_pace_coming():
    """The target's acceleration reaches the rider over their anticipation window: 0.1 s
    before a ramp starts, their plan already accelerates."""
    ramp_at = 0.1
    speed = Profile(((0.0, 0.0), (ramp_at, 0.0), (ramp_at + 2.0, 1.0)))
    s = dataclasses.replace(builtin("balance"), speed=speed, initial_tilt_deg=0.0)
    plant = Plant(s, s.controller.rate_hz, PlantParams())
    assert plant.rider.params.anticipation_s / 2 > ramp_at  # the window reaches the ramp
    plant.advance(0.0, 0.0)
    assert plant.rider.plan_accel_mps2 > 0.0
