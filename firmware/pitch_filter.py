"""The pitch estimator of Section 4: accelerometer + gyro fused by a Kalman filter.

This is the tilt filter every balancing robot uses (TKJ Electronics' ``KalmanFilter``), on
filterpy's :class:`~filterpy.kalman.KalmanFilter`:

    x = [θ, b]ᵀ                 pitch angle [rad] and the gyro's bias [rad/s]
    u = ω_y                     the gyro's pitch rate [rad/s]  (it reads θ̇ + b + noise)
    z = θ_acc                   the tilt seen by the accelerometer [rad], see `accel_tilt`

    x⁻ = F x + B u,   F = [[1, −dt], [0, 1]],   B = [[dt], [0]]     θ ← θ + (ω_y − b) dt
    P⁻ = F P Fᵀ + Q,  Q = diag(Q_angle, Q_bias) · dt                  (TKJ scales Q by dt)
    z  = H x + v,     H = [[1, 0]],  R = [[R_measure]]

The rate handed on to the controller is θ̇̂ = ω_y − b̂ with the bias after the update.

Units. TKJ's defaults (Q_angle 0.001, Q_bias 0.003, R_measure 0.03) are tuned for angles
in degrees and rates in °/s. A variance scales with the square of the unit, so in radians
each is multiplied by (π/180)²; the filter's gains K = P Hᵀ (H P Hᵀ + R)⁻¹ depend only on
the ratios Q/R, so converting all three by the same factor gives exactly TKJ's filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from firmware.board_config import STANDARD_GRAVITY
from firmware.design_model import check_positive

# A variance in deg² (or (°/s)²) times this is the same variance in rad² (or (rad/s)²).
DEG2_TO_RAD2 = (math.pi / 180.0) ** 2


@dataclass(frozen=True)
class PitchFilterParams:
    """Tunings in TKJ's units (degrees); `*_rad` properties give them in radians.

    q_angle   process noise of the angle [deg²/s] (TKJ's Q_angle; multiplied by dt per step)
    q_bias    process noise of the bias [(deg/s)²/s] (TKJ's Q_bias; multiplied by dt per step)
    r_measure variance of the accelerometer angle [deg²] (TKJ's R_measure; not scaled by dt)
    p0_angle  initial variance of the angle [deg²]
    p0_bias   initial variance of the bias [(deg/s)²]

    TKJ starts from P = 0 after ``setAngle``; a non-zero P0 lets the filter learn the bias
    from its first samples instead of waiting for Q_bias to open the covariance up.
    """

    q_angle: float = 0.001
    q_bias: float = 0.003
    r_measure: float = 0.03
    p0_angle: float = 1.0
    p0_bias: float = 1.0

    def __post_init__(self) -> None:
        check_positive(
            "PitchFilterParams",
            q_angle=self.q_angle,
            q_bias=self.q_bias,
            r_measure=self.r_measure,
            p0_angle=self.p0_angle,
            p0_bias=self.p0_bias,
        )

    @property
    def q_angle_rad(self) -> float:
        return self.q_angle * DEG2_TO_RAD2

    @property
    def q_bias_rad(self) -> float:
        return self.q_bias * DEG2_TO_RAD2

    @property
    def r_measure_rad(self) -> float:
        return self.r_measure * DEG2_TO_RAD2


class PitchFilter:
    """Kalman filter on x = [θ, b] (see the module docstring for x, P, F, B, H, Q, R)."""

    def __init__(self, params: PitchFilterParams | None = None, dt: float = 0.005) -> None:
        check_positive("PitchFilter", dt=dt)
        self.params = params if params is not None else PitchFilterParams()
        self.dt = dt
        p = self.params
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F = np.array([[1.0, -dt], [0.0, 1.0]])
        kf.B = np.array([[dt], [0.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.Q = np.diag([p.q_angle_rad, p.q_bias_rad]) * dt
        kf.R = np.array([[p.r_measure_rad]])
        self._kf = kf
        self._rate = 0.0
        self.reset(0.0)

    def reset(self, angle: float, bias: float = 0.0) -> None:
        """Start again from θ̂ = angle, b̂ = bias, with the initial covariance P0."""
        p = self.params
        self._kf.x = np.array([[float(angle)], [float(bias)]])
        self._kf.P = np.diag([p.p0_angle, p.p0_bias]) * DEG2_TO_RAD2
        self._rate = 0.0

    def update(self, gyro_rate_rad_s: float, accel_angle_rad: float) -> tuple[float, float]:
        """One period: predict with the gyro, correct with the accelerometer angle.

        Returns (θ̂, θ̇̂ = ω_y − b̂) in rad and rad/s.
        """
        if not (math.isfinite(gyro_rate_rad_s) and math.isfinite(accel_angle_rad)):
            # A NaN would poison P for ever; the caller decides what a bad sample means.
            raise ValueError(
                f"PitchFilter.update needs finite samples, got gyro={gyro_rate_rad_s!r}, "
                f"accel angle={accel_angle_rad!r}"
            )
        self._kf.predict(u=np.array([[gyro_rate_rad_s]]))
        self._kf.update(np.array([[accel_angle_rad]]))
        self._rate = gyro_rate_rad_s - self.bias
        return self.angle, self._rate

    @property
    def angle(self) -> float:
        """θ̂ [rad]."""
        return float(self._kf.x[0, 0])

    @property
    def bias(self) -> float:
        """b̂ [rad/s]."""
        return float(self._kf.x[1, 0])

    @property
    def rate(self) -> float:
        """θ̇̂ = ω_y − b̂ of the last update [rad/s]."""
        return self._rate

    @property
    def P(self) -> np.ndarray:
        """The state covariance (a copy) [rad², rad²/s, (rad/s)²]."""
        return self._kf.P.copy()


def accel_tilt(
    f_x: float, f_z: float, forward_accel_mps2: float = 0.0, g: float = STANDARD_GRAVITY
) -> float:
    """The pitch θ seen by the accelerometer, compensated for the vehicle's own acceleration.

    The accelerometer measures the specific force f = a − g⃗ in the platform's axes (x
    forward, z up). With the vehicle accelerating forward at a and tilted forward by θ,
    the world's specific force (a, g) appears rotated by −θ:

        f_x = a cos θ − g sin θ
        f_z = a sin θ + g cos θ      (≈: the pitch's own tangential and centripetal terms
                                      at the IMU are left out)

    Writing (a, g) = r (sin β, cos β) with β = atan2(a, g) gives f_x = r sin(β − θ),
    f_z = r cos(β − θ), hence the exact closed form

        θ = atan2(a, g) − atan2(f_x, f_z).

    With a = 0 this is the usual θ = −atan2(f_x, f_z). Only the direction of f is used, so
    an accelerometer scale error does not bias the angle. Without the compensation, the
    angle is off by atan2(a, g) ≈ a/g rad — 0.1 m/s² of acceleration already looks like
    0.6° of lean. The master knows a from the wheel odometry.
    """
    for name, value in (("f_x", f_x), ("f_z", f_z), ("forward_accel_mps2", forward_accel_mps2)):
        if not math.isfinite(value):
            raise ValueError(f"accel_tilt: {name} must be finite, got {value!r}")
    check_positive("accel_tilt", g=g)
    return math.atan2(forward_accel_mps2, g) - math.atan2(f_x, f_z)
