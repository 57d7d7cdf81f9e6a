"""The rider's speed loop: a plan within the lean limits, and a PI that does not wind up.

The fast tests put the rider on the scooter it assumes (the balance loop holds the platform
level, so a lean λ accelerates it at λ / lean_per_accel); the closed-loop test runs the
boards and the rigorous plant.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from escooter.sim import run_scenario
from firmware.board_config import BoardConfig
from plant.params import VehicleParams
from plant.rider import Rider, RiderParams
from plant.scenario import Profile, builtin

DT = 0.005  # the default control period

# A hard stop: ramp to 4 m/s (0.8 m/s², within reach), hold, then "stop in 1 s", which
# needs about 30° of lean where the rider has 12°.
STOP_FROM_4 = Profile(((0.5, 0.0), (5.5, 4.0), (6.5, 4.0), (7.5, 0.0)))
STOP_END_S = 7.5
SETTLE_AFTER_S = 3.0  # the target: within 0.1 m/s of rest 3 s after the profile
REST_MPS = 0.1


def make_rider(params: RiderParams | None = None) -> Rider:
    return Rider(VehicleParams(), BoardConfig().turn, params)


def target_accel(rider: Rider, speed: Profile, t: float) -> float:
    """The target's slope over the rider's anticipation window, as the plant gives it."""
    h = 0.5 * rider.params.anticipation_s
    return (speed.at(t + h) - speed.at(t - h)) / (2.0 * h)


def ride_level(
    rider: Rider, speed: Profile, duration_s: float, drag_mps2: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, speeds and leans with an ideal balance loop: a = λ / lean_per_accel − drag."""
    n = round(duration_s / DT)
    t = np.arange(n) * DT
    v = np.zeros(n)
    lean = np.zeros(n)
    speed_mps = 0.0
    for k in range(n):
        rider.step(DT, speed_mps, speed.at(t[k]), target_accel(rider, speed, t[k]), 0.0, 0.0)
        speed_mps += (rider.lean_rad / rider.lean_per_accel - drag_mps2) * DT
        v[k], lean[k] = speed_mps, rider.lean_rad
    return t, v, lean


def test_a_stop_beyond_the_lean_limit_comes_to_rest_without_rolling_back():
    rider = make_rider()
    t, v, lean = ride_level(rider, STOP_FROM_4, STOP_END_S + 6.0)
    assert np.min(lean) < -math.radians(10.0)  # it braked about as hard as it can
    after = t >= STOP_END_S + SETTLE_AFTER_S
    assert np.max(np.abs(v[after])) < REST_MPS
    assert np.min(v) > -REST_MPS  # never rolls backward past rest


def test_the_plan_stays_within_the_lean_limits():
    rider = make_rider()
    p = rider.params
    plan_accel = []
    previous = 0.0
    jerks = []
    for k in range(round(10.0 / DT)):
        t = k * DT
        rider.step(DT, 0.0, STOP_FROM_4.at(t), 0.0, 0.0, 0.0)
        plan_accel.append(rider.plan_accel_mps2)
        jerks.append((rider.plan_accel_mps2 - previous) / DT)
        previous = rider.plan_accel_mps2
    a_max = p.plan_lean_fraction * p.max_lean_rad / rider.lean_per_accel
    assert max(abs(a) for a in plan_accel) == pytest.approx(a_max)
    assert max(abs(j) for j in jerks) <= (
        p.plan_lean_fraction * p.max_lean_rate_rad_s / rider.lean_per_accel * (1 + 1e-9)
    )


def test_a_reachable_profile_is_planned_as_it_is():
    """The ride's ramps (up to 0.67 m/s²) are within reach: the plan is the profile, up to
    the smoothing of its corners over the anticipation window (a few cm/s)."""
    speed = builtin("ride").speed
    rider = make_rider()
    errors = []
    for k in range(round(40.0 / DT)):  # the profile ends at rest at 34 s
        t = k * DT
        rider.step(DT, speed.at(t), speed.at(t), target_accel(rider, speed, t), 0.0, 0.0)
        errors.append(rider.plan_mps - speed.at(t))
    assert max(map(abs, errors)) < 0.03
    assert abs(errors[-1]) < 1e-3  # at rest at the end, on the profile


def test_the_integral_still_removes_a_steady_offset():
    """A drag the plan does not know of (a slope, the tyres) is the integral's job: without
    it the P term alone would leave drag · lean_per_accel / gain ≈ 0.5 m/s of error."""
    rider = make_rider()
    target = Profile(((0.0, 0.0), (4.0, 2.0)))
    t, v, _ = ride_level(rider, target, 80.0, drag_mps2=0.3)
    assert abs(v[-1] - 2.0) < 0.02


def test_held_at_the_lean_limit_the_integral_stops_growing():
    """Pinned (it cannot speed up), the rider leans to the limit; once the error would only
    push further into it, the integral holds. Released at the target, the lean it then asks
    is what the integral held, not a full wound-up limit."""
    p = RiderParams()
    rider = make_rider(p)
    for _ in range(round(30.0 / DT)):
        rider.step(DT, 0.0, 2.0, 0.0, 0.0, 0.0)  # wants 2 m/s, stays at 0
    assert rider.lean_rad == pytest.approx(p.max_lean_rad)
    held = p.speed_integral_rad_per_m * rider._speed_integral
    # It stopped where P and I together reached the limit (the plan's feed-forward is 0 by
    # then: the plan has reached 2 m/s).
    assert held == pytest.approx(p.max_lean_rad - p.speed_gain_rad_per_mps * 2.0, abs=1e-3)


def test_closed_loop_stop_from_4_mps_comes_to_rest_within_3_s():
    """The issue's case on the whole loop: boards, filters, delay, rigorous plant."""
    s = replace(builtin("push"), name="stop-from-4", pushes=(), speed=STOP_FROM_4, duration_s=11.0)
    traj = run_scenario(s)
    t, v = traj["t"], traj["v"]
    assert t[-1] > STOP_END_S + SETTLE_AFTER_S + 0.4, "the run ended early"
    assert np.max(v) > 3.9  # it did reach 4 m/s
    assert np.min(traj["lean"]) < -math.radians(10.0)  # and braked as hard as it could
    after = t >= STOP_END_S + SETTLE_AFTER_S
    assert np.max(np.abs(v[after])) < REST_MPS
