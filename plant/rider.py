"""The rider: leans to ride at a target speed, turns the handlebar to follow a turn profile.

The paper's rider goes forward and backward "by shifting their body" (Section 1): with the
platform held level by the balance loop, a forward lean moves the centre of gravity ahead
of the axle, and the controller must accelerate to hold the platform up. A real rider
closes the speed loop with their body; this is that loop, limited in angle and in rate as
a person is. The turn is the handlebar: the angle the master reads as a yaw-rate demand,
with a slow human correction on the yaw rate felt.

The speed loop has two parts:

- A plan. The target speed is what the rider wants, not what a lean can give: a stop from
  4 m/s in 1 s needs about 30° of lean, and 12° brakes at about 1.6 m/s². The rider plans
  a speed that follows the target as fast as `plan_lean_fraction` of the lean limits
  allow (acceleration from the angle, its rate of change from the lean rate), and leans
  by the feed-forward that the plan's acceleration needs. Easing out of a hard stop at the
  rate the lean can follow, the rider comes to rest instead of snapping upright late and
  rolling back.
- A PI on the error to the plan, with anti-windup: while the lean falls short of what is
  asked (at its angle or rate limit) the integral does not grow in the direction that
  holds it there (conditional integration), so a push or a slope that the lean cannot
  answer at once is not stored and released as an overshoot afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.board_config import TurnDemandScale
from firmware.design_model import check_positive
from plant.params import VehicleParams

# The lean reached what was asked: only rounding tells them apart (a µrad is far below any
# lean that matters).
_LEAN_MATCH_RAD = 1e-6


@dataclass(frozen=True)
class RiderParams:
    speed_gain_rad_per_mps: float = 0.08  # lean per m/s of error to the plan
    speed_integral_rad_per_m: float = 0.02  # slow offsets: rolling resistance, a slope
    max_lean_rad: float = math.radians(12.0)
    max_lean_rate_rad_s: float = math.radians(25.0)
    # The plan uses this share of the lean limits, keeping the rest for the PI's corrections.
    plan_lean_fraction: float = 0.9
    # How quickly the plan closes on the target once within reach (a first-order approach).
    plan_time_constant_s: float = 0.4
    # The target's acceleration is its slope over this window centred on now: a rider sees
    # a change of pace coming and starts to lean about as long before it as the lean takes.
    anticipation_s: float = 0.25
    max_handlebar_rad: float = math.radians(20.0)
    turn_correction_s: float = 0.5  # handlebar correction on the felt yaw-rate error

    def __post_init__(self) -> None:
        check_positive(
            "rider",
            speed_gain_rad_per_mps=self.speed_gain_rad_per_mps,
            speed_integral_rad_per_m=self.speed_integral_rad_per_m,
            max_lean_rad=self.max_lean_rad,
            max_lean_rate_rad_s=self.max_lean_rate_rad_s,
            plan_lean_fraction=self.plan_lean_fraction,
            plan_time_constant_s=self.plan_time_constant_s,
            anticipation_s=self.anticipation_s,
            max_handlebar_rad=self.max_handlebar_rad,
            turn_correction_s=self.turn_correction_s,
        )
        if self.plan_lean_fraction > 1.0:
            raise ValueError(
                f"rider.plan_lean_fraction must be at most 1 (a share of the lean limits), "
                f"got {self.plan_lean_fraction}"
            )


class Rider:
    def __init__(
        self,
        vehicle: VehicleParams,
        turn: TurnDemandScale,
        params: RiderParams | None = None,
    ) -> None:
        self.params = p = params or RiderParams()
        self.turn = turn
        v = vehicle
        m_x = v.body_mass_kg + 2.0 * v.wheel_mass_kg + 2.0 * v.J_W / v.wheel_radius_m**2
        m_l = v.body_mass_kg * v.body_cog_height_m
        # Steady lean for an acceleration a with the platform level: the gravity moment
        # M_B g L λ must equal what the wheels need to accelerate (R m_x + M_B L) a.
        self.lean_per_accel = (v.wheel_radius_m * m_x + m_l) / (m_l * v.gravity_mps2)
        self.plan_max_accel_mps2 = p.plan_lean_fraction * p.max_lean_rad / self.lean_per_accel
        self.plan_max_jerk_mps3 = p.plan_lean_fraction * p.max_lean_rate_rad_s / self.lean_per_accel
        self.lean_rad = 0.0
        self.handlebar_rad = 0.0
        # What the rider means to do next, within reach: speed and acceleration.
        self.plan_mps = 0.0
        self.plan_accel_mps2 = 0.0
        self._speed_integral = 0.0
        self._turn_integral = 0.0

    def _follow_plan(self, dt: float, target_mps: float, target_accel_mps2: float) -> None:
        """Move the planned speed towards the target within the plan's limits."""
        p = self.params
        a_max, j_max = self.plan_max_accel_mps2, self.plan_max_jerk_mps3
        wanted = target_accel_mps2 + (target_mps - self.plan_mps) / p.plan_time_constant_s
        wanted = max(-a_max, min(a_max, wanted))
        change = j_max * dt
        self.plan_accel_mps2 += max(-change, min(change, wanted - self.plan_accel_mps2))
        self.plan_mps += self.plan_accel_mps2 * dt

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
        self._follow_plan(dt, target_mps, target_accel_mps2)
        err = self.plan_mps - speed_mps
        asked = (
            self.lean_per_accel * self.plan_accel_mps2
            + p.speed_gain_rad_per_mps * err
            + p.speed_integral_rad_per_m * self._speed_integral
        )
        want = max(-p.max_lean_rad, min(p.max_lean_rad, asked))
        step = p.max_lean_rate_rad_s * dt
        self.lean_rad += max(-step, min(step, want - self.lean_rad))
        # Anti-windup: integrate unless the lean fell short of what was asked and the error
        # would ask for still more in the same direction.
        shortfall = asked - self.lean_rad
        if abs(shortfall) <= _LEAN_MATCH_RAD or shortfall * err < 0.0:
            self._speed_integral += err * dt
            cap = p.max_lean_rad / p.speed_integral_rad_per_m
            self._speed_integral = max(-cap, min(cap, self._speed_integral))

        # The integral of the yaw-rate error is the heading the rider has lost: steer it back.
        self._turn_integral += (target_yaw_rate - yaw_rate) * dt
        demand = target_yaw_rate + self._turn_integral / p.turn_correction_s
        bar = demand / self.turn.yaw_rate_per_rad
        self.handlebar_rad = max(-p.max_handlebar_rad, min(p.max_handlebar_rad, bar))
