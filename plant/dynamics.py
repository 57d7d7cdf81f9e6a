"""Equations of motion of the scooter: a rigorous two-wheeled inverted pendulum (the default
plant) and the paper's own model, eqs. (23), (24), (30) as corrected (README, "Reading the
paper").

State vector (numpy float array, length 6), indexed by the constants below:

    x   axle position, forward, as arc length along the heading      [m]
    θ   pitch of the body, + forward                                  [rad]
    δ   yaw of eq. (6), δ = (x_L − x_R)/D: + when the left wheel runs
        ahead, i.e. clockwise seen from above                         [rad]

followed by their rates. The wheels' ground positions are x_L = x + (D/2)δ and
x_R = x − (D/2)δ, so the wheels' angles against the ground are φ_L = x_L/R, φ_R = x_R/R.

Both models see the same outside world through `ExternalForces`: the rider's push, the
rider's lean, the bearings' damping and the tyres' rolling resistance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from firmware.design_model import pitch_coefficients, yaw_gain_C3
from plant.params import VehicleParams

X, THETA, DELTA, X_DOT, THETA_DOT, DELTA_DOT = range(6)
STATE_SIZE = 6

# Rolling resistance is Coulomb-like; tanh(v / v0) smooths its sign through zero speed so
# that the ODE stays Lipschitz (a sign() would chatter the integrator at rest).
ROLLING_SMOOTHING_SPEED_MPS = 0.05


class Inputs(NamedTuple):
    """What acts on the plant, held constant over one physics step (a NamedTuple: one is
    built every physics step, and a frozen dataclass costs three times as much to build).

    torque_*_nm: motor torque on each wheel, + drives the wheel forward (its reaction on
    the stator pitches the body back). push_force_n: horizontal, + forward, on the body at
    push_height_m above the ground (with the body upright; the same meaning as a scenario's
    push height). lean_rad: the rider's lean λ (+ forward).
    """

    torque_left_nm: float
    torque_right_nm: float
    push_force_n: float = 0.0
    push_height_m: float = 1.0
    lean_rad: float = 0.0


ZERO_INPUTS = Inputs(0.0, 0.0)


class GeneralizedForces(NamedTuple):
    """The effective wheel torques and the outside generalized forces on (x, θ, δ)."""

    torque_left_nm: float  # motor torque less bearing damping
    torque_right_nm: float
    q_x: float  # [N]
    q_theta: float  # [N·m]
    q_delta: float  # [N·m]


def wheel_rel_speeds(state: np.ndarray, vehicle: VehicleParams) -> tuple[float, float]:
    """Each wheel's spin relative to its stator (which is bolted to the body), φ̇_i − θ̇:
    the speed the motor's back-EMF and the bearings see."""
    half_track = 0.5 * vehicle.track_m
    r = vehicle.wheel_radius_m
    x_dot, theta_dot, delta_dot = (
        float(state[X_DOT]),
        float(state[THETA_DOT]),
        float(state[DELTA_DOT]),
    )
    left = (x_dot + half_track * delta_dot) / r - theta_dot
    right = (x_dot - half_track * delta_dot) / r - theta_dot
    return left, right


def wheel_rel_angles(state: np.ndarray, vehicle: VehicleParams) -> tuple[float, float]:
    """Each wheel's angle relative to its stator, φ_i − θ: what a stator-mounted encoder
    reads (see `firmware.board_config.EncoderScale`)."""
    half_track = 0.5 * vehicle.track_m
    r = vehicle.wheel_radius_m
    x, theta, delta = float(state[X]), float(state[THETA]), float(state[DELTA])
    return (x + half_track * delta) / r - theta, (x - half_track * delta) / r - theta


