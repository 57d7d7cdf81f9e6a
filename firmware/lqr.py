"""A baseline balance law: discrete LQR on the linearised design model, with the bus delay.

The design model's pitch (23), A θ̈ = B1 + C1 C_θ, linearised at θ = θ̇ = 0 (B1 ≈ ∂B1/∂θ · θ):

    θ̈ = a θ + b C_θ,   a = 0.75 g S / (L A) (> 0: the unstable pole is √a),
                         b = C1 / A = 1/g(0) (< 0: a positive torque pitches the body back)

held over the control period T (zero-order hold, exact) and delayed by N whole periods (the
TORQUE_CMD reaches the wheels N periods after the samples it answers, `escooter.sim`):

    x_{k+1} = Φ x_k + Γ u_{k−N},   x = (θ, θ̇)

The N torques already sent but not yet applied are states too, z = (θ, θ̇, u_{k−N}, …, u_{k−1}),
so the law is u_k = −K z_k on the augmented system, K from the discrete algebraic Riccati
equation (DARE) solved at start-up by iterating the Riccati recursion (numpy only: the
firmware has no scipy).

The weights follow Bryson's rule (`LqrWeights`): Q = diag(1/θ_max², 1/θ̇_max², 0, …),
R = 1/C_max² with C_max = both wheels' torque limit. At 200 Hz with one period of delay and
the nominal 90 kg body at L = 0.85 m this gives K ≈ [−7534, −514, 0.394] on (θ [rad],
θ̇ [rad/s], u_{k−1} [N·m]): C_θ ≈ 7534 θ + 514 θ̇ − 0.394 u_{k−1}. The third gain is on the
torque in flight, not on the speed: (23) has no x or ẋ in it (the paper's pitch model is
decoupled from the forward motion), and the rider closes the speed loop with their lean.

The pitch model has no forward state, the yaw is the paper's PD (30)–(34), and decoupling and
saturation are the master's, as for the backstepping law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.design_model import PendulumParams, check_positive, g_of, pitch_coefficients

# The Riccati recursion converges geometrically at the closed loop's slowest pole squared
# (≈ 0.87² per step at 200 Hz): this many steps reaches any rate the scenario allows.
RICCATI_MAX_STEPS = 200_000
RICCATI_TOLERANCE = 1e-11  # relative change of P between steps


@dataclass(frozen=True)
class LqrWeights:
    """Bryson's rule: each state's cost is 1/(the most of it one would tolerate)², and the
    input's 1/C_max². θ_max = 1° and θ̇_max = 20 °/s are what a rider would call a wobble;
    C_max is the two wheels' torque limit (given by the master, not here)."""

    theta_max_rad: float = math.radians(1.0)
    theta_dot_max_rad_s: float = math.radians(20.0)

    def __post_init__(self) -> None:
        check_positive(
            "LqrWeights",
            theta_max_rad=self.theta_max_rad,
            theta_dot_max_rad_s=self.theta_dot_max_rad_s,
        )


def linear_pitch(design: PendulumParams) -> tuple[float, float]:
    """(a, b) of θ̈ = a θ + b C_θ: eq. (23) linearised at θ = θ̇ = 0.

    B1 = 0.75 g S sin θ / L − … θ̇² has ∂B1/∂θ = 0.75 g S / L there; A and C1 are taken at 0.
    """
    k = pitch_coefficients(design, 0.0, 0.0)
    S = 2.0 * design.M_W + design.M_B
    return 0.75 * design.g * S / (design.L * k.A), k.C1 / k.A


def discretise(a: float, b: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) of θ̈ = a θ + b u held over dt (zero-order hold), exactly: with p = √a,
    Φ = [[cosh pT, sinh pT / p], [p sinh pT, cosh pT]], Γ = b [(cosh pT − 1)/a, sinh pT / p]."""
    check_positive("discretise", a=a, dt=dt)
    p = math.sqrt(a)
    ch, sh = math.cosh(p * dt), math.sinh(p * dt)
    phi = np.array([[ch, sh / p], [p * sh, ch]])
    gamma = b * np.array([[(ch - 1.0) / a], [sh / p]])
    return phi, gamma


def augment(
    phi: np.ndarray, gamma: np.ndarray, delay_periods: int
) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) of z_{k+1} = F z_k + G u_k with z = (θ, θ̇, u_{k−N}, …, u_{k−1}).

    With N = 0 the torque acts in the period it is computed: F = Φ, G = Γ."""
    if not isinstance(delay_periods, int) or isinstance(delay_periods, bool) or delay_periods < 0:
        raise ValueError(f"delay_periods must be a whole number >= 0, got {delay_periods!r}")
    n = delay_periods
    if n == 0:
        return phi.copy(), gamma.copy()
    F = np.zeros((2 + n, 2 + n))
    F[:2, :2] = phi
    F[:2, 2:3] = gamma  # the oldest torque in flight is the one applied now
    for i in range(n - 1):
        F[2 + i, 3 + i] = 1.0  # each torque in flight moves one period closer
    G = np.zeros((2 + n, 1))
    G[-1, 0] = 1.0  # the torque computed now is the newest in flight
    return F, G


