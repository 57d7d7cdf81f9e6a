"""What the trajectory records of the master: δ_ref, ĝ and τ̂ as the controller had them
(through the bus, at the DBC's precision), each beside the plant's truth; and that truth,
g, τ, h of eq. (35) for the plant itself (plant.truth)."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

import numpy as np
import pytest

from escooter.bench import LockstepBench
from firmware.design_model import PendulumParams, g_of, h_of, tau_of
from firmware.master import MasterOutput
from firmware.runtime.lockstep.master import ADAPT_EVERY_TICKS, STATUS_EVERY_TICKS
from plant.dynamics import THETA_DOT, Inputs, make_model
from plant.params import VehicleParams
from plant.scenario import Profile, builtin
from plant.trajectory import COLUMNS
from plant.truth import balance_truth

YAW_REF_RESOLUTION = 1e-4  # MASTER_YAW.YAW_REF [rad]


def float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture(scope="module")
def turning_run():
    """A heavy, tall rider turning on the spot through more than half a turn (δ crosses
    ±180°, where the bus's yaw fields wrap), with every master period's output kept."""
    scenario = replace(
        builtin("balance"),
        duration_s=3.5,
        steer=Profile(((0.0, 0.0), (0.5, math.radians(90.0)))),
        vehicle=VehicleParams(rider_mass_kg=80.0, body_cog_height_m=1.0),
    )
    bench = LockstepBench(scenario)
    master = bench.boards.master
    said: dict[int, MasterOutput] = {}
    control = master._control

    def spy(tick: int, *statuses):  # type: ignore[no-untyped-def]
        frames = control(tick, *statuses)
        said[tick] = master.output
        return frames

    master._control = spy  # type: ignore[method-assign]
    traj = bench.run()
    return scenario, traj, said, bench.boards.plant.plant.hold_ticks


def _latest(tick: int, every: int) -> int:
    return tick - tick % every


def test_columns_carry_the_units_of_the_dbc() -> None:
    assert COLUMNS["ghat"] == COLUMNS["g_true"] == "kg*m^2"
    assert COLUMNS["tauhat"] == COLUMNS["tau_true"] == "rad/s^2"
    assert COLUMNS["hhat"] == COLUMNS["h_true"] == "N*m"


def test_each_row_holds_the_masters_estimates_at_float32(turning_run) -> None:
    """Row of tick k: what the master had sent up to its command of tick k − 1. MASTER_ADAPT
    goes before the command every 8th period, so it is that of the last such tick ≤ k − 1."""
    _, traj, said, hold = turning_run
    ghat, tauhat, hhat = traj["ghat"], traj["tauhat"], traj["hhat"]
    for i in range(len(traj)):
        j = _latest(hold + i - 1, ADAPT_EVERY_TICKS)
        out = said[j]
        assert ghat[i] == float32(out.ghat), i
        assert tauhat[i] == float32(out.tauhat), i
        assert hhat[i] == ghat[i] * tauhat[i]
    # At 0.01 resolution τ̂ would read 0 and ĝ move in steps of 0.01.
    assert np.any((np.abs(tauhat) > 0.0) & (np.abs(tauhat) < 0.005))
    assert np.any(np.abs(ghat * 100.0 - np.round(ghat * 100.0)) > 1e-3)


def test_delta_ref_is_the_reference_the_yaw_pd_tracked(turning_run) -> None:
    """MASTER_YAW goes after the command: the row of tick k has the one of the last status
    tick ≤ k − 2. Unwrapped across ±180° by the record."""
    _, traj, said, hold = turning_run
    delta_ref = traj["delta_ref"]
    for i in range(len(traj)):
        j = _latest(hold + i - 2, STATUS_EVERY_TICKS)
        assert delta_ref[i] == pytest.approx(said[j].delta_ref, abs=YAW_REF_RESOLUTION), i
    assert np.degrees(np.max(np.abs(traj["delta"]))) > 190.0  # the turn crossed the wrap
    assert np.max(np.abs(np.diff(delta_ref))) < 0.05  # no 2π jumps
    assert np.max(np.abs(traj["delta_est"] - traj["delta"])) < 0.05


def test_truth_is_the_plant_in_the_rows_state(turning_run) -> None:
    scenario, traj, _, _ = turning_run
    model = make_model(scenario.model, scenario.vehicle)
    names = ("x", "theta", "delta", "v", "theta_dot", "delta_dot")
    for i in range(0, len(traj), 37):
        state = [traj[name][i] for name in names]
        truth = balance_truth(model, state, lean_rad=traj["lean"][i])  # no push here
        assert (traj["g_true"][i], traj["tau_true"][i], traj["h_true"][i]) == truth
    # Not the design the firmware starts from: the rider is heavier and taller.
    assert np.all(traj["g_true"] < g_of(PendulumParams(), 0.0) - 1.5)
    assert traj["ghat"][0] == float32(g_of(PendulumParams(), 0.0))


# --- plant.truth ----------------------------------------------------------------------------

VEHICLE = VehicleParams(rider_mass_kg=80.0, body_cog_height_m=1.0)
STATES = [
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (1.0, math.radians(4.0), 0.3, 1.5, -0.4, 0.2),
    (-2.0, math.radians(-11.0), -2.0, -0.8, 1.1, -0.6),
]


@pytest.mark.parametrize("state", STATES)
def test_paper_model_truth_is_eqs_35_and_51_with_the_true_vehicle(state) -> None:
    model = make_model("paper", VEHICLE.without_friction())
    g, tau, h = balance_truth(model, state)
    _, theta, _, _, theta_dot, _ = state
    assert g == pytest.approx(g_of(VEHICLE.pendulum, theta), rel=1e-12)
    assert tau == pytest.approx(tau_of(VEHICLE.pendulum, theta, theta_dot), rel=1e-9, abs=1e-12)
    assert h == pytest.approx(h_of(VEHICLE.pendulum, theta, theta_dot), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("model_name", ["paper", "rigorous"])
@pytest.mark.parametrize("state", STATES)
def test_truth_is_eq_35_of_the_plant_with_push_lean_and_friction(model_name, state) -> None:
    """θ̈ = (C_θ − h) / g for any wheel torque, with everything else in h."""
    model = make_model(model_name, VEHICLE)
    outside = {"push_force_n": 150.0, "push_height_m": 1.4, "lean_rad": 0.05}
    g, tau, h = balance_truth(model, state, **outside)
    for c_theta in (-60.0, 7.5, 110.0):
        inputs = Inputs(0.5 * c_theta, 0.5 * c_theta, **outside)
        theta_ddot = model.rates(list(state), inputs)[THETA_DOT]
        assert theta_ddot == pytest.approx((c_theta - h) / g, rel=1e-9, abs=1e-9)
    assert h == pytest.approx(g * tau)


def test_rigorous_g_is_not_the_papers() -> None:
    """The rigorous plant counts the wheels' spin inertia: its torque-to-tilt gain, and g,
    differ from the paper's model of the same vehicle by some 20 %."""
    rigorous = balance_truth(make_model("rigorous", VEHICLE.without_friction()), STATES[0])
    ratio = rigorous.g / g_of(VEHICLE.pendulum, 0.0)
    assert 1.1 < ratio < 1.4
