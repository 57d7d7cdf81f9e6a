"""The two baseline balance laws (firmware.lqr, firmware.pid): their gains against
independent computations, their hook into the master and the scenario, and the closed loop."""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from escooter.bench import master_config
from escooter.sim import run_scenario
from firmware.backstepping import AdaptiveBackstepping, loop_delay
from firmware.design_model import PendulumParams, g_of, pitch_coefficients
from firmware.lqr import (
    DelayedLQR,
    augment,
    dare_residual,
    design_lqr,
    discretise,
    linear_pitch,
)
from firmware.master import CONTROLLER_KINDS, MasterConfig, MasterController
from firmware.pid import CascadedPID, pid_gains_for, tilt_to_acceleration, torque_path_ratio
from plant import scenario as scenario_module
from plant.hardware import Plant
from plant.metrics import compute_metrics
from plant.params import SensorParams
from plant.scenario import ControllerSpec, ScenarioError, builtin, from_dict, with_overrides

NOMINAL = PendulumParams()


# --- LQR -----------------------------------------------------------------------------------


def test_linear_pitch_is_the_slope_of_eq_23() -> None:
    a, b = linear_pitch(NOMINAL)
    h = 1e-6
    k0 = pitch_coefficients(NOMINAL, 0.0, 0.0)
    slope = (pitch_coefficients(NOMINAL, h, 0.0).B1 - pitch_coefficients(NOMINAL, -h, 0.0).B1) / (
        2 * h
    )
    assert a == pytest.approx(slope / k0.A, rel=1e-8)
    assert b == pytest.approx(1.0 / g_of(NOMINAL, 0.0), rel=1e-12)
    assert math.sqrt(a) == pytest.approx(5.05, abs=0.01)  # the unstable pole


@pytest.mark.parametrize("rate_hz", [50.0, 200.0, 1000.0])
def test_discretisation_matches_the_matrix_exponential(rate_hz: float) -> None:
    a, b = linear_pitch(NOMINAL)
    dt = 1.0 / rate_hz
    phi, gamma = discretise(a, b, dt)
    M = np.zeros((3, 3))
    M[:2, :2] = [[0.0, 1.0], [a, 0.0]]
    M[1, 2] = b
    E = expm(M * dt)
    np.testing.assert_allclose(phi, E[:2, :2], rtol=1e-12)
    np.testing.assert_allclose(gamma, E[:2, 2:], rtol=1e-10)


def test_augmented_system_delays_the_torque_by_n_periods() -> None:
    a, b = linear_pitch(NOMINAL)
    phi, gamma = discretise(a, b, 0.005)
    F, G = augment(phi, gamma, 3)
    z = np.zeros(5)
    thetas = []
    for k in range(6):
        z = F @ z + G[:, 0] * (1.0 if k == 0 else 0.0)  # one torque impulse at k = 0
        thetas.append(z[0])
    # It reaches the body in the period that starts 3 periods later: x_4 is the first moved.
    assert thetas[:3] == [0.0, 0.0, 0.0]
    assert thetas[3] == pytest.approx(gamma[0, 0])


def test_lqr_gains_at_200_hz_with_one_period_of_delay() -> None:
    d = design_lqr(NOMINAL, 200.0, 1, 80.0)
    # The docstring's numbers (Bryson: 1°, 20 °/s, 160 N·m) — and the prototype's ballpark.
    np.testing.assert_allclose(d.K, [-7534.0, -514.0, 0.394], rtol=2e-3)


@pytest.mark.parametrize(
    ("rate_hz", "delay"), [(200.0, 0), (200.0, 1), (200.0, 3), (50.0, 1), (300.0, 2), (1000.0, 1)]
)
def test_lqr_gain_agrees_with_scipy_and_stabilises_the_augmented_model(
    rate_hz: float, delay: int
) -> None:
    d = design_lqr(NOMINAL, rate_hz, delay, 80.0)
    P = solve_discrete_are(d.F, d.G, d.Q, d.R)
    K = np.linalg.solve(d.R + d.G.T @ P @ d.G, d.G.T @ P @ d.F)[0]
    np.testing.assert_allclose(d.K, K, rtol=1e-6, atol=1e-9)
    assert dare_residual(d.F, d.G, d.Q, d.R, d.P) < 1e-9
    assert np.max(np.abs(d.closed_loop_poles())) < 1.0


