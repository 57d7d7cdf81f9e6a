"""The paper's model of the scooter (Section 2), as the controller designer sees it.

Eqs. (23), (24) and (30), with the corrections recorded by re-deriving them from (18) and
(22) (see the README, "Reading the paper"):

    A θ̈  = B1 + C1 C_θ          (23)   -- the printed "B1 θ̇²" counts θ̇² twice
    A ẍ  = B2 + C2 C_θ          (24)   -- the printed minus sign contradicts (22)
    δ̈   = C3 C_δ                (30)

with s = sin θ, c = cos θ, S = 2 M_W + M_B and C_θ = C_L + C_R, C_δ = C_L − C_R.

The backstepping law (35) rewrites (23) as g(x1) ẋ2 = C_θ − h(x1, x2) with g = A/C1 < 0
and h = −B1/C1, so τ = h/g = −B1/A. The firmware uses these with nominal parameters to
start its estimates ĝ(0), τ̂(0); the plant's `paper` model uses them with the true ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def check_positive(owner: str, **fields: float) -> None:
    """Reject non-positive, NaN or infinite values, naming the offending field."""
    for name, value in fields.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
        if not math.isfinite(value) or value <= 0.0:
            raise ValueError(f"{owner}.{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class PendulumParams:
    """The symbols of Table 1. M_B and L are blank in the paper: they are the uncertain ones."""

    M_W: float = 7.0  # mass of one wheel [kg]
    M_B: float = 90.0  # mass of the body: 20 kg platform + 70 kg rider [kg]
    R: float = 0.2  # wheel radius [m]
    L: float = 0.85  # height of the body's centre of gravity above the axle [m]
    D: float = 0.6  # track: distance between the wheels' contact patches [m]
    g: float = 9.8  # gravity [m/s²]

    def __post_init__(self) -> None:
        check_positive(
            "PendulumParams", M_W=self.M_W, M_B=self.M_B, R=self.R, L=self.L, D=self.D, g=self.g
        )


@dataclass(frozen=True)
class PitchCoefficients:
    A: float
    B1: float
    C1: float
    B2: float
    C2: float


def pitch_coefficients(p: PendulumParams, theta: float, theta_dot: float) -> PitchCoefficients:
    """A, B1, C1, B2, C2 of eqs. (23)-(24), corrected (B1 and B2 already contain θ̇²)."""
    s, c = math.sin(theta), math.cos(theta)
    S = 2.0 * p.M_W + p.M_B
    lever = p.M_W * p.R + p.M_B * p.L * c
    A = S - 0.75 * lever * c / p.L
    B1 = 0.75 * p.g * S * s / p.L - 0.75 * p.M_B * s * c * theta_dot**2
    C1 = -(0.75 * (1.0 + s * s) * S / (p.M_B * p.L**2) + 0.75 * c / (p.R * p.L))
    B2 = -0.75 * p.g * lever * s / p.L + p.M_B * p.L * s * theta_dot**2
    C2 = 0.75 * lever * (1.0 + s * s) / (p.M_B * p.L**2) + 1.0 / p.R
    return PitchCoefficients(A=A, B1=B1, C1=C1, B2=B2, C2=C2)


def yaw_gain_C3(p: PendulumParams) -> float:
    """C3 of eq. (30): δ̈ = C3 C_δ, C3 = 6 / ((9 M_W + M_B) R D)."""
    return 6.0 / ((9.0 * p.M_W + p.M_B) * p.R * p.D)


def g_of(p: PendulumParams, theta: float) -> float:
    """g(x1) = A / C1 of eq. (35); negative for every admissible body."""
    k = pitch_coefficients(p, theta, 0.0)
    return k.A / k.C1


def h_of(p: PendulumParams, theta: float, theta_dot: float) -> float:
    """h(x1, x2) = −B1 / C1 of eq. (35)."""
    k = pitch_coefficients(p, theta, theta_dot)
    return -k.B1 / k.C1


def tau_of(p: PendulumParams, theta: float, theta_dot: float) -> float:
    """τ = h / g = −B1 / A (eq. 51's definition)."""
    k = pitch_coefficients(p, theta, theta_dot)
    return -k.B1 / k.A
