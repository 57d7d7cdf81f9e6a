"""The controllers of Section 3 against the theory they were derived from.

The backstepping tests integrate the paper's own model (23), A θ̈ = B1 + C1 C_θ, with a small
RK4 whose derivative contains the control law (continuous time, as the proofs assume), and
check the Lyapunov identities along the run: V̇2 = −k1 e1² − k2 e2² (49) for Case 1 and
V̇3 = −k1 e1² − k2 e2² (60) for the adaptive law where its assumptions hold. Each identity test
has a twin that feeds a wrong law and must see the identity fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from firmware.backstepping import (
    DEAD_ZONE_SIGMAS,
    PAPER_GAINS,
    PHASE_BUDGET_RAD,
    VARIANTS,
    AdaptiveBackstepping,
    BacksteppingGains,
    RobustOptions,
    adaptation_rates,
    e2_noise_dead_zone,
    epsilon,
    g_bounds_for_riders,
    gains_for_rate,
    loop_delay,
    phase_margin,
)
from firmware.design_model import PendulumParams, g_of, pitch_coefficients, tau_of, yaw_gain_C3
from firmware.master import CONTROLLER_KINDS, MasterConfig, MasterController
from firmware.mixer import decouple
from firmware.pitch_filter import PitchFilter
from firmware.yaw_pd import YawPD, YawPDParams

DESIGN = PendulumParams()  # the nominal 70 kg rider, L = 0.85 m
# (σ_θ̂, σ_θ̇̂) of the default pitch filter with the default IMU: what sets the dead-zone.
ESTIMATE_NOISE = PitchFilter().estimate_noise()
THETA0 = math.radians(5.0)
H = 1e-4  # RK4 step of the continuous-time runs [s]

# Tolerances of the identity checks, relative to the peak of |V̇|. The central difference
# of V sampled at H has a truncation error ~ (λH)²/6 with λ ≈ k1 + k2 ≤ 145 /s, i.e. ~4e-5.
IDENTITY_RTOL = 1e-3
# A wrong law must miss the identity by at least this many times the tolerance.
DISCRIMINATION = 10.0


def rk4(f, x: np.ndarray, h: float, n: int) -> np.ndarray:
    """n steps of classic RK4; returns the (n + 1) × dim trajectory."""
    out = np.empty((n + 1, x.size))
    out[0] = x
    for i in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[i + 1] = x
    return out


def errors(gains, theta: float, theta_dot: float, z1: float) -> tuple[float, float]:
    """e1 (36) and e2 (40) with θ_ref = 0."""
    e1 = -theta
    return e1, gains.k1 * e1 + gains.c1 * z1 - theta_dot


def theta_ddot(p: PendulumParams, theta: float, theta_dot: float, C: float) -> float:
    """The paper's model (23), corrected: A θ̈ = B1 + C1 C_θ."""
    k = pitch_coefficients(p, theta, theta_dot)
    return (k.B1 + k.C1 * C) / k.A


def central_derivative(v: np.ndarray, h: float) -> np.ndarray:
    return (v[2:] - v[:-2]) / (2.0 * h)


def identity_miss(numeric: np.ndarray, predicted: np.ndarray) -> float:
    """max |numeric − predicted| relative to the peak of |predicted|."""
    return float(np.max(np.abs(numeric - predicted)) / np.max(np.abs(predicted)))


# ---------------------------------------------------------------------------------------
# Case 1: g, h known, eq. (50)
# ---------------------------------------------------------------------------------------


def epsilon_k2_sign_flipped(gains, e1, e2, z1):
    return (1 + gains.c1 - gains.k1**2) * e1 - gains.k1 * gains.c1 * z1 + (gains.k1 - gains.k2) * e2


def epsilon_printed_43(gains, e1, e2, z1):
    """ε as the printed (43) gives it: α̇ = k1 ė1 + c1 ė1 (instead of + c1 e1)."""
    k1, k2, c1 = gains.k1, gains.k2, gains.c1
    return (1 - k1**2 - k1 * c1) * e1 - (k1 + c1) * c1 * z1 + (k1 + c1 + k2) * e2


def run_case1(gains, eps_law, duration: float = 0.6):
    """Case 1 law C_θ = g(ε + τ) (50, 51) on the design model; returns t, V2, predicted V̇2."""

    def f(x):
        theta, theta_dot, z1 = x
        e1, e2 = errors(gains, theta, theta_dot, z1)
        eps = eps_law(gains, e1, e2, z1)
        C = g_of(DESIGN, theta) * (eps + tau_of(DESIGN, theta, theta_dot))
        return np.array([theta_dot, theta_ddot(DESIGN, theta, theta_dot, C), e1])

    traj = rk4(f, np.array([THETA0, 0.0, 0.0]), H, round(duration / H))
    e1, e2 = errors(gains, traj[:, 0], traj[:, 1], traj[:, 2])
    V2 = 0.5 * gains.c1 * traj[:, 2] ** 2 + 0.5 * e1**2 + 0.5 * e2**2  # (38), (45)
    V2_dot = -gains.k1 * e1**2 - gains.k2 * e2**2  # (49)
    return traj, V2, V2_dot