def test_lqr_step_is_minus_k_on_the_state_and_the_torques_in_flight() -> None:
    lqr = DelayedLQR(NOMINAL, 200.0, 1, 80.0)
    K = lqr.K
    u0 = lqr.step(0.001, 0.01, False)
    assert u0 == pytest.approx(-(K[0] * 0.001 + K[1] * 0.01))
    u1 = lqr.step(0.002, -0.02, False)
    assert u1 == pytest.approx(-(K[0] * 0.002 + K[1] * -0.02 + K[2] * u0))
    # A torque beyond both wheels' limit is remembered as what the wheels can give.
    big = lqr.step(1.0, 0.0, False)
    assert big > 160.0
    after = lqr.step(0.0, 0.0, False)
    assert after == pytest.approx(-K[2] * 160.0)


# --- PID -----------------------------------------------------------------------------------


def test_pid_rule_gives_the_stated_numbers() -> None:
    g = pid_gains_for(NOMINAL, 200.0, 1)
    assert loop_delay(200.0, 1) == pytest.approx(0.009)
    assert (g.kp, g.kd, g.ki) == pytest.approx((6185.0, 334.0, 11453.0), rel=1e-3)
    assert g.kv == pytest.approx(0.131, rel=3e-3)
    assert g.speed_filter_s == pytest.approx(0.551, rel=3e-3)
    assert tilt_to_acceleration(NOMINAL) == pytest.approx(7.705, rel=1e-3)
    assert torque_path_ratio(NOMINAL) == pytest.approx(1.051, rel=1e-3)


def _angle_loop(g, a: float, b: float, t_d: float, w: float) -> complex:
    s = 1j * w
    return abs(b) * (g.kp + g.kd * s + g.ki / s) * np.exp(-s * t_d) / (s * s - a)


@pytest.mark.parametrize(("rate_hz", "delay"), [(200.0, 1), (100.0, 1), (500.0, 2)])
def test_pid_angle_loop_crosses_over_where_the_rule_says_with_40_degrees(
    rate_hz: float, delay: int
) -> None:
    a, b = linear_pitch(NOMINAL)
    g = pid_gains_for(NOMINAL, rate_hz, delay)
    t_d = loop_delay(rate_hz, delay)
    w_c = 0.5 / t_d
    # Without the integral the rule's |L(jω_c)| = 1 exactly; K_i/(jω) takes ~1 % off it.
    assert abs(_angle_loop(g, a, b, t_d, w_c)) == pytest.approx(0.99, abs=3e-3)
    ws = np.geomspace(w_c / 3, w_c * 3, 20001)
    mags = np.abs(_angle_loop(g, a, b, t_d, ws))
    w_x = ws[np.argmin(np.abs(mags - 1.0))]
    pm = math.degrees(np.angle(_angle_loop(g, a, b, t_d, w_x))) + 180.0
    assert 38.0 < pm < 44.0


def test_pid_step_speed_loop_leans_back_when_rolling_forward() -> None:
    g = pid_gains_for(NOMINAL, 200.0, 1)
    pid = CascadedPID(NOMINAL, g, 0.005)
    for _ in range(2000):  # 10 s at 0.5 m/s: the filtered speed has caught up
        pid.step(0.0, 0.0, False, 0.5)
    assert pid.theta_ref == pytest.approx(-0.5 * g.kv, rel=1e-3)  # −7.5° per m/s
    fast = CascadedPID(NOMINAL, g, 0.005)
    for _ in range(2000):
        fast.step(0.0, 0.0, False, 5.0)
    assert fast.theta_ref == pytest.approx(-g.max_tilt_ref_rad)
    # Tilted forward and falling forward: a positive torque (it pitches the body back).
    level = CascadedPID(NOMINAL, g, 0.005)
    assert level.step(0.01, 0.1, False, 0.0) == pytest.approx(
        g.kp * 0.01 + g.ki * 0.01 * 0.005 + g.kd * 0.1
    )


def test_pid_integral_is_frozen_while_saturated_and_clamped() -> None:
    g = pid_gains_for(NOMINAL, 200.0, 1)
    pid = CascadedPID(NOMINAL, g, 0.005)
    out = [pid.step(0.01, 0.0, True, 0.0) for _ in range(100)]
    assert out[0] == out[-1] == pytest.approx(g.kp * 0.01)
    out = [pid.step(0.01, 0.0, False, 0.0) for _ in range(20000)]
    assert out[-1] == pytest.approx(g.kp * 0.01 + g.integral_limit_nm)


# --- the hooks -----------------------------------------------------------------------------


