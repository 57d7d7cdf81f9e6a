"""Metrics on synthetic trajectories whose answers are known by construction."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable

import numpy as np
import pytest

from plant.metrics import (
    FALL_TILT_DEG,
    RMS_TILT_SKIP_S,
    SETTLE_BAND_DEG,
    SETTLE_HOLD_S,
    compute_metrics,
)
from plant.scenario import Scenario, builtin, with_overrides
from plant.trajectory import COLUMNS, Trajectory

RATE_HZ = 200.0
DT = 1.0 / RATE_HZ


def make_traj(
    duration_s: float,
    theta_deg: Callable[[np.ndarray], np.ndarray],
    limit_nm: float = 80.0,
    **columns: Callable[[np.ndarray], np.ndarray],
) -> Trajectory:
    """Rows at t = 0, dt, ..., duration (the column functions take the time array)."""
    t = np.arange(0.0, duration_s + DT / 2, DT)
    data = {name: np.zeros_like(t) for name in COLUMNS}
    data["t"] = t
    data["theta"] = np.radians(theta_deg(t))
    for name, f in columns.items():
        data[name] = np.broadcast_to(f(t), t.shape).astype(float)
    traj = Trajectory(torque_limit_nm=limit_nm)
    for i in range(len(t)):
        traj.append(**{name: data[name][i] for name in COLUMNS})
    return traj


def push_scenario(duration_s: float = 5.0) -> Scenario:
    return with_overrides(builtin("push"), duration_s=duration_s)


def still_scenario(duration_s: float = 5.0) -> Scenario:
    return with_overrides(builtin("balance"), duration_s=duration_s)


def assert_plain_json(m: dict) -> None:
    json.dumps(m, allow_nan=False)  # no NaN, no numpy scalars
    for key, value in m.items():
        assert value is None or type(value) in (bool, int, float, str), (key, type(value))


def test_exponential_decay_after_the_push_settles_when_it_enters_the_band() -> None:
    s = push_scenario()
    t_push = s.pushes[-1].at_s
    amp, tau = 4.0, 0.25

    def theta(t: np.ndarray) -> np.ndarray:
        return np.where(t < t_push, 0.0, amp * np.exp(-(t - t_push) / tau))

    m = compute_metrics(make_traj(s.duration_s, theta), s)
    expected = tau * math.log(amp / SETTLE_BAND_DEG)  # amp e^(-T/τ) = band
    assert m["settled"] is True and m["fell"] is False
    assert m["settle_time_s"] == pytest.approx(expected, abs=DT)
    assert m["max_tilt_deg"] == pytest.approx(amp)
    assert_plain_json(m)


def test_decaying_oscillation_settles_after_its_last_excursion() -> None:
    s = push_scenario()
    t_push = s.pushes[-1].at_s
    sway_s, freq = 0.7, 3.0  # a 0.7 s sway, as in Figure 10, then a small residual

    def theta(t: np.ndarray) -> np.ndarray:
        sway = 5.0 * np.exp(-(t - t_push)) * np.sin(2 * np.pi * freq * (t - t_push) + 0.5)
        residual = 0.3 * np.sin(2 * np.pi * 0.5 * t)
        during = (t >= t_push) & (t < t_push + sway_s)
        return np.where(during, sway, residual)

    m = compute_metrics(make_traj(s.duration_s, theta), s)
    assert m["settled"] is True
    assert m["settle_time_s"] == pytest.approx(sway_s, abs=1.5 * DT)


def test_the_last_push_counts() -> None:
    base = push_scenario(6.0)
    first = base.pushes[0]
    second = type(first)(at_s=4.0, force_n=-200.0, duration_s=0.1, height_m=1.0)
    s = Scenario(**{**base.__dict__, "pushes": (first, second)})

    def theta(t: np.ndarray) -> np.ndarray:
        return np.where((t >= 2.0) & (t < 2.5), 3.0, 0.0) + np.where(
            (t >= 4.0) & (t < 4.3), -3.0, 0.0
        )

    m = compute_metrics(make_traj(s.duration_s, theta), s)
    assert m["settle_time_s"] == pytest.approx(0.3, abs=1.5 * DT)


def test_a_fall() -> None:
    s = push_scenario()
    m = compute_metrics(make_traj(s.duration_s, lambda t: np.where(t < 2, 0.0, 30.0 * (t - 2))), s)
    assert m["fell"] is True
    assert m["max_tilt_deg"] > FALL_TILT_DEG
    assert m["settled"] is False and m["settle_time_s"] is None
    assert_plain_json(m)


def test_a_run_cut_short_upright_ended_early_but_did_not_fall() -> None:
    """A node stopped by a signal at t = 3 s, the body at 0.39 deg: not a fall."""
    s = push_scenario(5.0)
    m = compute_metrics(make_traj(3.0, lambda t: 0.39 + 0.0 * t), s)
    assert m["ended_early"] is True and m["fell"] is False
    assert m["duration_s"] == pytest.approx(3.0 + DT)  # its last period ends at 3 s + dt
    assert m["requested_duration_s"] == 5.0


def test_a_record_that_stops_one_period_short_of_the_limit_fell() -> None:
    """The plant stops when the tilt passes 45 deg, so its record ends below: 44.6 deg and
    falling at 3 rad/s is past the limit one period later."""
    s = push_scenario(5.0)
    rate_dps = math.degrees(3.0)

    def theta(t: np.ndarray) -> np.ndarray:
        return np.maximum(0.0, 44.6 - rate_dps * (t[-1] - t))  # upright until the fall

    traj = make_traj(2.5, theta, theta_dot=lambda t: np.full_like(t, 3.0))
    m = compute_metrics(traj, s)
    assert m["ended_early"] is True and m["fell"] is True
    assert m["max_tilt_deg"] < FALL_TILT_DEG
    assert m["settled"] is False
    # The same record at the scenario's end, at rest: upright to the last row, no fall.
    still = make_traj(2.5, lambda t: 30.0 + 0.0 * t)
    assert compute_metrics(still, s)["fell"] is False


def test_the_closed_loop_fall_and_cut_short_runs_are_told_apart() -> None:
    """The real plant and boards: a 6 kN shove at shoulder height fells the rider (the
    record ends below 45 deg); the same run stopped at 0.5 s, before the push, did not."""
    from escooter.bench import LockstepBench
    from plant.scenario import Push

    s = dataclasses.replace(
        push_scenario(3.0), pushes=(Push(at_s=1.0, force_n=6000.0, duration_s=0.2, height_m=1.5),)
    )
    bench = LockstepBench(s)
    m = compute_metrics(bench.run(), s)
    assert bench.boards.plant.plant.fell
    assert m["fell"] is True and m["ended_early"] is True
    assert m["max_tilt_deg"] < FALL_TILT_DEG  # the crossing itself is never recorded
    bench = LockstepBench(s)
    bench.advance_to(round(0.5 * RATE_HZ) + bench.boards.plant.plant.hold_ticks)
    bench.stop()
    m = compute_metrics(bench.boards.plant.trajectory, s)
    assert m["ended_early"] is True and m["fell"] is False


def test_full_length_run_did_not_end_early_whether_it_stamps_t_or_t_minus_dt() -> None:
    s = still_scenario(5.0)
    for end in (5.0, 5.0 - DT):
        m = compute_metrics(make_traj(end, lambda t: 0.0 * t), s)
        assert m["ended_early"] is False and m["fell"] is False


def test_non_finite_tilt_is_a_fall_and_never_nan_in_the_output() -> None:
    s = push_scenario()

    def theta(t: np.ndarray) -> np.ndarray:
        return np.where(t > 3.0, np.nan, 0.0)

    m = compute_metrics(make_traj(s.duration_s, theta, ghat=lambda t: np.full_like(t, np.nan)), s)
    assert m["fell"] is True
    assert m["max_tilt_deg"] is None and m["ghat_final"] is None
    assert_plain_json(m)


def test_limit_cycle_never_settles() -> None:
    s = push_scenario()
    m = compute_metrics(make_traj(s.duration_s, lambda t: 1.0 * np.sin(2 * np.pi * 4 * t)), s)
    assert m["fell"] is False
    assert m["settled"] is False and m["settle_time_s"] is None
    assert m["rms_tilt_deg"] == pytest.approx(1.0 / math.sqrt(2), rel=0.02)


def test_entering_the_band_at_the_very_end_is_not_yet_settled() -> None:
    s = push_scenario()
    late = s.duration_s - SETTLE_HOLD_S / 2
    m = compute_metrics(make_traj(s.duration_s, lambda t: np.where(t < late, 2.0, 0.0)), s)
    assert m["settled"] is False and m["settle_time_s"] is None


def test_no_push_settled_means_the_tilt_ends_in_the_band() -> None:
    s = still_scenario()
    ok = compute_metrics(make_traj(s.duration_s, lambda t: 3.0 * np.exp(-t / 0.2)), s)
    assert ok["settled"] is True and ok["settle_time_s"] is None
    assert ok["initial_settle_time_s"] == pytest.approx(0.2 * math.log(3.0 / 0.5), abs=DT)
    off = compute_metrics(make_traj(s.duration_s, lambda t: 0.0 * t + 2.0), s)
    assert off["settled"] is False and off["settle_time_s"] is None


def test_rms_tilt_skips_the_first_seconds() -> None:
    s = still_scenario()
    m = compute_metrics(
        make_traj(s.duration_s, lambda t: np.where(t < RMS_TILT_SKIP_S, 20, 1.5)), s
    )
    assert m["rms_tilt_deg"] == pytest.approx(1.5)
    short = compute_metrics(make_traj(1.0, lambda t: 0.0 * t), still_scenario(1.0))
    assert short["rms_tilt_deg"] is None  # nothing after the first 2 s


def test_torque_saturation_tracking_and_adaptation() -> None:
    s = still_scenario()
    speed_err, yaw_err_dps = 0.1, 2.0
    traj = make_traj(
        s.duration_s,
        lambda t: 0.0 * t,
        C_L=lambda t: 50.0 * np.sin(t),
        C_R=lambda t: np.where(np.abs(t - 2.5) < 1e-9, -79.0, 10.0),
        saturated=lambda t: (t < 1.0).astype(float),
        v=lambda t: 1.0 + speed_err,
        speed_ref=lambda t: np.ones_like(t),
        delta_dot=lambda t: np.radians(yaw_err_dps) * np.sign(np.sin(7 * t) + 1e-12),
        ghat=lambda t: -10.0 - t,
        tauhat=lambda t: 0.5 * t,
        hhat=lambda t: (-10.0 - t) * 0.5 * t,
    )
    m = compute_metrics(traj, s)
    t = traj["t"]
    assert m["peak_wheel_torque_nm"] == pytest.approx(79.0)
    assert m["torque_limit_nm"] == 80.0
    assert m["saturated_fraction"] == pytest.approx(np.mean(t < 1.0))
    assert m["speed_rms_error_mps"] == pytest.approx(speed_err)
    assert m["yaw_rate_rms_error_dps"] == pytest.approx(yaw_err_dps)
    end = t[-1]
    assert m["ghat_final"] == pytest.approx(-10.0 - end)
    assert m["tauhat_final"] == pytest.approx(0.5 * end)
    assert m["hhat_final"] == pytest.approx((-10.0 - end) * 0.5 * end)
    assert (m["scenario"], m["model"], m["controller"], m["seed"]) == (
        s.name,
        s.model,
        s.controller.kind,
        s.seed,
    )
    assert_plain_json(m)


def test_empty_trajectory() -> None:
    m = compute_metrics(Trajectory(torque_limit_nm=80.0), push_scenario())
    assert m["ended_early"] is True and m["rows"] == 0 and m["duration_s"] is None
    assert m["fell"] is False  # nothing ran: nothing fell
    assert_plain_json(m)


def test_adaptation_is_judged_against_the_true_g() -> None:
    """ĝ from −6.3 towards a true g of −11.1: the error ratio says how much of the way it
    went; the truth's finals stand beside the estimates'."""
    s = still_scenario(duration_s=10.0)
    traj = make_traj(
        s.duration_s,
        lambda t: np.zeros_like(t),
        ghat=lambda t: -6.3 - 0.48 * t,  # ends at −11.1 + 0.0: all the way
        g_true=lambda t: np.full_like(t, -11.1),
        tau_true=lambda t: -0.44 + 0.0 * t,
        h_true=lambda t: np.full_like(t, 4.884),
    )
    m = compute_metrics(traj, s)
    assert m["ghat_initial"] == pytest.approx(-6.3)
    assert m["g_true_final"] == pytest.approx(-11.1)
    assert m["ghat_error_ratio"] == pytest.approx(0.0, abs=1e-9)
    assert m["tau_true_final"] == pytest.approx(-0.44) and m["h_true_final"] == 4.884
    half = make_traj(
        s.duration_s,
        lambda t: np.zeros_like(t),
        ghat=lambda t: -6.3 - 0.24 * t,  # half the way
        g_true=lambda t: np.full_like(t, -11.1),
    )
    assert compute_metrics(half, s)["ghat_error_ratio"] == pytest.approx(0.5)
    away = make_traj(
        s.duration_s,
        lambda t: np.zeros_like(t),
        ghat=lambda t: -6.3 + 0.1 * t,  # the wrong way: further from g than it began
        g_true=lambda t: np.full_like(t, -11.1),
    )
    assert compute_metrics(away, s)["ghat_error_ratio"] == pytest.approx(5.8 / 4.8)
    # ĝ started at the truth: nothing to learn, no ratio.
    right = make_traj(
        s.duration_s,
        lambda t: np.zeros_like(t),
        ghat=lambda t: np.full_like(t, -6.3),
        g_true=lambda t: np.full_like(t, -6.3),
    )
    assert compute_metrics(right, s)["ghat_error_ratio"] is None
    assert_plain_json(compute_metrics(right, s))


def test_the_plants_own_verdict_decides_where_it_is_given() -> None:
    """The plant knows whether it fell (a body thrown over within one period from rest
    leaves no trace in the record); the multi-process plant passes that on."""
    s = push_scenario(5.0)
    at_rest = make_traj(0.5, lambda t: 0.0 * t)
    assert compute_metrics(at_rest, s)["fell"] is False
    m = compute_metrics(at_rest, s, plant_fell=True)
    assert m["fell"] is True and m["ended_early"] is True and m["settled"] is False
    assert compute_metrics(at_rest, s, plant_fell=False)["fell"] is False