STRONG_INTEGRAL = BacksteppingGains(k1=40.0, k2=15.0, c1=5.0, k4=0.001, k5=-0.95)
CASE1_GAINS = [PAPER_GAINS, gains_for_rate(200.0, 1), STRONG_INTEGRAL]


@pytest.mark.parametrize("gains", CASE1_GAINS, ids=["paper", "200Hz", "c1=5"])
def test_case1_lyapunov_V2_decreases_as_eq49_says(gains):
    traj, V2, V2_dot = run_case1(gains, epsilon)
    # Strictly decreasing while there is anything left to decrease (floor: 1e-12 of V2(0)).
    live = V2[:-1] > 1e-12 * V2[0]
    assert np.all(np.diff(V2)[live] < 0.0)
    assert identity_miss(central_derivative(V2, H), V2_dot[1:-1]) < IDENTITY_RTOL
    # And integrated: V2(T) − V2(0) = ∫ V̇2 (trapezoid, error ~H²).
    integral = np.sum(0.5 * (V2_dot[1:] + V2_dot[:-1])) * H
    assert V2[-1] - V2[0] == pytest.approx(integral, rel=1e-4)
    # In 0.6 s V2 has fallen by four decades (even at c1 = 5, whose integral pole near
    # −c1 k2 / (1 + k1 k2) ≈ −0.12 /s leaves θ a slow tail).
    assert V2[-1] < 1e-4 * V2[0]


def test_case1_identity_rejects_a_flipped_k2():
    gains = gains_for_rate(200.0, 1)
    traj, V2, V2_dot = run_case1(gains, epsilon_k2_sign_flipped, duration=0.2)
    assert np.any(np.diff(V2) > 0.0)  # ė2 = −e1 + k2 e2: V2 grows
    assert identity_miss(central_derivative(V2, H), V2_dot[1:-1]) > DISCRIMINATION * IDENTITY_RTOL


def test_case1_identity_rejects_the_printed_typo_in_43():
    # With the paper's c1 = 0.001 the typo changes ε by ~1e-5: only a real integral gain
    # shows it, which is why the correct law is also checked at c1 = 5 above.
    traj, V2, V2_dot = run_case1(STRONG_INTEGRAL, epsilon_printed_43)
    assert identity_miss(central_derivative(V2, H), V2_dot[1:-1]) > DISCRIMINATION * IDENTITY_RTOL


# ---------------------------------------------------------------------------------------
# Case 2: the adaptive law (52) + (61)
# ---------------------------------------------------------------------------------------

HEAVY = PendulumParams(M_B=140.0, L=1.0)  # 120 kg rider, tall: g = −10.8 vs ĝ0 = −6.3
LIGHT = PendulumParams(M_B=60.0, L=0.7)  # 40 kg rider


@dataclass
class AdaptiveRun:
    traj: np.ndarray  # columns θ, θ̇, z1, ĝ, τ̂
    e1: np.ndarray
    e2: np.ndarray


def run_adaptive_continuous(true: PendulumParams, gains, plant: str, duration: float):
    """(52) + (61) in continuous time. plant "frozen": g ẋ2 = C − h with g, h constants (the
    setting of the proof of (60)); "design": the full model (23) with its g(x1), h(x1, x2)."""
    g_true = g_of(true, 0.0)
    tau_true = tau_of(true, THETA0, 0.0)

    def f(x):
        theta, theta_dot, z1, ghat, tauhat = x
        e1, e2 = errors(gains, theta, theta_dot, z1)
        eps = epsilon(gains, e1, e2, z1)
        C = ghat * (eps + tauhat)  # (52)
        tau_dot, g_dot = adaptation_rates(gains, e2, eps, tauhat)  # (61)
        if plant == "frozen":
            acc = (C - g_true * tau_true) / g_true
        else:
            acc = theta_ddot(true, theta, theta_dot, C)
        return np.array([theta_dot, acc, e1, g_dot, tau_dot])

    x0 = np.array([THETA0, 0.0, 0.0, g_of(DESIGN, 0.0), tau_of(DESIGN, 0.0, 0.0)])
    traj = rk4(f, x0, H, round(duration / H))
    e1, e2 = errors(gains, traj[:, 0], traj[:, 1], traj[:, 2])
    return AdaptiveRun(traj, e1, e2), g_true, tau_true


def V3_of(run: AdaptiveRun, gains, g: np.ndarray | float, tau: np.ndarray | float):
    """V3 = V2 + g̃²/(2 k3) + τ̃²/(2 k4), g̃ = g − ĝ, τ̃ = τ − τ̂, k3 = k5 g > 0 (57)."""
    k3 = gains.k5 * g
    V2 = 0.5 * gains.c1 * run.traj[:, 2] ** 2 + 0.5 * run.e1**2 + 0.5 * run.e2**2
    return V2 + (g - run.traj[:, 3]) ** 2 / (2 * k3) + (tau - run.traj[:, 4]) ** 2 / (2 * gains.k4)