class ExternalForces:
    """The outside world as generalized forces, shared by both models so that they differ
    only in their inertial (left-hand) side."""

    def __init__(self, vehicle: VehicleParams) -> None:
        self._r = vehicle.wheel_radius_m
        self._half_track = 0.5 * vehicle.track_m
        self._bearing = vehicle.bearing_damping_nms
        # Each tyre carries half the total weight (no load transfer in pitch or turn).
        m_total = vehicle.body_mass_kg + 2.0 * vehicle.wheel_mass_kg
        self._rolling_n = vehicle.rolling_resistance * m_total * vehicle.gravity_mps2 / 2.0
        self._body_weight_moment = vehicle.body_mass_kg * vehicle.gravity_mps2
        self._body_weight_moment *= vehicle.body_cog_height_m  # M_B g L

    def generalized(
        self,
        theta: float,
        sin_theta: float,
        cos_theta: float,
        x_dot: float,
        theta_dot: float,
        delta_dot: float,
        inputs: Inputs,
    ) -> GeneralizedForces:
        r, d = self._r, self._half_track
        v_left = x_dot + d * delta_dot
        v_right = x_dot - d * delta_dot

        # Bearing damping acts between wheel and stator, exactly where the motor torque acts,
        # so it simply reduces the torque each wheel gets: C_i − b (φ̇_i − θ̇).
        torque_left = inputs.torque_left_nm - self._bearing * (v_left / r - theta_dot)
        torque_right = inputs.torque_right_nm - self._bearing * (v_right / r - theta_dot)

        # Rolling resistance at the contact points, whose forward speeds are v_L, v_R; by
        # virtual work (∂v_L/∂δ̇ = D/2) it yaws the scooter when the wheels' speeds differ.
        f_left = -self._rolling_n * math.tanh(v_left / ROLLING_SMOOTHING_SPEED_MPS)
        f_right = -self._rolling_n * math.tanh(v_right / ROLLING_SMOOTHING_SPEED_MPS)
        q_x = f_left + f_right
        q_delta = d * (f_left - f_right)

        # The push acts push_height_m above the ground with the body upright, i.e. at
        # ℓ_p = push_height_m − R along the body axis from the axle: that point moves forward
        # at ẋ + ℓ_p cos θ θ̇, so the push's virtual work gives Q_x = F, Q_θ = F ℓ_p cos θ.
        force = inputs.push_force_n
        q_x += force
        lever = inputs.push_height_m - r
        q_theta = force * lever * cos_theta

        # The rider's lean shifts the body's centre of gravity by λ about the axle; only its
        # extra gravity moment is modelled. The inertia of the shifted mass is neglected
        # because a rider leans slowly compared with the pitch dynamics.
        lean = inputs.lean_rad
        if lean != 0.0:
            q_theta += self._body_weight_moment * (math.sin(theta + lean) - sin_theta)

        return GeneralizedForces(torque_left, torque_right, q_x, q_theta, q_delta)


class PlantModel(Protocol):
    name: str
    vehicle: VehicleParams

    def derivatives(self, state: np.ndarray, inputs: Inputs) -> np.ndarray: ...

    def rates(self, state: Sequence[float], inputs: Inputs) -> tuple[float, ...]: ...