def test_master_runs_the_kind_it_is_given() -> None:
    assert CONTROLLER_KINDS == ("paper", "robust", "lqr", "pid")
    assert scenario_module.CONTROLLER_KINDS is CONTROLLER_KINDS
    assert ControllerSpec().kind == "robust"
    laws = {k: type(MasterController(MasterConfig(controller=k)).balance) for k in CONTROLLER_KINDS}
    assert laws == {
        "paper": AdaptiveBackstepping,
        "robust": AdaptiveBackstepping,
        "lqr": DelayedLQR,
        "pid": CascadedPID,
    }
    lqr = MasterController(MasterConfig(controller="lqr", rate_hz=100.0, delay_periods=2))
    np.testing.assert_allclose(lqr.balance.K, design_lqr(NOMINAL, 100.0, 2, 80.0).K)
    # No adaptation: MASTER_ADAPT carries the nominal model, finite (the codec refuses NaN).
    for kind in ("lqr", "pid"):
        balance = MasterController(MasterConfig(controller=kind)).balance
        assert (balance.ghat, balance.tauhat) == (g_of(NOMINAL, 0.0), 0.0)


def test_toml_selects_the_baselines_and_rejects_unknown_kinds() -> None:
    for kind in ("lqr", "pid"):
        assert from_dict({"controller": {"kind": kind}}, "x").controller.kind == kind
    with pytest.raises(ScenarioError, match="controller.kind must be one of"):
        from_dict({"controller": {"kind": "mpc"}}, "x")


def test_noise_scale_multiplies_the_imu_noise_only() -> None:
    s = dataclasses.replace(builtin("balance"), noise_scale=3.0)
    sensors = Plant(s, 200.0).params.sensors
    base = SensorParams()
    assert sensors.gyro_noise_dps == pytest.approx(3.0 * base.gyro_noise_dps)
    assert sensors.accel_noise_g == pytest.approx(3.0 * base.accel_noise_g)
    assert (sensors.pot_noise_counts, sensors.gyro_bias_dps) == (
        base.pot_noise_counts,
        base.gyro_bias_dps,
    )
    assert from_dict({"noise_scale": 2.5}, "x").noise_scale == 2.5
    with pytest.raises(ScenarioError, match="noise_scale"):
        from_dict({"noise_scale": -1}, "x")


def test_tuned_delay_is_what_the_master_is_built_for() -> None:
    s = builtin("balance")
    told = dataclasses.replace(s, controller=ControllerSpec(delay_periods=4))
    fixed = dataclasses.replace(
        s, controller=ControllerSpec(delay_periods=4, tuned_delay_periods=1)
    )
    assert master_config(told).delay_periods == 4
    assert master_config(fixed).delay_periods == 1
    with pytest.raises(ScenarioError, match="tuned_delay_periods"):
        ControllerSpec(tuned_delay_periods=-1)


# --- the closed loop -----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["lqr", "pid"])
def test_baseline_balances_and_recovers_from_the_default_push(kind: str) -> None:
    balance = with_overrides(builtin("balance"), controller_kind=kind)
    assert balance.noise and balance.model == "rigorous"
    m = compute_metrics(run_scenario(balance), balance)
    assert not m["fell"]
    assert m["settled"]
    assert m["saturated_fraction"] <= 0.05
    push = with_overrides(builtin("push"), controller_kind=kind)
    m = compute_metrics(run_scenario(push), push)
    assert not m["fell"]
    assert m["settled"]
    assert m["ghat_final"] == pytest.approx(g_of(NOMINAL, 0.0), rel=1e-6)  # float32 on the bus


# --- the margins script's bisection ----------------------------------------------------------


def _margins_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "margins.py"
    spec = importlib.util.spec_from_file_location("margins", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("margins", module)  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_margin_bisection_brackets_the_threshold() -> None:
    margins = _margins_module()

    def below(limit: float):
        return lambda x: {
            "x": x,
            "ok": x <= limit,
            "why": None if x <= limit else "fell",
            "peak_speed_mps": 0.0,
        }

    delay = margins.Search("d", "d", "periods", 1, 16, integer=True)
    r = margins.bisect(delay, below(5))
    assert (r["pass"], r["fail"], r["why"]) == (5, 6, "fell")
    rate = margins.Search("r", "r", "Hz", 200.0, 50.0, abs_tol=5.0)  # smallest that passes
    r = margins.bisect(
        rate, lambda x: {"x": x, "ok": x >= 83.0, "why": "fell", "peak_speed_mps": 0}
    )
    assert r["pass"] >= 83.0 > r["fail"] and r["pass"] - r["fail"] <= 5.0
    push = margins.Search("p", "p", "N·s", 10.0, 1500.0, rel_tol=0.03, geometric=True)
    r = margins.bisect(push, below(321.0))
    assert r["pass"] <= 321.0 < r["fail"] <= 1.03 * r["pass"]
    r = margins.bisect(push, below(1e9))
    assert (r["pass"], r["fail"]) == (1500.0, None)  # the far end passed: "≥ 1500"