def test_adaptive_V3_is_non_increasing_where_the_proof_holds():
    run, g_true, tau_true = run_adaptive_continuous(HEAVY, PAPER_GAINS, "frozen", 0.6)
    V3 = V3_of(run, PAPER_GAINS, g_true, tau_true)
    # V3 ≈ 2.4e3 is dominated by τ̃²/(2 k4); allow rounding at 1e-12 of it per step.
    assert np.all(np.diff(V3) <= 1e-12 * V3[0])
    V3_dot = -PAPER_GAINS.k1 * run.e1**2 - PAPER_GAINS.k2 * run.e2**2  # (60)
    assert identity_miss(central_derivative(V3, H), V3_dot[1:-1]) < IDENTITY_RTOL
    # The errors fall (V2 by > 3 decades in 0.6 s) although τ̃ is barely learnt (k4 = 0.001):
    # the constant τ is rejected by the high-gain ε and the integral, not by τ̂.
    V2 = 0.5 * PAPER_GAINS.c1 * run.traj[:, 2] ** 2 + 0.5 * run.e1**2 + 0.5 * run.e2**2
    assert V2[-1] < 1e-3 * V2[0]


def test_adaptive_V3_identity_rejects_a_wrong_sign_of_k5():
    wrong = SimpleNamespace(**{**PAPER_GAINS.__dict__, "k5": -PAPER_GAINS.k5})
    # It runs away within ~13 ms (ĝ turns positive: the loop's sign flips), so look at 5 ms.
    run, g_true, tau_true = run_adaptive_continuous(HEAVY, wrong, "frozen", 0.005)
    assert np.all(np.isfinite(run.traj))
    # V3 with the correct k3 = |k5| |g| > 0, as the proof would have it.
    V3 = V3_of(run, PAPER_GAINS, g_true, tau_true)
    V3_dot = -wrong.k1 * run.e1**2 - wrong.k2 * run.e2**2
    assert identity_miss(central_derivative(V3, H), V3_dot[1:-1]) > DISCRIMINATION * IDENTITY_RTOL


def test_robust_V3_falls_outside_the_dead_zone_where_the_proof_holds():
    """The robust remedies keep (60) where its assumptions hold (g, τ constant): projection
    only removes the part of a step that would leave [g_min, g_max] ∋ g, so V3 still falls
    while |e2| is outside the dead-zone (inside it (61) is off and V3 may rise). The class
    runs at H with a zero-order hold on the frozen plant."""
    g_true = g_of(HEAVY, 0.0)
    tau_true = tau_of(HEAVY, THETA0, 0.0)
    # A lower bound just past g, so that the projection is what holds ĝ in this run.
    opts = RobustOptions(g_bounds=(1.02 * g_true, -2.6), e2_dead_zone=0.04, sigma=0.0)
    gains = PAPER_GAINS
    ctrl = AdaptiveBackstepping(DESIGN, gains, H, "robust", opts)
    k3 = gains.k5 * g_true
    x = np.array([THETA0, 0.0])
    V3, outside, ghats = [], [], []
    for _ in range(round(0.6 / H)):
        C = ctrl.step(x[0], x[1], saturated_last=False)
        e1, e2 = errors(gains, x[0], x[1], ctrl.z1)
        V3.append(
            0.5 * gains.c1 * ctrl.z1**2
            + 0.5 * e1**2
            + 0.5 * e2**2
            + (g_true - ctrl.ghat) ** 2 / (2 * k3)
            + (tau_true - ctrl.tauhat) ** 2 / (2 * gains.k4)
        )
        outside.append(abs(ctrl.e2) > opts.e2_dead_zone)
        ghats.append(ctrl.ghat)
        x = rk4(lambda s, C=C: np.array([s[1], (C - g_true * tau_true) / g_true]), x, H, 1)[-1]
    V3, outside = np.array(V3), np.array(outside)
    steps = np.diff(V3)
    # The constant τ is not learnt (k4 = 0.001), so e2 keeps the offset −k1 θ_ss ≈ −0.07
    # outside the dead-zone and (61) drives ĝ on until the projection holds it.
    assert outside.mean() > 0.9
    assert min(ghats) == pytest.approx(opts.g_bounds[0])
    # Outside: non-increasing up to the Euler step's O(H²) (relative 1e-9 of V3(0)),
    # projection included.
    assert np.all(steps[outside[1:]] <= 1e-9 * V3[0])
    assert V3[-1] < V3[0]