class RigorousModel:
    """Two-wheeled inverted pendulum with pitch, forward motion and yaw (the form of Kim,
    Kim & Kwak 2005), derived by Kane's method with the nonholonomic rolling constraints.

    With m_b = M_B, l = L, r = R, d = D/2, the body's principal inertias about its centre
    of gravity I_1 (roll), I_2 (pitch), I_3 (yaw), the wheel's spin and diametral inertias
    J_W, J_Wd, s = sin θ, c = cos θ:

        m_x = m_b + 2 m_w + 2 J_W / r²
        K   = m_b l² + I_1 − I_3
        I_ψ(θ) = I_3 c² + I_1 s² + m_b l² s² + 2 (m_w + J_W/r²) d² + 2 J_Wd

        m_x ẍ + m_b l c θ̈ − m_b l s (θ̇² + δ̇²)        = C_θ / r + Q_x
        m_b l c ẍ + (I_2 + m_b l²) θ̈ − K s c δ̇² − m_b g l s = −C_θ + Q_θ
        I_ψ(θ) δ̈ + 2 K s c θ̇ δ̇ + m_b l s ẋ δ̇         = d C_δ / r + Q_δ

    The δ̇² and ẋδ̇ terms are the centripetal and Coriolis effects of the body's centre of
    gravity swinging around the yaw axis; without them `energy` would not be conserved.
    """

    name = "rigorous"

    def __init__(self, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        self._forces = ExternalForces(vehicle)
        m_b, m_w = vehicle.body_mass_kg, vehicle.wheel_mass_kg
        l, r = vehicle.body_cog_height_m, vehicle.wheel_radius_m
        d = 0.5 * vehicle.track_m
        J_W, J_Wd = vehicle.J_W, vehicle.J_W_diametral
        I_1, I_2, I_3 = vehicle.I_roll, vehicle.I_pitch, vehicle.I_yaw
        self._r, self._d, self._g = r, d, vehicle.gravity_mps2
        self._m_x = m_b + 2.0 * m_w + 2.0 * J_W / r**2
        self._m_b_l = m_b * l
        self._J_theta = I_2 + m_b * l**2  # pitch inertia about the axle
        self._K = m_b * l**2 + I_1 - I_3
        self._I_psi_upright = I_3 + 2.0 * (m_w + J_W / r**2) * d**2 + 2.0 * J_Wd
        self._I_psi_tilt = I_1 + m_b * l**2 - I_3  # I_ψ(θ) = upright + tilt · s² (= K)

    def yaw_inertia(self, theta: float) -> float:
        """I_ψ(θ): the whole scooter's inertia about the vertical axis through the axle."""
        return self._I_psi_upright + self._I_psi_tilt * math.sin(theta) ** 2

    def derivatives(self, state: np.ndarray, inputs: Inputs) -> np.ndarray:
        """ẏ = f(y) as an array (see `rates`)."""
        return np.array(self.rates(state.tolist(), inputs))

    def rates(self, state: Sequence[float], inputs: Inputs) -> tuple[float, ...]:
        """ẏ = f(y) on plain floats: the integrator's hot path, where numpy's per-call
        overhead would cost more than these few multiplications."""
        _, theta, _, x_dot, theta_dot, delta_dot = state
        s, c = math.sin(theta), math.cos(theta)
        q = self._forces.generalized(theta, s, c, x_dot, theta_dot, delta_dot, inputs)
        c_theta = q.torque_left_nm + q.torque_right_nm
        c_delta = q.torque_left_nm - q.torque_right_nm
        r, m_b_l, K = self._r, self._m_b_l, self._K
        delta_dot_sq = delta_dot * delta_dot

        # Pitch and forward motion: M [ẍ, θ̈]ᵀ = rhs, M symmetric, solved by Cramer's rule.
        coupling = m_b_l * c
        rhs_x = c_theta / r + q.q_x + m_b_l * s * (theta_dot * theta_dot + delta_dot_sq)
        rhs_theta = -c_theta + q.q_theta + K * s * c * delta_dot_sq + m_b_l * self._g * s
        det = self._m_x * self._J_theta - coupling * coupling
        x_ddot = (self._J_theta * rhs_x - coupling * rhs_theta) / det
        theta_ddot = (self._m_x * rhs_theta - coupling * rhs_x) / det

        i_psi = self._I_psi_upright + self._I_psi_tilt * s * s
        gyroscopic = (2.0 * K * s * c * theta_dot + m_b_l * s * x_dot) * delta_dot
        delta_ddot = (self._d * c_delta / r + q.q_delta - gyroscopic) / i_psi
        return (x_dot, theta_dot, delta_dot, x_ddot, theta_ddot, delta_ddot)

    def energy(self, state: np.ndarray) -> float:
        """Kinetic + potential energy (potential zero at the axle's height):
        E = ½ m_x ẋ² + m_b l c ẋ θ̇ + ½ (I_2 + m_b l²) θ̇² + ½ I_ψ(θ) δ̇² + m_b g l c."""
        _, theta, _, x_dot, theta_dot, delta_dot = state.tolist()
        c = math.cos(theta)
        return (
            0.5 * self._m_x * x_dot**2
            + self._m_b_l * c * x_dot * theta_dot
            + 0.5 * self._J_theta * theta_dot**2
            + 0.5 * self.yaw_inertia(theta) * delta_dot**2
            + self._m_b_l * self._g * c
        )


class PaperModel:
    """The paper's model, eqs. (23), (24) and (30) as corrected, with the true vehicle's
    parameters:

        A θ̈ = B1 + C1 C_θ   (23)      A ẍ = B2 + C2 C_θ   (24)      δ̈ = C3 C_δ   (30)

    The outside generalized forces are added to the right-hand sides of (18) (Q_θ) and (22)
    (Q_x). Those equations are linear in their right-hand sides, so their contribution is
    M⁻¹ [Q_θ, Q_x]ᵀ with M the (non-symmetric) matrix of (18), (22) in (θ̈, ẍ):

        M = [[4/3 M_B L²,         M_B L c],      (18)
             [M_B L c + M_W R,    2 M_W + M_B]]  (22)

    In yaw, Q_δ is divided by the inertia of (28), J_δ + ½ D² (M_W + J_W/R²).
    """

    name = "paper"

    def __init__(self, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        self._forces = ExternalForces(vehicle)
        # Built once: `vehicle.pendulum` validates a fresh dataclass on every access.
        self.pendulum = p = vehicle.pendulum
        self._C3 = yaw_gain_C3(p)
        # The (28) inertia that C3 implies: C3 = (D/2R) / I_28, from (28) with (29).
        self.yaw_inertia_28 = p.D / (2.0 * p.R * self._C3)
        self._M_theta_theta = 4.0 / 3.0 * p.M_B * p.L**2  # J_B + M_B L², (12) in (18)
        self._M_B_L = p.M_B * p.L
        self._M_W_R = p.M_W * p.R
        self._S = 2.0 * p.M_W + p.M_B

    def derivatives(self, state: np.ndarray, inputs: Inputs) -> np.ndarray:
        """ẏ = f(y) as an array (see `rates`)."""
        return np.array(self.rates(state.tolist(), inputs))

    def rates(self, state: Sequence[float], inputs: Inputs) -> tuple[float, ...]:
        """ẏ = f(y) on plain floats: the integrator's hot path, where numpy's per-call
        overhead would cost more than these few multiplications."""
        _, theta, _, x_dot, theta_dot, delta_dot = state
        s, c = math.sin(theta), math.cos(theta)
        q = self._forces.generalized(theta, s, c, x_dot, theta_dot, delta_dot, inputs)
        c_theta = q.torque_left_nm + q.torque_right_nm
        c_delta = q.torque_left_nm - q.torque_right_nm

        k = pitch_coefficients(self.pendulum, theta, theta_dot)
        theta_ddot = (k.B1 + k.C1 * c_theta) / k.A  # (23)
        x_ddot = (k.B2 + k.C2 * c_theta) / k.A  # (24)

        # M⁻¹ [Q_θ, Q_x]ᵀ by Cramer's rule on (18), (22).
        m11, m12 = self._M_theta_theta, self._M_B_L * c
        m21, m22 = self._M_B_L * c + self._M_W_R, self._S
        det = m11 * m22 - m12 * m21
        theta_ddot += (m22 * q.q_theta - m12 * q.q_x) / det
        x_ddot += (m11 * q.q_x - m21 * q.q_theta) / det

        delta_ddot = self._C3 * c_delta + q.q_delta / self.yaw_inertia_28  # (30), (28)
        return (x_dot, theta_dot, delta_dot, x_ddot, theta_ddot, delta_ddot)


MODEL_NAMES: tuple[str, ...] = (RigorousModel.name, PaperModel.name)


def make_model(name: str, vehicle: VehicleParams) -> RigorousModel | PaperModel:
    """The plant model called `name` ("rigorous", the default plant, or "paper")."""
    if name == RigorousModel.name:
        return RigorousModel(vehicle)
    if name == PaperModel.name:
        return PaperModel(vehicle)
    raise ValueError(f"unknown plant model {name!r}: choose one of {', '.join(MODEL_NAMES)}")
