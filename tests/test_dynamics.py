"""The plant's equations of motion: conservation, equilibrium, the two models against each
other and against eqs. (18), (22), (28), and the integrator against scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware.design_model import yaw_gain_C3
from plant.dynamics import (
    DELTA_DOT,
    MODEL_NAMES,
    STATE_SIZE,
    THETA,
    THETA_DOT,
    X_DOT,
    ZERO_INPUTS,
    Inputs,
    PaperModel,
    RigorousModel,
    make_model,
    wheel_rel_angles,
    wheel_rel_speeds,
)
from plant.integrator import rk4_step, solve_ivp_step
from plant.params import VehicleParams

DT = 1e-3  # the plant's physics step at 1 kHz


def jacobian(model, state: np.ndarray, inputs: Inputs = ZERO_INPUTS, eps: float = 1e-6):
    """∂f/∂state by central differences."""
    J = np.zeros((STATE_SIZE, STATE_SIZE))
    for j in range(STATE_SIZE):
        e = np.zeros(STATE_SIZE)
        e[j] = eps
        J[:, j] = (model.derivatives(state + e, inputs) - model.derivatives(state - e, inputs)) / (
            2.0 * eps
        )
    return J


def input_matrix(model, eps: float = 1e-3) -> np.ndarray:
    """∂f/∂(C_θ, C_δ) at rest, with C_L = (C_θ + C_δ)/2, C_R = (C_θ − C_δ)/2."""
    zero = np.zeros(STATE_SIZE)
    h = 0.5 * eps
    b_theta = model.derivatives(zero, Inputs(h, h)) - model.derivatives(zero, Inputs(-h, -h))
    b_delta = model.derivatives(zero, Inputs(h, -h)) - model.derivatives(zero, Inputs(-h, h))
    return np.column_stack([b_theta, b_delta]) / eps


def simulate(model, state: np.ndarray, inputs_of, seconds: float, dt: float = DT):
    """RK4 at dt; inputs_of(t, state) is held over each step. Returns the states, one a row."""
    states = [state]
    for i in range(round(seconds / dt)):
        inputs = inputs_of(i * dt, state)
        state = rk4_step(lambda y, inputs=inputs: model.derivatives(y, inputs), state, dt)
        states.append(state)
    return np.array(states)


# --- Conservation -------------------------------------------------------------------------


def test_rigorous_model_conserves_energy_without_inputs_or_friction():
    """RK4 at 1 kHz over 10 s from a tilted, moving, turning state; the body falls over and
    swings round, so every term of E is exercised. Measured: max |E − E0| / E0 = 8.2e-10
    (E0 = 726 J). Dropping any one centripetal term (m_b l s δ̇² in x, K s c δ̇² in θ, or
    m_b l s ẋ δ̇ in δ) makes it 7e-3 to 1.2e-2 instead."""
    model = RigorousModel(VehicleParams().without_friction())
    start = np.array([0.0, 0.3, 0.0, 0.5, -0.4, 0.8])
    states = simulate(model, start, lambda t, y: ZERO_INPUTS, 10.0)
    energy = np.array([model.energy(s) for s in states])
    assert abs(states[:, THETA]).max() > 2.0  # it really fell through large angles
    drift = np.abs(energy - energy[0]).max() / abs(energy[0])
    assert drift < 1e-8


@pytest.mark.parametrize("theta", [0.0, 0.4, math.pi / 2])
def test_rigorous_inertias_add_up_from_the_parts(theta):
    """The energy test cannot see a wrong inertia (E uses the same ones), so build the
    mass matrix here from the parts: wheels rolling at ẋ/R, the body about the axle by the
    parallel-axis rule, and the yaw inertia of everything about the vertical axis."""
    v = VehicleParams().without_friction()
    m_b, m_w, l, r, d = (
        v.body_mass_kg,
        v.wheel_mass_kg,
        v.body_cog_height_m,
        v.wheel_radius_m,
        0.5 * v.track_m,
    )
    s, c = math.sin(theta), math.cos(theta)
    wheel_mass_rolling = 2 * m_w + 2 * (0.5 * m_w * r**2) / r**2  # translation + spin
    M = np.array(
        [[m_b + wheel_mass_rolling, m_b * l * c], [m_b * l * c, m_b * l**2 / 3 + m_b * l**2]]
    )
    body_yaw = (m_b * v.track_m**2 / 12) * c**2 + v.I_roll * s**2 + m_b * (l * s) ** 2
    wheels_yaw = 2 * (m_w + 0.5 * m_w) * d**2 + 2 * (0.25 * m_w * r**2)  # rolling + diametral
    state = np.array([0.0, theta, 0.0, 0.0, 0.0, 0.0])
    C_L, C_R = 7.0, 3.0
    out = RigorousModel(v).derivatives(state, Inputs(C_L, C_R))
    x_ddot, theta_ddot = np.linalg.solve(
        M, [(C_L + C_R) / r, -(C_L + C_R) + m_b * v.gravity_mps2 * l * s]
    )
    assert out[X_DOT] == pytest.approx(x_ddot, rel=1e-12, abs=1e-12)
    assert out[THETA_DOT] == pytest.approx(theta_ddot, rel=1e-12, abs=1e-12)
    assert out[DELTA_DOT] == pytest.approx(d * (C_L - C_R) / r / (body_yaw + wheels_yaw), 1e-12)


def test_bearing_damping_acts_on_the_wheels_spin_relative_to_the_body():
    """Damping b on φ̇ − θ̇ is a torque −b (φ̇ − θ̇) on each wheel: the same as a motor torque."""
    b = 0.5
    damped = RigorousModel(VehicleParams(bearing_damping_nms=b, rolling_resistance=0.0))
    free = RigorousModel(VehicleParams().without_friction())
    r = damped.vehicle.wheel_radius_m
    # Body pitching over wheels held still: the wheels turn at −θ̇ against the stators.
    pitching = np.array([0.0, 0.1, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(
        damped.derivatives(pitching, ZERO_INPUTS), free.derivatives(pitching, Inputs(b, b))
    )
    # Wheels rolling with the body's pitch rate (φ̇ = θ̇): nothing to damp.
    rolling = np.array([0.0, 0.1, 0.0, r * 1.0, 1.0, 0.0])
    np.testing.assert_allclose(
        damped.derivatives(rolling, ZERO_INPUTS), free.derivatives(rolling, ZERO_INPUTS)
    )


def test_friction_only_dissipates():
    model = RigorousModel(VehicleParams())
    start = np.array([0.0, 0.3, 0.0, 1.5, -0.4, 0.8])
    states = simulate(model, start, lambda t, y: ZERO_INPUTS, 3.0)
    energy = np.array([model.energy(s) for s in states])
    assert np.all(np.diff(energy) < 1e-9 * abs(energy[0]))
    assert energy[-1] < energy[0] - 1.0  # it does dissipate, measurably


def test_energy_change_equals_work_of_torques_push_and_lean():
    """Work–energy balance: the power of the motor torques (on the wheels' spin relative to
    the body), of the push (force times the forward speed of its point) and of the lean
    moment, computed here from the kinematics, must account for all the change in E."""
    vehicle = VehicleParams().without_friction()
    model = RigorousModel(vehicle)
    inputs = Inputs(torque_left_nm=6.0, torque_right_nm=-2.0, push_force_n=40.0, lean_rad=0.05)
    lever = inputs.push_height_m - vehicle.wheel_radius_m
    weight_moment = vehicle.body_mass_kg * vehicle.gravity_mps2 * vehicle.body_cog_height_m

    def power(y: np.ndarray) -> float:
        left, right = wheel_rel_speeds(y, vehicle)
        theta = y[THETA]
        push_point_speed = y[X_DOT] + lever * math.cos(theta) * y[THETA_DOT]
        lean_moment = weight_moment * (math.sin(theta + inputs.lean_rad) - math.sin(theta))
        return (
            inputs.torque_left_nm * left
            + inputs.torque_right_nm * right
            + inputs.push_force_n * push_point_speed
            + lean_moment * y[THETA_DOT]
        )

    def augmented(y: np.ndarray) -> np.ndarray:  # the state, then the work done so far
        return np.append(model.derivatives(y[:STATE_SIZE], inputs), power(y[:STATE_SIZE]))

    y = np.array([0.0, 0.1, 0.0, 0.3, 0.2, 0.4, 0.0])
    e0 = model.energy(y[:STATE_SIZE])
    for _ in range(1000):
        y = rk4_step(augmented, y, DT)
    change = model.energy(y[:STATE_SIZE]) - e0
    assert abs(y[-1]) > 1.0  # the inputs did real work
    # RK4's own energy error is ~1e-9 of E (see the conservation test); measured here 7e-10.
    assert change == pytest.approx(y[-1], abs=1e-8 * e0)


# --- Equilibrium and stability ------------------------------------------------------------


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_upright_at_rest_is_an_equilibrium(name):
    model = make_model(name, VehicleParams())
    assert np.array_equal(model.derivatives(np.zeros(STATE_SIZE), ZERO_INPUTS), np.zeros(6))


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_upright_is_unstable_open_loop(name):
    """An inverted pendulum: exactly one real eigenvalue in the right half-plane."""
    eigenvalues = np.linalg.eigvals(jacobian(make_model(name, VehicleParams()), np.zeros(6)))
    unstable = eigenvalues[eigenvalues.real > 1e-6]
    assert len(unstable) == 1
    assert abs(unstable[0].imag) < 1e-9
    assert unstable[0].real > 1.0  # falls with a time constant well under a second

    model = make_model(name, VehicleParams())
    states = simulate(model, np.array([0.0, 1e-4, 0.0, 0.0, 0.0, 0.0]), lambda t, y: ZERO_INPUTS, 1)
    assert states[-1, THETA] > 10 * 1e-4  # and a small tilt does grow


# --- The two models against each other ----------------------------------------------------

RIDERS = [
    VehicleParams(),
    VehicleParams(rider_mass_kg=40.0, body_cog_height_m=0.64),
    VehicleParams(rider_mass_kg=85.0, body_cog_height_m=1.06),
]


@pytest.mark.parametrize("vehicle", RIDERS, ids=["nominal", "light-short", "heavy-tall"])
def test_models_agree_at_small_angles(vehicle):
    """The paper's model ties the wheels' spin inertia to the body's pitch (eq. 13 in
    (20)-(22)), where the wheels really spin at ẋ/R; so the models differ by the wheels'
    inertia. Measured over these riders (with friction): unstable pole 2.0-4.0 % apart
    (7.5 % for the nominal rider without friction), torque-to-acceleration gains 19-32 %
    apart (the paper's model is the more responsive), the tilt after a 5 N·m, 50 ms torque
    pulse 12-24 % of its peak apart over 0.3 s, yaw gain 2.8-3.8 % (only the wheels'
    diametral inertia, which (28) leaves out)."""
    rigorous, paper = RigorousModel(vehicle), PaperModel(vehicle)
    pole = [np.linalg.eigvals(jacobian(m, np.zeros(6))).real.max() for m in (rigorous, paper)]
    assert pole[1] == pytest.approx(pole[0], rel=0.06)

    b_rigorous, b_paper = input_matrix(rigorous), input_matrix(paper)
    for row in (X_DOT, THETA_DOT):
        assert np.sign(b_rigorous[row, 0]) == np.sign(b_paper[row, 0])
        assert b_paper[row, 0] == pytest.approx(b_rigorous[row, 0], rel=0.4)
    assert b_paper[DELTA_DOT, 1] == pytest.approx(b_rigorous[DELTA_DOT, 1], rel=0.05)

    def pulse(t: float, _y: np.ndarray) -> Inputs:
        return Inputs(2.5, 2.5) if t < 0.05 else ZERO_INPUTS

    tilt = [simulate(m, np.zeros(6), pulse, 0.3)[:, THETA] for m in (rigorous, paper)]
    peak = np.abs(tilt[0]).max()
    assert np.abs(tilt[1] - tilt[0]).max() < 0.3 * peak


def test_models_coincide_when_the_wheels_are_massless():
    """Take the wheels' inertia away and what differs between the models goes with it: the
    linearizations then agree closely, which checks both sets of equations for typos."""
    vehicle = VehicleParams(wheel_mass_kg=1e-4)
    a_rigorous = jacobian(RigorousModel(vehicle), np.zeros(6))
    a_paper = jacobian(PaperModel(vehicle), np.zeros(6))
    np.testing.assert_allclose(a_paper, a_rigorous, atol=1e-3 * np.abs(a_rigorous).max())
    # Off rest, pitch and x still agree; yaw does not, as only the rigorous model couples it
    # to ẋ and θ̇ (the paper's (30) is decoupled).
    moving = np.array([0.0, 0.02, 0.0, 0.1, 0.05, 0.0])
    pitch_rows = [X_DOT, THETA_DOT]
    a_rigorous = jacobian(RigorousModel(vehicle), moving)[pitch_rows]
    a_paper = jacobian(PaperModel(vehicle), moving)[pitch_rows]
    np.testing.assert_allclose(a_paper, a_rigorous, atol=1e-3 * np.abs(a_rigorous).max())
    b_rigorous = input_matrix(RigorousModel(vehicle))
    b_paper = input_matrix(PaperModel(vehicle))
    np.testing.assert_allclose(b_paper, b_rigorous, rtol=1e-3, atol=1e-9)


# --- The paper's model against its own source equations -----------------------------------


def test_paper_model_solves_eqs_18_and_22():
    """A, B1, C1, B2, C2 are the closed-form solution of (18), (22): solving those two
    equations directly, with the outside forces on their right-hand sides, must agree."""
    vehicle = VehicleParams().without_friction()
    model = PaperModel(vehicle)
    p = vehicle.pendulum
    S = 2 * p.M_W + p.M_B
    rng = np.random.default_rng(7)
    for _ in range(20):
        theta, theta_dot = rng.uniform(-0.6, 0.6), rng.uniform(-2.0, 2.0)
        state = np.array([0.0, theta, 0.0, rng.uniform(-3, 3), theta_dot, rng.uniform(-1, 1)])
        inputs = Inputs(
            rng.uniform(-60, 60),
            rng.uniform(-60, 60),
            push_force_n=rng.uniform(-100, 100),
            push_height_m=rng.uniform(0.5, 1.5),
            lean_rad=rng.uniform(-0.1, 0.1),
        )
        s, c = math.sin(theta), math.cos(theta)
        C_theta = inputs.torque_left_nm + inputs.torque_right_nm
        Q_x = inputs.push_force_n
        Q_theta = inputs.push_force_n * (inputs.push_height_m - p.R) * c + p.M_B * p.g * p.L * (
            math.sin(theta + inputs.lean_rad) - s
        )
        M = np.array(
            [
                [4.0 / 3.0 * p.M_B * p.L**2, p.M_B * p.L * c],  # (18)
                [p.M_B * p.L * c + p.M_W * p.R, S],  # (22)
            ]
        )
        rhs = np.array(
            [
                p.M_B * p.g * p.L * s - (1 + s * s) * C_theta + Q_theta,  # (18)
                theta_dot**2 * p.M_B * p.L * s + C_theta / p.R + Q_x,  # (22)
            ]
        )
        theta_ddot, x_ddot = np.linalg.solve(M, rhs)
        out = model.derivatives(state, inputs)
        assert out[THETA_DOT] == pytest.approx(theta_ddot, rel=1e-9, abs=1e-9)
        assert out[X_DOT] == pytest.approx(x_ddot, rel=1e-9, abs=1e-9)


def test_paper_yaw_uses_the_inertia_of_eqs_28_29():
    vehicle = VehicleParams()
    p = vehicle.pendulum
    J_W = 0.5 * p.M_W * p.R**2  # (5), (29)
    J_delta = p.M_B * p.D**2 / 12.0  # (29)
    inertia_28 = J_delta + 0.5 * p.D**2 * (p.M_W + J_W / p.R**2)
    model = PaperModel(vehicle)
    assert model.yaw_inertia_28 == pytest.approx(inertia_28, rel=1e-12)
    # (28): I δ̈ = (D/2)(C_L − C_R)/R, which (30) writes as δ̈ = C3 C_δ.
    out = PaperModel(vehicle.without_friction()).derivatives(np.zeros(6), Inputs(3.0, -1.0))
    assert out[DELTA_DOT] == pytest.approx(0.5 * p.D * 4.0 / p.R / inertia_28, rel=1e-12)
    assert out[DELTA_DOT] == pytest.approx(yaw_gain_C3(p) * 4.0, rel=1e-12)


# --- Signs --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_signs_of_torque_push_lean_and_turn(name):
    model = make_model(name, VehicleParams())
    rest = np.zeros(STATE_SIZE)
    drive = model.derivatives(rest, Inputs(10.0, 10.0))
    assert drive[X_DOT] > 0.0  # a forward wheel torque drives the axle forward...
    assert drive[THETA_DOT] < 0.0  # ...and its reaction pitches the body back
    push = model.derivatives(rest, Inputs(0.0, 0.0, push_force_n=50.0))
    assert push[THETA_DOT] > 0.0  # a push forward from behind pitches the body forward
    lean = model.derivatives(rest, Inputs(0.0, 0.0, lean_rad=0.05))
    assert lean[THETA_DOT] > 0.0
    turn = model.derivatives(rest, Inputs(5.0, -5.0))
    assert turn[DELTA_DOT] > 0.0  # left wheel ahead: δ of eq. (6) grows
    assert turn[X_DOT] == pytest.approx(0.0, abs=1e-12)


def test_push_height_is_above_the_ground():
    """push_height_m is measured from the ground (a scenario's "shoulder height 1.5 m"). On
    the upright body at rest a push at the centre of percussion, R + M_B L / m_x above the
    ground (0.89 m here), moves the scooter without tilting it; at the axle it leaves the
    body behind (tilts it back), at the shoulder it tips it forward."""
    v = VehicleParams()
    model = RigorousModel(v)
    m_x = v.body_mass_kg + 2.0 * v.wheel_mass_kg + 2.0 * v.J_W / v.wheel_radius_m**2
    percussion = v.wheel_radius_m + v.body_mass_kg * v.body_cog_height_m / m_x
    assert percussion == pytest.approx(0.889, abs=1e-3)
    rest = np.zeros(STATE_SIZE)

    def tilt_accel(height_m: float) -> float:
        push = Inputs(0.0, 0.0, push_force_n=300.0, push_height_m=height_m)
        return model.derivatives(rest, push)[THETA_DOT]

    assert tilt_accel(percussion) == pytest.approx(0.0, abs=1e-9)
    assert tilt_accel(v.wheel_radius_m) < -1.0
    assert tilt_accel(1.5) > 1.0


def test_rolling_resistance_opposes_motion_and_yaws_with_the_faster_wheel():
    model = RigorousModel(VehicleParams(bearing_damping_nms=0.0))
    rolling = model.derivatives(np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]), ZERO_INPUTS)
    assert rolling[X_DOT] < 0.0
    # Turning (left wheel faster, δ̇ > 0 on the spot): resistance slows the turn.
    spin = model.derivatives(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), ZERO_INPUTS)
    assert spin[DELTA_DOT] < 0.0


def test_wheel_angles_and_speeds_are_consistent():
    vehicle = VehicleParams()
    model = RigorousModel(vehicle)
    state = np.array([0.3, 0.1, -0.2, 1.2, 0.4, -0.7])
    later = rk4_step(lambda y: model.derivatives(y, ZERO_INPUTS), state, 1e-6)
    angle_rates = np.subtract(wheel_rel_angles(later, vehicle), wheel_rel_angles(state, vehicle))
    np.testing.assert_allclose(angle_rates / 1e-6, wheel_rel_speeds(state, vehicle), rtol=1e-5)
    left, right = wheel_rel_speeds(state, vehicle)
    assert left < right  # δ̇ < 0: the right wheel runs ahead


def test_make_model_rejects_an_unknown_name():
    with pytest.raises(ValueError, match="rigorous.*paper"):
        make_model("kane", VehicleParams())
    assert isinstance(make_model("rigorous", VehicleParams()), RigorousModel)
    assert isinstance(make_model("paper", VehicleParams()), PaperModel)


# --- The integrator -----------------------------------------------------------------------


def lqr_gains(model) -> np.ndarray:
    """A stabilising state feedback [C_θ, C_δ] = −K state from an LQR on the linearization."""
    from scipy.linalg import solve_continuous_are

    A, B = jacobian(model, np.zeros(6)), input_matrix(model)
    Q, R = np.diag([1.0, 100.0, 10.0, 1.0, 1.0, 1.0]), np.diag([1e-2, 1e-2])
    return np.linalg.solve(R, B.T @ solve_continuous_are(A, B, Q, R))


def test_rk4_matches_solve_ivp_in_closed_loop():
    """Continuous LQR feedback on pitch, speed, position and yaw (so the feedback is smooth
    and RK4's order shows), 5 s from a tilted, moving, turning start. Reference: scipy's
    DOP853 at rtol 1e-10, restarted every 10 ms. Measured max state difference 1.5e-11."""
    pytest.importorskip("scipy")
    model = RigorousModel(VehicleParams())
    K = lqr_gains(model)

    def closed_loop(y: np.ndarray) -> np.ndarray:
        c_theta, c_delta = -K @ y
        return model.derivatives(y, Inputs(0.5 * (c_theta + c_delta), 0.5 * (c_theta - c_delta)))

    start = np.array([0.0, 0.15, 0.0, 0.5, -0.3, 0.6])
    y = start.copy()
    reference = start.copy()
    worst = 0.0
    for _ in range(500):
        for _ in range(10):
            y = rk4_step(closed_loop, y, DT)
        reference = solve_ivp_step(closed_loop, reference, 10 * DT, rtol=1e-10, atol=1e-12)
        worst = max(worst, np.abs(y - reference).max())
    assert abs(y[THETA]) < 0.01  # the feedback did stabilise it
    assert worst < 1e-8


def test_rk4_is_fourth_order():
    """One step's error is O(dt⁵): halving the step divides it by about 2⁵ = 32 (measured
    33.8 and 32.5 for 10 → 5 → 2.5 ms). A third-order slip would show as 16."""
    model = RigorousModel(VehicleParams())
    start = np.array([0.0, 0.3, 0.0, 0.5, -0.4, 0.8])

    def f(y: np.ndarray) -> np.ndarray:
        return model.derivatives(y, Inputs(5.0, 3.0))

    errors = [
        np.linalg.norm(rk4_step(f, start, dt) - solve_ivp_step(f, start, dt, 1e-13, 1e-16))
        for dt in (0.01, 0.005, 0.0025)
    ]
    for coarse, fine in zip(errors, errors[1:], strict=False):
        assert 26.0 < coarse / fine < 40.0