@pytest.mark.parametrize("true", [HEAVY, LIGHT, DESIGN], ids=["heavy", "light", "nominal"])
def test_adaptive_on_the_design_model_stabilises_and_V3_obeys_its_exact_identity(true):
    """On the full model g and τ move with the state, which the proof of (60) ignores:
    V̇3 = −k1 e1² − k2 e2² + g̃ ġ/k3 + τ̃ τ̇/k4 exactly, so V3 need not fall monotonically.
    Checked: that identity, θ → 0, ĝ finite and negative."""
    gains = PAPER_GAINS
    run, _, _ = run_adaptive_continuous(true, gains, "design", 1.0)
    theta, theta_dot = run.traj[:, 0], run.traj[:, 1]
    g_t = np.array([g_of(true, th) for th in theta])
    tau_t = np.array([tau_of(true, th, thd) for th, thd in zip(theta, theta_dot, strict=True)])
    V3 = V3_of(run, gains, g_t, tau_t)
    ghat, tauhat = run.traj[:, 3], run.traj[:, 4]
    g_dot, tau_dot = central_derivative(g_t, H), central_derivative(tau_t, H)
    k3 = gains.k5 * g_t[1:-1]
    dissipation = -gains.k1 * run.e1[1:-1] ** 2 - gains.k2 * run.e2[1:-1] ** 2  # (60)
    tau_term = (tau_t[1:-1] - tauhat[1:-1]) * tau_dot / gains.k4
    predicted = dissipation + (g_t[1:-1] - ghat[1:-1]) * g_dot / k3 + tau_term
    assert identity_miss(central_derivative(V3, H), predicted) < IDENTITY_RTOL
    # The theory gap: τ ≈ −25.5 θ moves with the state, and with the paper's k4 = 0.001 the
    # term τ̃ τ̇ / k4 that (58)–(60) drop outweighs the dissipation (60) keeps, tens of times
    # over: V̇3 ≤ 0 does not follow from (60) on this model. (V3 ≈ τ̃²/(2 k4) ≈ 3e5 θ² is then
    # just a scaled θ², and its fall is the high-gain loop's, not the adaptive argument's.)
    assert np.max(np.abs(tau_term)) > 10.0 * np.max(np.abs(dissipation))  # measured 50–100×
    # Measured: V3 still all but monotone here — it falls by > 99.7 % in 1 s and its rises
    # (where g̃ ġ/k3 + τ̃ τ̇/k4 wins) add up to < 1e-5 of that fall.
    steps = np.diff(V3)
    assert V3[-1] < 3e-3 * V3[0]
    assert steps[steps > 0].sum() < 1e-5 * (V3[0] - V3[-1])
    assert abs(theta[-1]) < 1e-4 * THETA0
    assert np.all(np.isfinite(ghat)) and np.all(ghat < 0.0)


@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_the_class_integrates_the_continuous_law(variant):
    """AdaptiveBackstepping at 10 kHz with a zero-order hold follows the continuous-time run."""
    duration = 0.5
    ref, _, _ = run_adaptive_continuous(HEAVY, PAPER_GAINS, "design", duration)
    ctrl = AdaptiveBackstepping(DESIGN, PAPER_GAINS, H, variant, estimate_noise=ESTIMATE_NOISE)
    x = np.array([THETA0, 0.0])
    thetas = [x[0]]
    for _ in range(round(duration / H)):
        C = ctrl.step(x[0], x[1], saturated_last=False)
        x = rk4(lambda s, C=C: np.array([s[1], theta_ddot(HEAVY, s[0], s[1], C)]), x, H, 1)[-1]
        thetas.append(x[0])
    thetas = np.array(thetas)
    # Measured: 0.06 % of θ0 for the paper law (Euler vs RK4 on ĝ, τ̂); 0.7 % for the robust
    # one, whose leak, dead-zone and projection make it a slightly different law.
    tolerance = 0.005 if variant == "paper" else 0.02
    assert np.max(np.abs(thetas - ref.traj[:, 0])) < tolerance * THETA0
    if variant == "paper":
        assert ctrl.ghat == pytest.approx(ref.traj[-1, 3], rel=0.01)
    else:
        lo, hi = ctrl.robust.g_bounds
        assert lo <= ctrl.ghat <= hi
    assert ctrl.hhat == pytest.approx(ctrl.ghat * ctrl.tauhat)
    assert ctrl.V2() == pytest.approx(
        0.5 * PAPER_GAINS.c1 * ctrl.z1**2 + 0.5 * ctrl.e1**2 + 0.5 * ctrl.e2**2
    )


def test_class_output_is_eq52_with_the_estimates_before_adaptation():
    ctrl = AdaptiveBackstepping(DESIGN, PAPER_GAINS, 0.005, variant="paper")
    ghat0, tauhat0 = ctrl.ghat, ctrl.tauhat
    assert ghat0 == g_of(DESIGN, 0.0) and tauhat0 == tau_of(DESIGN, 0.0, 0.0)
    C = ctrl.step(0.02, -0.1, False, theta_ref=0.01, theta_dot_ref=0.05, theta_ddot_ref=0.3)
    e1 = 0.01 - 0.02
    z1 = e1 * 0.005
    e2 = PAPER_GAINS.k1 * e1 + PAPER_GAINS.c1 * z1 + 0.05 + 0.1
    eps = epsilon(PAPER_GAINS, e1, e2, z1, 0.3)
    assert (ctrl.e1, ctrl.z1, ctrl.e2) == pytest.approx((e1, z1, e2))
    assert pytest.approx(ghat0 * (eps + tauhat0)) == C
    tau_dot, g_dot = adaptation_rates(PAPER_GAINS, e2, eps, tauhat0)
    assert ctrl.ghat == pytest.approx(ghat0 + g_dot * 0.005)
    assert ctrl.tauhat == pytest.approx(tauhat0 + tau_dot * 0.005)
    ctrl.reset()
    assert (ctrl.ghat, ctrl.tauhat, ctrl.z1) == (ghat0, tauhat0, 0.0)


