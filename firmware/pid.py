"""A baseline balance law: the cascaded PID of hobby balancers (Balanduino, hoverboard firmware).

Two loops, as those firmwares have them:

* the speed loop (outer, slow) turns the wheels' speed into a tilt reference,
  θ_ref = clip(−K_v v̄, ±θ_ref_max), v̄ the axle speed low-passed over τ_v (Balanduino:
  ``restAngle -= wheelVelocity / velocityScaleMove``, clipped to ±10°): to stop a scooter that
  rolls forward the body must first lean back;
* the angle loop (inner, fast) is a PID on the filtered tilt, its D on the filtered gyro rate
  (derivative on the measurement: a step of θ_ref gives no kick),

      C_θ = K_p (θ̂ − θ_ref) + K_i ∫ (θ̂ − θ_ref) dt + K_d θ̇̂,

  all gains positive (the sign of b = C1/A < 0 is folded in: a positive torque pitches the
  body back). The integral is frozen in a period after one whose torque was clipped and held
  within ±integral_limit (Balanduino clamps its iTerm the same way).

The tuning rule (`pid_gains_for`), from the design model linearised at θ = 0
(θ̈ = a θ + b C_θ, `firmware.lqr.linear_pitch`; the unstable pole p = √a ≈ 5.05 rad/s for the
nominal 90 kg body at L = 0.85 m) and the loop's delay T_d (`firmware.backstepping.loop_delay`:
(N + ½)/rate + 1.5 ms, 9 ms at 200 Hz with one period):

    ω_c = DELAY_PHASE_AT_CROSSOVER_RAD / T_d     the delay takes 0.5 rad (29°) at crossover
    z   = ω_c / LEAD_RATIO                       the PD's zero, 71.6° of lead at ω_c
    K_d = (ω_c² + a) / (|b| √(ω_c² + z²))        |L(jω_c)| = 1 for L = |b|(K_p + K_d s)/(s² − a)
    K_p = z K_d,   K_i = K_p z / INTEGRAL_RATIO  the integral's zero a decade below the PD's
    K_v = (p · SPEED_BANDWIDTH_FRACTION) / G_x   the speed loop at a fifth of the unstable pole,
                                                 G_x = d ẍ / d θ of (23)–(24) with θ held
    τ_v = SPEED_FILTER_MARGIN · K_v · β          β = C2/|C1|: ẍ per θ̈ when a torque acts

so the angle loop keeps ≈ 71.6° − 28.6° − 1.9° ≈ 41° of phase margin. With the angle loop
closed, the axle speed follows the tilt as v ≈ (G_x − β s²) θ / s: a right-half-plane zero at
√(G_x/β) ≈ 2.7 rad/s (to lean forward the wheels first run back), so the speed loop must stay
well below it, and above it the loop is K_v β s, a differentiator with a sign flip: unfiltered it
rings (a ±5° limit cycle at ≈ 9 rad/s was found with τ_v = 0.1 s). The filter holds that
high-frequency gain K_v β / τ_v at 1/SPEED_FILTER_MARGIN (12 dB of gain margin), leaving ≈ 60° of
phase margin at the speed loop's crossover. At 200 Hz with one period of delay: ω_c = 55.6 rad/s,
z = 18.5 rad/s, K_p ≈ 6180 N·m/rad, K_d ≈ 334 N·m·s/rad, K_i ≈ 11 450 N·m/(rad·s),
K_v ≈ 0.131 rad per m/s (7.5° per m/s), τ_v ≈ 0.55 s.

A rider closes the speed loop too, with their lean (plant.rider): the two add up, and the
rider's own integral takes what the controller's speed loop holds against a target speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.backstepping import loop_delay
from firmware.design_model import PendulumParams, check_positive, g_of, pitch_coefficients
from firmware.lqr import linear_pitch

DELAY_PHASE_AT_CROSSOVER_RAD = 0.5  # the robust backstepping's budget, 1.4 · 0.36 rad
LEAD_RATIO = 3.0
INTEGRAL_RATIO = 10.0
SPEED_BANDWIDTH_FRACTION = 0.2
SPEED_FILTER_MARGIN = 4.0


@dataclass(frozen=True)
class PidGains:
    """The cascaded PID's gains: angle loop K_p [N·m/rad], K_i [N·m/(rad·s)], K_d
    [N·m·s/rad]; speed loop K_v [rad per m/s] with its filter τ_v [s]; limits."""

    kp: float
    ki: float
    kd: float
    kv: float
    speed_filter_s: float
    max_tilt_ref_rad: float = math.radians(5.0)  # half Balanduino's ±10°: a rider stands on it
    integral_limit_nm: float = 40.0  # a quarter of both wheels' 160 N·m

    def __post_init__(self) -> None:
        check_positive(
            "PidGains",
            kp=self.kp,
            kd=self.kd,
            speed_filter_s=self.speed_filter_s,
            max_tilt_ref_rad=self.max_tilt_ref_rad,
        )
        for name in ("ki", "kv", "integral_limit_nm"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0:
                raise ValueError(f"PidGains.{name} must be a finite number >= 0, got {value!r}")


def tilt_to_acceleration(design: PendulumParams) -> float:
    """G_x = dẍ/dθ [m/s² per rad] with the tilt held (θ̈ = 0 in (23): C_θ = −B1/C1, then
    (24)), at θ = 0: how fast a leaning body makes the scooter speed up (≈ 7.7 nominal)."""
    k = pitch_coefficients(design, 0.0, 0.0)
    S = 2.0 * design.M_W + design.M_B
    lever = design.M_W * design.R + design.M_B * design.L
    dB1 = 0.75 * design.g * S / design.L  # ∂B1/∂θ at 0
    dB2 = -0.75 * design.g * lever / design.L  # ∂B2/∂θ at 0
    return (dB2 + k.C2 * (-dB1 / k.C1)) / k.A


def torque_path_ratio(design: PendulumParams) -> float:
    """β = C2/|C1| of (23)–(24) at θ = 0 [m/rad]: how far the axle accelerates per unit of
    pitch acceleration that a torque gives (≈ 1.05 nominal)."""
    k = pitch_coefficients(design, 0.0, 0.0)
    return k.C2 / abs(k.C1)


def pid_gains_for(design: PendulumParams, rate_hz: float, delay_periods: int) -> PidGains:
    """The rule of the module docstring, for this rate and delay."""
    a, b = linear_pitch(design)
    t_d = loop_delay(rate_hz, delay_periods)
    w_c = DELAY_PHASE_AT_CROSSOVER_RAD / t_d
    z = w_c / LEAD_RATIO
    kd = (w_c * w_c + a) / (abs(b) * math.hypot(w_c, z))
    kp = z * kd
    w_v = SPEED_BANDWIDTH_FRACTION * math.sqrt(a)
    kv = w_v / tilt_to_acceleration(design)
    return PidGains(
        kp=kp,
        ki=kp * z / INTEGRAL_RATIO,
        kd=kd,
        kv=kv,
        speed_filter_s=SPEED_FILTER_MARGIN * kv * torque_path_ratio(design),
    )


class CascadedPID:
    """The two loops of the module docstring, one control period per `step`.

    No adaptation: ĝ, τ̂ report the nominal model the gains were computed from (g(0) and
    τ(0) = 0), constant.
    """

    def __init__(self, design: PendulumParams, gains: PidGains, dt: float) -> None:
        check_positive("CascadedPID", dt=dt)
        self.gains = gains
        self.dt = dt
        self._speed = 0.0
        self._integral = 0.0  # ∫ (θ̂ − θ_ref) dt
        self._theta_ref = 0.0
        self._ghat = g_of(design, 0.0)

    def step(self, theta: float, theta_dot: float, saturated_last: bool, speed_mps: float) -> float:
        """(θ̂, θ̇̂, axle speed over ground) in, C_θ [N·m, both wheels together] out."""
        for name, value in (("theta", theta), ("theta_dot", theta_dot), ("speed_mps", speed_mps)):
            if not math.isfinite(value):
                raise ValueError(f"CascadedPID.step: {name} must be finite, got {value!r}")
        g, dt = self.gains, self.dt
        self._speed += (speed_mps - self._speed) * dt / (g.speed_filter_s + dt)
        ref = -g.kv * self._speed
        self._theta_ref = max(-g.max_tilt_ref_rad, min(g.max_tilt_ref_rad, ref))
        error = theta - self._theta_ref
        if not saturated_last and g.ki > 0.0:
            cap = g.integral_limit_nm / g.ki
            self._integral = max(-cap, min(cap, self._integral + error * dt))
        return g.kp * error + g.ki * self._integral + g.kd * theta_dot

    @property
    def theta_ref(self) -> float:
        """The speed loop's tilt reference of the last step [rad]."""
        return self._theta_ref

    @property
    def ghat(self) -> float:
        return self._ghat

    @property
    def tauhat(self) -> float:
        return 0.0
