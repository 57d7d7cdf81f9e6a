"""The rider: leans to ride at a target speed, turns the handlebar to follow a turn profile.

The paper's rider goes forward and backward "by shifting their body" (Section 1): with the
platform held level by the balance loop, a forward lean moves the centre of gravity ahead
of the axle, and the controller must accelerate to hold the platform up. A real rider
closes the speed loop with their body; this is that loop, a PI on the speed error with a
feed-forward of the lean a given acceleration needs, limited in angle and in rate as a
person is. The turn is the handlebar: the angle the master reads as a yaw-rate demand,
with a slow human correction on the yaw rate felt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.board_config import TurnDemandScale
from firmware.design_model import check_positive
from plant.params import VehicleParams


@dataclass(frozen=True)
class RiderParams:
    speed_gain_rad_per_mps: float = 0.08  # lean per m/s of speed error
    speed_integral_rad_per_m: float = 0.02
    max_lean_rad: float = math.radians(12.0)
    max_lean_rate_rad_s: float = math.radians(25.0)
    max_handlebar_rad: float = math.radians(20.0)
    turn_correction_s: float = 0.5  # handlebar correction on the felt yaw-rate error

    def __post_init__(self) -> None:
        check_positive(
            "rider",
            speed_gain_rad_per_mps=self.speed_gain_rad_per_mps,
            speed_integral_rad_per_m=self.speed_integral_rad_per_m,
            max_lean_rad=self.max_lean_rad,
            max_lean_rate_rad_s=self.max_lean_rate_rad_s,
            max_handlebar_rad=self.max_handlebar_rad,
            turn_correction_s=self.turn_correction_s,
        )


class Rider:
    def __init__(
        self,
        vehicle: VehicleParams,
        turn: TurnDemandScale,
        params: RiderParams | None = None,
    ) -> None:
        self.params = params or RiderParams()
        self.turn = turn
        v = vehicle
        m_x = v.body_mass_kg + 2.0 * v.wheel_mass_kg + 2.0 * v.J_W / v.wheel_radius_m**2
        m_l = v.body_mass_kg * v.body_cog_height_m
        # Steady lean for an acceleration a with the platform level: the gravity moment
        # M_B g L λ must equal what the wheels need to accelerate (R m_x + M_B L) a.
        self._lean_per_accel = (v.wheel_radius_m * m_x + m_l) / (m_l * v.gravity_mps2)
        self.lean_rad = 0.0
        self.handlebar_rad = 0.0
        self._speed_integral = 0.0
        self._turn_integral = 0.0

    def step(
        self,
        dt: float,
        speed_mps: float,
        target_mps: float,
        target_accel_mps2: float,
        yaw_rate: float,
        target_yaw_rate: float,
    ) -> None:
        p = self.params
        err = target_mps - speed_mps
        self._speed_integral += err * dt
        cap = p.max_lean_rad / p.speed_integral_rad_per_m
        self._speed_integral = max(-cap, min(cap, self._speed_integral))
        want = (
            self._lean_per_accel * target_accel_mps2
            + p.speed_gain_rad_per_mps * err
            + p.speed_integral_rad_per_m * self._speed_integral
        )
        want = max(-p.max_lean_rad, min(p.max_lean_rad, want))
        step = p.max_lean_rate_rad_s * dt
        self.lean_rad += max(-step, min(step, want - self.lean_rad))

        # The integral of the yaw-rate error is the heading the rider has lost: steer it back.
        self._turn_integral += (target_yaw_rate - yaw_rate) * dt
        demand = target_yaw_rate + self._turn_integral / p.turn_correction_s
        bar = demand / self.turn.yaw_rate_per_rad
        self.handlebar_rad = max(-p.max_handlebar_rad, min(p.max_handlebar_rad, bar))