@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_step_matches_a_transcription_of_the_equations(variant):
    """Random inputs, including saturated periods, against the equations written out anew.
    k4 = 20 (not 0.001) so that τ̂ grows large enough for its every use to show."""
    gains = BacksteppingGains(k1=40.0, k2=15.0, c1=2.0, k4=20.0, k5=-0.95)
    opts = RobustOptions(sigma=0.5, e2_dead_zone=0.04, tau_bound=0.3)
    dt = 0.005
    ctrl = AdaptiveBackstepping(DESIGN, gains, dt, variant, opts if variant == "robust" else None)
    lo, hi = opts.g_bounds
    tau_max = opts.tau_bound
    g0 = g_of(DESIGN, 0.0)
    rng = np.random.default_rng(2)
    k1, k2, c1, k4, k5 = gains.k1, gains.k2, gains.c1, gains.k4, gains.k5
    ghat, tauhat, z1 = g0, 0.0, 0.0
    tauhat_peak = 0.0
    for i in range(400):
        th, thd = rng.normal(0.0, 0.02), rng.normal(0.0, 0.3)
        ref, ref_d, ref_dd = rng.normal(0.0, 0.01), rng.normal(0.0, 0.05), rng.normal(0.0, 0.5)
        sat = i % 7 == 3
        frozen = variant == "robust" and sat
        e1 = ref - th  # (36)
        z1 = z1 if frozen else z1 + e1 * dt
        e2 = k1 * e1 + c1 * z1 + ref_d - thd  # (37), (40)
        eps = (1 + c1 - k1**2) * e1 - k1 * c1 * z1 + (k1 + k2) * e2 + ref_dd  # (50)
        C_expected = ghat * (eps + tauhat)  # (52)
        C = ctrl.step(th, thd, sat, ref, ref_d, ref_dd)
        assert pytest.approx(C_expected, rel=1e-12) == C
        if variant == "paper":
            tauhat, ghat = tauhat + k4 * e2 * dt, ghat + k5 * (eps + tauhat) * e2 * dt  # (61)
        elif not frozen and abs(e2) > opts.e2_dead_zone:
            g_dot = k5 * (eps + tauhat) * e2 - opts.sigma * (ghat - g0)
            tau_dot = k4 * e2
            tauhat = min(tau_max, max(-tau_max, tauhat + tau_dot * dt))
            ghat = min(hi, max(lo, ghat + g_dot * dt))
        assert (ctrl.ghat, ctrl.tauhat, ctrl.z1) == pytest.approx((ghat, tauhat, z1), rel=1e-12)
        tauhat_peak = max(tauhat_peak, abs(tauhat))
    assert tauhat_peak > 0.05  # τ̂ was not negligible
    if variant == "robust":
        assert tauhat_peak == pytest.approx(tau_max)  # and its projection acted


# ---------------------------------------------------------------------------------------
# The robust variant
# ---------------------------------------------------------------------------------------

DT = 0.005


def drive(ctrl: AdaptiveBackstepping, n: int, theta: float, theta_dot: float, saturated: bool):
    history = []
    for _ in range(n):
        ctrl.step(theta, theta_dot, saturated)
        history.append(ctrl.ghat)
    return np.array(history)


def test_projection_keeps_ghat_in_bounds_under_persistent_e2():
    # A tilt held at −0.1 rad (the wheels cannot right it): e2 = k1 e1 > 0 and ε e2 > 0 for
    # ever, so (61) pushes ĝ ever more negative — the drift of the notes.
    gains = gains_for_rate(200.0, 1)
    robust = AdaptiveBackstepping(DESIGN, gains, DT, "robust", estimate_noise=ESTIMATE_NOISE)
    paper = AdaptiveBackstepping(DESIGN, gains, DT, "paper")
    lo, hi = robust.robust.g_bounds
    g_robust = drive(robust, 2000, -0.1, 0.0, saturated=False)
    g_paper = drive(paper, 2000, -0.1, 0.0, saturated=False)
    assert np.all((g_robust >= lo) & (g_robust <= hi))
    assert g_robust.min() == pytest.approx(lo)  # it did push: the bound is what held it
    assert g_paper[-1] < 10 * lo


def test_adaptation_frozen_while_saturated():
    gains = gains_for_rate(200.0, 1)
    robust = AdaptiveBackstepping(DESIGN, gains, DT, "robust", estimate_noise=ESTIMATE_NOISE)
    paper = AdaptiveBackstepping(DESIGN, gains, DT, "paper")
    for c in (robust, paper):
        c.step(-0.05, 0.2, False)  # move off the initial values first
    before = (robust.ghat, robust.tauhat, robust.z1)
    paper_before = (paper.ghat, paper.tauhat)
    for _ in range(50):
        robust.step(-0.1, 0.0, saturated_last=True)
        paper.step(-0.1, 0.0, saturated_last=True)
    assert (robust.ghat, robust.tauhat, robust.z1) == before
    assert paper.ghat < paper_before[0] and paper.tauhat > paper_before[1]


