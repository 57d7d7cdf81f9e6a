"""The true g, τ and h of the balance law's design model (35), for the plant itself.

Eq. (35) writes the pitch dynamics as g(x1) ẋ2 = C_θ − h(x1, x2): the tilt acceleration is
affine in the wheel torque C_θ = C_L + C_R, θ̈ = (C_θ − h) / g. Both plant models are
affine in C_θ too, so for the plant in use, in a given state with the period's push,
rider's lean and friction,

    g = 1 / (∂θ̈/∂C_θ),     τ = h / g = −θ̈ at C_θ = 0 (eq. 51),     h = g τ.

These are what ĝ, τ̂ and ĥ would learn if they learned the plant. For the `paper` model
with no push, lean or friction they are exactly eqs. (35) and (51) with the true vehicle
(`firmware.design_model.g_of`, `tau_of`); the `rigorous` model also counts the wheels'
spin inertia, so its torque-to-tilt gain, and g, differ from the paper's by some 20 %;
and a push, the rider's lean and the friction all enter h, as everything that is not the
wheel torque does in (35).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from plant.dynamics import THETA_DOT, Inputs, PlantModel

# Both models are exactly affine in C_θ, so any probe gives the slope; a large one keeps
# the difference of two tilt accelerations well above their rounding.
PROBE_TORQUE_NM = 100.0


class BalanceTruth(NamedTuple):
    g: float  # [kg·m²]
    tau: float  # [rad/s²]
    h: float  # [N·m]


def balance_truth(
    model: PlantModel,
    state: Sequence[float],
    push_force_n: float = 0.0,
    push_height_m: float = 0.0,
    lean_rad: float = 0.0,
) -> BalanceTruth:
    """g, τ, h of eq. (35) for `model` in `state` (x, θ, δ, ẋ, θ̇, δ̇)."""
    y = [float(v) for v in state]
    half = 0.5 * PROBE_TORQUE_NM

    def tilt_acceleration(torque_each_nm: float) -> float:
        inputs = Inputs(
            torque_left_nm=torque_each_nm,
            torque_right_nm=torque_each_nm,
            push_force_n=push_force_n,
            push_height_m=push_height_m,
            lean_rad=lean_rad,
        )
        return model.rates(y, inputs)[THETA_DOT]  # d(θ̇)/dt

    free = tilt_acceleration(0.0)
    g = PROBE_TORQUE_NM / (tilt_acceleration(half) - free)
    tau = -free
    return BalanceTruth(g=g, tau=tau, h=g * tau)