def solve_dare(F: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """P of P = Q + Fᵀ P F − Fᵀ P G (R + Gᵀ P G)⁻¹ Gᵀ P F, by iterating the recursion from
    P = Q until it stops moving (it converges for (F, G) stabilisable and (F, √Q) detectable:
    here the unstable pitch mode is controllable and weighted, the delay states nilpotent)."""
    P = Q.copy()
    for _ in range(RICCATI_MAX_STEPS):
        PG = P @ G
        gain = np.linalg.solve(R + G.T @ PG, PG.T @ F)
        nxt = Q + F.T @ P @ F - F.T @ PG @ gain
        nxt = 0.5 * (nxt + nxt.T)  # keep it symmetric against rounding
        if np.max(np.abs(nxt - P)) <= RICCATI_TOLERANCE * max(1.0, float(np.max(np.abs(nxt)))):
            return nxt
        P = nxt
    raise ValueError(
        f"the Riccati recursion did not converge in {RICCATI_MAX_STEPS} steps: "
        "is the rate or the delay outside what the scenario allows?"
    )


def dare_residual(
    F: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray
) -> float:
    """max |Q + Fᵀ P F − Fᵀ P G (R + Gᵀ P G)⁻¹ Gᵀ P F − P| / max |P|: 0 for the DARE's P."""
    PG = P @ G
    rhs = Q + F.T @ P @ F - F.T @ PG @ np.linalg.solve(R + G.T @ PG, PG.T @ F)
    return float(np.max(np.abs(rhs - P)) / np.max(np.abs(P)))


@dataclass(frozen=True)
class LqrDesign:
    """What `design_lqr` worked out: the augmented system, its weights, P and K (u = −K z)."""

    F: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    K: np.ndarray  # shape (2 + N,)

    def closed_loop_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.F - self.G @ self.K[np.newaxis, :])


def design_lqr(
    design: PendulumParams,
    rate_hz: float,
    delay_periods: int,
    torque_limit_nm: float,
    weights: LqrWeights | None = None,
) -> LqrDesign:
    """The LQR of the design model at `rate_hz` with `delay_periods` of delay;
    C_max = 2 × torque_limit_nm (both wheels)."""
    check_positive("design_lqr", rate_hz=rate_hz, torque_limit_nm=torque_limit_nm)
    w = weights if weights is not None else LqrWeights()
    a, b = linear_pitch(design)
    F, G = augment(*discretise(a, b, 1.0 / rate_hz), delay_periods)
    Q = np.zeros_like(F)
    Q[0, 0] = 1.0 / w.theta_max_rad**2
    Q[1, 1] = 1.0 / w.theta_dot_max_rad_s**2
    R = np.array([[1.0 / (2.0 * torque_limit_nm) ** 2]])
    P = solve_dare(F, G, Q, R)
    K = np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F)[0]
    return LqrDesign(F=F, G=G, Q=Q, R=R, P=P, K=K)


class DelayedLQR:
    """u_k = −K (θ̂, θ̇̂, u_{k−N}, …, u_{k−1}), one control period per `step`.

    The torques in flight are the ones sent, clipped to what both wheels can give (±2 C_max):
    beyond it the wheels apply less, and the state should say so. No adaptation: ĝ, τ̂ report
    the nominal model the gains were computed from (g(0) and τ(0) = 0), constant.
    """

    def __init__(
        self,
        design: PendulumParams,
        rate_hz: float,
        delay_periods: int,
        torque_limit_nm: float,
        weights: LqrWeights | None = None,
    ) -> None:
        self.lqr = design_lqr(design, rate_hz, delay_periods, torque_limit_nm, weights)
        self._K = [float(k) for k in self.lqr.K]
        self._limit = 2.0 * torque_limit_nm
        self._in_flight = [0.0] * delay_periods  # oldest first
        self._ghat = g_of(design, 0.0)

    @property
    def K(self) -> np.ndarray:
        return self.lqr.K.copy()

    def step(self, theta: float, theta_dot: float, saturated_last: bool) -> float:
        """(θ̂, θ̇̂) in, C_θ [N·m, both wheels together] out. `saturated_last` is not needed:
        the torques in flight are clipped to what the wheels can give."""
        for name, value in (("theta", theta), ("theta_dot", theta_dot)):
            if not math.isfinite(value):
                raise ValueError(f"DelayedLQR.step: {name} must be finite, got {value!r}")
        K = self._K
        u = -(K[0] * theta + K[1] * theta_dot)
        for k, past in zip(K[2:], self._in_flight, strict=True):
            u -= k * past
        if self._in_flight:
            self._in_flight.pop(0)
            self._in_flight.append(max(-self._limit, min(self._limit, u)))
        return u

    @property
    def ghat(self) -> float:
        return self._ghat

    @property
    def tauhat(self) -> float:
        return 0.0