def test_dead_zone_keeps_noise_out_and_a_quiet_loop_keeps_what_was_learnt():
    gains = gains_for_rate(200.0, 1)
    opts = RobustOptions(sigma=0.5, e2_dead_zone=0.04)
    ctrl = AdaptiveBackstepping(DESIGN, gains, DT, "robust", opts)
    # |e2| inside the dead-zone at ĝ = ĝ0, τ̂ = 0: nothing moves.
    theta = -0.5 * opts.e2_dead_zone / gains.k1
    drive(ctrl, 100, theta, 0.0, saturated=False)
    assert ctrl.ghat == ctrl.g0 and ctrl.tauhat == 0.0
    # A manoeuvre moves ĝ; then the loop is quiet (e2 inside the dead-zone) for 10 s: ĝ
    # and τ̂ are kept exactly. The σ-modification this replaced had ĝ back at ĝ0 by then.
    drive(ctrl, 100, -0.02, 0.0, saturated=False)
    learnt = (ctrl.ghat, ctrl.tauhat)
    assert learnt[0] < ctrl.g0 - 0.5
    drive(ctrl, round(10.0 / DT), theta, 0.0, saturated=False)
    assert (ctrl.ghat, ctrl.tauhat) == learnt


def test_leak_acts_only_outside_the_dead_zone():
    """Outside the dead-zone the step is (61) minus σ(ĝ − ĝ0): with the regressor ε + τ̂ held
    at zero, (61) adds nothing and ĝ − ĝ0 decays as (1 − σ dt)ⁿ."""
    gains = BacksteppingGains(k1=40.0, k2=15.0, c1=0.0, k4=0.001, k5=-0.95)  # c1 = 0: no z1
    opts = RobustOptions(sigma=0.5, e2_dead_zone=0.04)
    ctrl = AdaptiveBackstepping(DESIGN, gains, DT, "robust", opts)
    drive(ctrl, 100, -0.02, 0.0, saturated=False)
    gap0 = ctrl.ghat - ctrl.g0
    e2, n = 0.5, 200  # far outside the dead-zone
    for _ in range(n):
        # ε + τ̂ = (1 − k1²) e1 + (k1 + k2) e2 + τ̂ = 0 (50) and e2 = k1 e1 − θ̇ (40).
        tauhat = ctrl.tauhat  # the step's ε + τ̂ uses τ̂ before its own update
        e1 = -((gains.k1 + gains.k2) * e2 + tauhat) / (1.0 - gains.k1**2)
        ctrl.step(-e1, gains.k1 * e1 - e2, False)
        assert ctrl.e2 == pytest.approx(e2) and abs(ctrl.eps + tauhat) < 1e-9
    assert ctrl.ghat - ctrl.g0 == pytest.approx(gap0 * (1 - opts.sigma * DT) ** n, rel=1e-6)


def test_dead_zone_sits_at_the_noise_of_the_gains_in_use():
    """None: the dead-zone is DEAD_ZONE_SIGMAS × √((k1 σ_θ̂)² + σ_θ̇̂²) for the k1 in use, so
    the paper's k1 = 118 gets a dead-zone about three times the 200 Hz rule's k1 = 40."""
    fast, paper = gains_for_rate(200.0, 1), PAPER_GAINS
    zones = {}
    for name, gains in (("200Hz", fast), ("paper", paper)):
        ctrl = AdaptiveBackstepping(DESIGN, gains, DT, "robust", estimate_noise=ESTIMATE_NOISE)
        sigma_theta, sigma_rate = ESTIMATE_NOISE
        expected = DEAD_ZONE_SIGMAS * math.hypot(gains.k1 * sigma_theta, sigma_rate)
        assert ctrl.e2_dead_zone == pytest.approx(expected)
        assert ctrl.e2_dead_zone == pytest.approx(
            e2_noise_dead_zone(gains, sigma_theta, sigma_rate)
        )
        zones[name] = ctrl.e2_dead_zone
    assert 2.5 < zones["paper"] / zones["200Hz"] < 3.0
    # The default IMU through the default filter: σ_θ̂ ≈ 0.016°, so 0.034 rad/s at k1 = 40.
    assert zones["200Hz"] == pytest.approx(0.034, abs=0.002)
    # An explicit dead-zone wins; neither is an error that says what to give.
    ctrl = AdaptiveBackstepping(
        DESIGN, fast, DT, "robust", RobustOptions(e2_dead_zone=0.01), ESTIMATE_NOISE
    )
    assert ctrl.e2_dead_zone == 0.01
    with pytest.raises(ValueError, match="estimate_noise"):
        AdaptiveBackstepping(DESIGN, fast, DT, "robust")


def test_the_master_builds_its_dead_zone_from_its_filter_and_gains():
    for rate, k1 in ((200.0, 40.0), (500.0, 80.0)):
        master = MasterController(MasterConfig(rate_hz=rate))
        assert master.balance.gains.k1 == pytest.approx(k1)
        noise = master.pitch_filter.estimate_noise(master.config.imu_noise)
        assert master.balance.e2_dead_zone == pytest.approx(
            e2_noise_dead_zone(master.balance.gains, *noise)
        )
    # One home: the master's list starts with the backstepping variants, imported.
    assert CONTROLLER_KINDS[: len(VARIANTS)] == VARIANTS


