"""Decoupling of Section 3.3 (Figure 4): the two controllers' torques to the two wheels.

C_θ = C_L + C_R and C_δ = C_L − C_R (Section 2), so

    C_L = (C_θ + C_δ) / 2,   C_R = (C_θ − C_δ) / 2,

and each wheel's torque is then saturated to the motor's limit, ±C_max, as Figure 4 does.
After saturation the sums no longer hold; `saturated` tells the adaptation (the robust
backstepping freezes on it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.design_model import check_positive


@dataclass(frozen=True)
class WheelTorques:
    left_nm: float
    right_nm: float
    saturated: bool  # either wheel was clipped


def _clip(value: float, limit: float) -> tuple[float, bool]:
    if value > limit:
        return limit, True
    if value < -limit:
        return -limit, True
    return value, False


def decouple(C_theta: float, C_delta: float, limit_nm: float) -> WheelTorques:
    """C_L = (C_θ + C_δ)/2, C_R = (C_θ − C_δ)/2, each then clipped to ±limit_nm."""
    check_positive("decouple", limit_nm=limit_nm)
    for name, value in (("C_theta", C_theta), ("C_delta", C_delta)):
        if not math.isfinite(value):
            raise ValueError(f"decouple: {name} must be finite, got {value!r}")
    left, sat_left = _clip(0.5 * (C_theta + C_delta), limit_nm)
    right, sat_right = _clip(0.5 * (C_theta - C_delta), limit_nm)
    return WheelTorques(left_nm=left, right_nm=right, saturated=sat_left or sat_right)
