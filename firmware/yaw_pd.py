"""The turning controller of Section 3.1: a PD on the yaw δ, eqs. (31)–(34).

The yaw model (30) is δ̈ = C3 C_δ with C3 = 6 / ((9 M_W + M_B) R D) and C_δ = C_L − C_R.
The PD

    C_δ = K_p (δ_ref − δ) + K_d (δ̇_ref − δ̇)                   (34)
    K_p = ω_n² / C3,   K_d = 2 ε ω_n / C3                        (33)

makes the tracking error e_δ = δ_ref − δ obey ë_δ + 2 ε ω_n ė_δ + ω_n² e_δ = δ̈_ref (31), (32):
poles at the roots of s² + 2 ε ω_n s + ω_n². The paper has δ_ref = 0 and ε = 1, ω_n = 10;
the reference is added (README, "Reading the paper") so the handlebar can ask for a turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.design_model import PendulumParams, check_positive, yaw_gain_C3


@dataclass(frozen=True)
class YawPDParams:
    """ε (damping ratio, > 0) and ω_n (natural frequency, rad/s, > 0) of eq. (32)."""

    epsilon: float = 1.0
    omega_n: float = 10.0

    def __post_init__(self) -> None:
        check_positive("YawPDParams", epsilon=self.epsilon, omega_n=self.omega_n)


class YawPD:
    """C_δ of eq. (34) with the gains of eq. (33) from the nominal design's C3."""

    def __init__(self, design: PendulumParams, params: YawPDParams | None = None) -> None:
        self.params = params if params is not None else YawPDParams()
        self.C3 = yaw_gain_C3(design)  # (30)
        self.K_p = self.params.omega_n**2 / self.C3  # (33)
        self.K_d = 2.0 * self.params.epsilon * self.params.omega_n / self.C3  # (33)

    def step(self, delta_ref: float, delta_dot_ref: float, delta: float, delta_dot: float) -> float:
        """C_δ = K_p (δ_ref − δ) + K_d (δ̇_ref − δ̇)  (34) [N·m, left minus right]."""
        for name, value in (
            ("delta_ref", delta_ref),
            ("delta_dot_ref", delta_dot_ref),
            ("delta", delta),
            ("delta_dot", delta_dot),
        ):
            if not math.isfinite(value):
                raise ValueError(f"YawPD.step: {name} must be finite, got {value!r}")
        return self.K_p * (delta_ref - delta) + self.K_d * (delta_dot_ref - delta_dot)