def test_default_g_bounds_cover_the_riders_with_margin():
    lo, hi = RobustOptions().g_bounds
    assert (lo, hi) == g_bounds_for_riders()
    riders = [PendulumParams(M_B=20.0 + m, L=L) for m in (40.0, 120.0) for L in (0.65, 1.05)]
    gs = [g_of(p, th) for p in riders for th in (0.0, math.radians(10.0))]
    assert lo == pytest.approx(1.3 * min(gs)) and hi == pytest.approx(max(gs) / 1.3)
    assert lo < g_of(DESIGN, 0.0) < hi < 0.0


def test_validation():
    with pytest.raises(ValueError, match="paper, robust"):
        AdaptiveBackstepping(DESIGN, PAPER_GAINS, DT, variant="fancy")
    with pytest.raises(ValueError, match="k5"):
        BacksteppingGains(k1=1.0, k2=1.0, c1=0.0, k4=1.0, k5=0.1)
    with pytest.raises(ValueError, match="k1"):
        BacksteppingGains(k1=float("nan"), k2=1.0, c1=0.0, k4=1.0, k5=-1.0)
    with pytest.raises(ValueError, match="c1"):
        BacksteppingGains(k1=1.0, k2=1.0, c1=-1.0, k4=1.0, k5=-1.0)
    with pytest.raises(ValueError, match="g_bounds"):
        RobustOptions(g_bounds=(-5.0, 1.0))
    with pytest.raises(ValueError, match="g_bounds"):
        RobustOptions(g_bounds=(-3.0, -5.0))
    with pytest.raises(ValueError, match="sigma"):
        RobustOptions(sigma=float("inf"))
    with pytest.raises(ValueError, match="outside"):
        AdaptiveBackstepping(
            DESIGN, PAPER_GAINS, DT, "robust", RobustOptions(g_bounds=(-3, -2), e2_dead_zone=0.0)
        )
    with pytest.raises(ValueError, match="tau_bound"):
        RobustOptions(tau_bound=0.0)
    with pytest.raises(ValueError, match="e2_dead_zone"):
        RobustOptions(e2_dead_zone=-0.1)
    with pytest.raises(ValueError, match="dt"):
        AdaptiveBackstepping(DESIGN, PAPER_GAINS, 0.0)
    with pytest.raises(ValueError, match="theta"):
        AdaptiveBackstepping(DESIGN, PAPER_GAINS, DT, "paper").step(float("nan"), 0.0, False)


# ---------------------------------------------------------------------------------------
# Gains from the control rate
# ---------------------------------------------------------------------------------------


def test_gains_for_rate_rule():
    rates = [50.0, 100.0, 200.0, 333.0, 500.0, 1000.0, 2000.0, 5000.0]
    for delay in (0, 1, 2):
        gains = [gains_for_rate(r, delay) for r in rates]
        k1s, k2s = [g.k1 for g in gains], [g.k2 for g in gains]
        assert all(b >= a for a, b in zip(k1s, k1s[1:], strict=False))
        assert all(b >= a for a, b in zip(k2s, k2s[1:], strict=False))
        assert max(k1s) <= PAPER_GAINS.k1 and max(k2s) <= PAPER_GAINS.k2
        assert k1s[-1] == PAPER_GAINS.k1  # fast enough: the paper's gains
        for g in gains:
            assert (g.c1, g.k4, g.k5) == (PAPER_GAINS.c1, PAPER_GAINS.k4, PAPER_GAINS.k5)
    for r in rates:  # more delay, less gain
        assert gains_for_rate(r, 2).k1 <= gains_for_rate(r, 1).k1 <= gains_for_rate(r, 0).k1
    g200 = gains_for_rate(200.0, 1)
    assert g200.k1 == pytest.approx(40.0, rel=0.1) and g200.k2 == pytest.approx(15.0, rel=0.1)
    g500 = gains_for_rate(500.0, 1)
    assert g500.k1 > 1.8 * g200.k1 and g500.k2 == PAPER_GAINS.k2
    with pytest.raises(ValueError, match="delay_periods"):
        gains_for_rate(200.0, -1)
    with pytest.raises(ValueError, match="rate_hz"):
        gains_for_rate(0.0, 1)


def test_gains_rule_keeps_the_phase_margin_the_paper_gains_lose():
    # The reason for PHASE_BUDGET_RAD: wherever the rule binds, the loop keeps ≥ 45° of
    # phase margin; the paper's gains at 200 Hz, one period, keep almost none.
    for rate in (100.0, 200.0, 500.0):
        for delay in (0, 1, 2):
            t_d = loop_delay(rate, delay)
            assert phase_margin(gains_for_rate(rate, delay), t_d) > math.radians(45.0)
    assert phase_margin(PAPER_GAINS, loop_delay(200.0, 1)) < math.radians(10.0)
    assert phase_margin(PAPER_GAINS, loop_delay(500.0, 1)) > math.radians(40.0)
    assert gains_for_rate(200.0, 1).k1 * loop_delay(200.0, 1) == pytest.approx(PHASE_BUDGET_RAD)


# ---------------------------------------------------------------------------------------
# Yaw PD and decoupling
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "eps_, omega_n", [(1.0, 10.0), (0.5, 4.0), (0.7, 25.0), (2.0, 3.0)], ids=str
)
@pytest.mark.parametrize("design", [DESIGN, PendulumParams(M_B=140.0, L=1.0)], ids=["70", "120"])
def test_yaw_pd_closed_loop_poles(eps_, omega_n, design):
    pd = YawPD(design, YawPDParams(epsilon=eps_, omega_n=omega_n))
    C3 = yaw_gain_C3(design)
    # The closed loop δ̈ = C3 C_δ (30) with C_δ from step(): its columns from unit states.
    col_delta = pd.step(0.0, 0.0, 1.0, 0.0)
    col_rate = pd.step(0.0, 0.0, 0.0, 1.0)
    A = np.array([[0.0, 1.0], [C3 * col_delta, C3 * col_rate]])
    poles = np.sort_complex(np.linalg.eigvals(A).astype(complex))
    expected = np.sort_complex(np.roots([1.0, 2 * eps_ * omega_n, omega_n**2]).astype(complex))
    np.testing.assert_allclose(poles, expected, rtol=1e-6, atol=1e-9)
    assert pd.K_p == pytest.approx(omega_n**2 / C3)
    assert pd.K_d == pytest.approx(2 * eps_ * omega_n / C3)
    # The reference enters as the notes add it: tracking error, not the state, is fed back.
    assert pd.step(0.3, 0.2, 0.1, -0.1) == pytest.approx(pd.K_p * 0.2 + pd.K_d * 0.3)


def test_yaw_pd_validation():
    with pytest.raises(ValueError, match="omega_n"):
        YawPDParams(omega_n=0.0)
    with pytest.raises(ValueError, match="epsilon"):
        YawPDParams(epsilon=float("nan"))


def test_decoupling_is_exact_before_saturation_and_clips_each_wheel_after():
    rng = np.random.default_rng(7)
    limit = 80.0
    for C_theta, C_delta in rng.uniform(-150.0, 150.0, size=(400, 2)):
        w = decouple(C_theta, C_delta, limit)
        if abs(C_theta) + abs(C_delta) <= 2 * limit:  # neither wheel above the limit
            assert not w.saturated
            assert w.left_nm + w.right_nm == pytest.approx(C_theta)
            assert w.left_nm - w.right_nm == pytest.approx(C_delta)
    w = decouple(150.0, 40.0, limit)  # left 95 → 80, right 55 untouched
    assert (w.left_nm, w.right_nm, w.saturated) == (limit, 55.0, True)
    w = decouple(-150.0, 40.0, limit)  # left −55, right −95 → −80
    assert (w.left_nm, w.right_nm, w.saturated) == (-55.0, -limit, True)
    w = decouple(0.0, 400.0, limit)
    assert (w.left_nm, w.right_nm, w.saturated) == (limit, -limit, True)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="limit_nm"):
            decouple(1.0, 1.0, bad)
    with pytest.raises(ValueError, match="C_theta"):
        decouple(float("nan"), 0.0, limit)


# ---------------------------------------------------------------------------------------
# The ĝ target of issue 11: a heavy, tall rider on the built-in ride
# ---------------------------------------------------------------------------------------


@pytest.mark.slow
def test_robust_ghat_closes_half_its_gap_for_a_120kg_rider_on_the_ride():
    """`ride` with a 120 kg rider at L = 1.05 m (scripts/scenarios/ride-120kg.toml), on the
    bench: |ĝ_end − g| ≤ ½ |ĝ0 − g| with g = g_of(true body, 0) of the design model
    (−11.11; ĝ0 = −6.28), no fall, no saturation. Measured: ĝ_end = −9.03 (ratio 0.43).

    What this does and does not show (docs/adaptation.md): ĝ moves because the rider's lean
    keeps e2 away from zero, in the direction of a more negative ĝ for every rider; the
    heavy rider's ĝ moves further, but a 40 kg rider's ĝ moves the same way, away from its g.
    The leak outside the dead-zone is what keeps that walk bounded."""
    import dataclasses
    from pathlib import Path

    from escooter.bench import LockstepBench
    from plant.params import VehicleParams
    from plant.scenario import builtin, load

    heavy = VehicleParams(rider_mass_kg=120.0, body_cog_height_m=1.05)
    path = Path(__file__).parents[1] / "scripts" / "scenarios" / "ride-120kg.toml"
    scenario = load(str(path))
    assert scenario == dataclasses.replace(builtin("ride"), name="ride-120kg", vehicle=heavy)
    bench = LockstepBench(scenario)
    trajectory = bench.run()
    balance = bench.boards.master.controller.balance
    g_true = g_of(heavy.pendulum, 0.0)
    assert g_true == pytest.approx(-11.11, abs=0.01)
    assert not bench.boards.plant.plant.fell
    assert np.mean(trajectory["saturated"]) == 0.0
    assert abs(balance.ghat - g_true) <= 0.5 * abs(balance.g0 - g_true)
