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
the ratios Q/R, so converting all three by the same factor gives exactly TKJ's filter
(`PitchFilterParams.tkj()`, checked against a transcription of TKJ's code in the tests).

The default R is not TKJ's: see `PitchFilterParams`.

While the torque chatters the instantaneous angle is useless; `TiltWindow` then gives the
filter the tilt of a window in which the chatter's accelerations cancel, as a delayed
measurement (`PitchFilter.update_with_window`).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from firmware.board_config import STANDARD_GRAVITY
from firmware.design_model import check_positive

TKJ_R_MEASURE = 0.03  # [deg²], TKJ Electronics' KalmanFilter default

# A variance in deg² (or (°/s)²) times this is the same variance in rad² (or (rad/s)²).
DEG2_TO_RAD2 = (math.pi / 180.0) ** 2


@dataclass(frozen=True)
class PitchFilterParams:
    """Tunings in TKJ's units (degrees); `*_rad` properties give them in radians.

    q_angle   process noise of the angle [deg²/s] (TKJ's Q_angle; multiplied by dt per step)
    q_bias    process noise of the bias [(deg/s)²/s] (TKJ's Q_bias; multiplied by dt per step)
    r_measure variance of the accelerometer angle [deg²] (TKJ's R_measure; not scaled by dt)
    p0_angle  initial variance of the angle [deg²], or None: the steady state's
    p0_bias   initial variance of the bias [(deg/s)²], or None: the steady state's

    R. TKJ's R_measure = 0.03 deg² (σ 0.17°) is less than the accelerometer's white noise
    alone here (4 mg ⇒ σ 0.23°), and a scooter's accelerometer also feels what the odometry
    compensation of `accel_tilt` misses and the IMU's own pitch acceleration h θ̈ — a
    degree or more while the wheels work. In the closed loop (rigorous plant, robust
    controller, 200 Hz) TKJ's R lets those errors through: the bias estimate ran to 13 °/s,
    the tilt to ±18° with the wheels saturated two thirds of the time. R = 1 deg² (σ = 1°,
    33× TKJ's) says "trust the accelerometer to about a degree": the same runs then hold
    balance with 0.4 % saturation, settle the default push in 0.8 s, find the gyro's bias
    to 0.02 °/s in 8 s (R from 0.3 to 10 deg² all behaved; 0.03 and 30 did not). The cost
    is a slower bias learning (≈ 0.1 °/s left after 3 s, 0.03 °/s after 5 s, against TKJ's
    0.1 °/s after 2 s); the angle's noise falls (σ 0.016° against 0.025°).

    P0. TKJ starts from P = 0 after ``setAngle``, so its bias is learnt only once Q_bias has
    opened the covariance up. A wide P0 (say 1 deg²) is worse in a balancing loop: for the
    first few hundred samples K ≈ 1 and the filter follows every dynamic acceleration the
    accelerometer feels (a closed-loop run fell that way). The default starts at the
    steady-state covariance for the filter's dt, so the filter behaves from its first sample
    as it will for ever (angle gain ≈ 0.0066 per sample at 200 Hz with R = 1 deg²).
    """

    q_angle: float = 0.001
    q_bias: float = 0.003
    r_measure: float = 1.0
    p0_angle: float | None = None
    p0_bias: float | None = None

    def __post_init__(self) -> None:
        check_positive(
            "PitchFilterParams",
            q_angle=self.q_angle,
            q_bias=self.q_bias,
            r_measure=self.r_measure,
        )
        for name in ("p0_angle", "p0_bias"):
            value = getattr(self, name)
            if value is not None and (
                not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0
            ):
                raise ValueError(
                    f"PitchFilterParams.{name} must be None or a finite number >= 0, got {value!r}"
                )

    @classmethod
    def tkj(cls, **overrides: float | None) -> PitchFilterParams:
        """TKJ Electronics' own defaults, R_measure = 0.03 deg² included."""
        return cls(**{"q_angle": 0.001, "q_bias": 0.003, "r_measure": TKJ_R_MEASURE, **overrides})

    @property
    def q_angle_rad(self) -> float:
        return self.q_angle * DEG2_TO_RAD2

    @property
    def q_bias_rad(self) -> float:
        return self.q_bias * DEG2_TO_RAD2

    @property
    def r_measure_rad(self) -> float:
        return self.r_measure * DEG2_TO_RAD2


@dataclass(frozen=True)
class ImuNoise:
    """The IMU's white noise per sample, as its datasheet gives it (MPU-6050 class at the
    master's filter bandwidth): what the firmware may know of its sensors' noise."""

    gyro_noise_dps: float = 0.05
    accel_noise_g: float = 0.004

    def __post_init__(self) -> None:
        check_positive(
            "ImuNoise", gyro_noise_dps=self.gyro_noise_dps, accel_noise_g=self.accel_noise_g
        )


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
        self._P_steady = steady_state_covariance(kf.F, kf.H, kf.Q, kf.R)
        self._rate = 0.0
        self.reset(0.0)

    def reset(self, angle: float, bias: float = 0.0) -> None:
        """Start again from θ̂ = angle, b̂ = bias, with the initial covariance P0."""
        p = self.params
        self._kf.x = np.array([[float(angle)], [float(bias)]])
        P = self._P_steady.copy()
        if p.p0_angle is not None or p.p0_bias is not None:
            # Given values replace the steady state's, with no cross-covariance (TKJ's way).
            given = np.diag(P).copy()
            if p.p0_angle is not None:
                given[0] = p.p0_angle * DEG2_TO_RAD2
            if p.p0_bias is not None:
                given[1] = p.p0_bias * DEG2_TO_RAD2
            P = np.diag(given)
        self._kf.P = P
        self._rate = 0.0

    def update(
        self, gyro_rate_rad_s: float, accel_angle_rad: float, r_scale: float = 1.0
    ) -> tuple[float, float]:
        """One period: predict with the gyro, correct with the accelerometer angle.

        `r_scale` multiplies R for this one sample: the caller's way of saying the
        accelerometer is less trustworthy now (the vehicle is accelerating hard). For a
        sample whose error is not noise at all, see `update_with_window`.
        Returns (θ̂, θ̇̂ = ω_y − b̂) in rad and rad/s.
        """
        if not (math.isfinite(r_scale) and r_scale >= 1.0):
            raise ValueError(f"PitchFilter.update: r_scale must be >= 1, got {r_scale!r}")
        if not (math.isfinite(gyro_rate_rad_s) and math.isfinite(accel_angle_rad)):
            # A NaN would poison P for ever; the caller decides what a bad sample means.
            raise ValueError(
                f"PitchFilter.update needs finite samples, got gyro={gyro_rate_rad_s!r}, "
                f"accel angle={accel_angle_rad!r}"
            )
        self._kf.predict(u=np.array([[gyro_rate_rad_s]]))
        self._kf.update(np.array([[accel_angle_rad]]), R=self._kf.R * r_scale)
        self._rate = gyro_rate_rad_s - self.bias
        return self.angle, self._rate

    def update_with_window(
        self, gyro_rate_rad_s: float, observation: WindowTilt | None
    ) -> tuple[float, float]:
        """One period without the instantaneous accelerometer angle: predict with the gyro,
        and correct with a `WindowTilt` observation when one is ready (see `TiltWindow`);
        without one the gyro alone carries θ̂ and b̂ is held. Returns (θ̂, θ̇̂) as `update`
        does."""
        if not math.isfinite(gyro_rate_rad_s):
            raise ValueError(f"PitchFilter needs a finite gyro rate, got {gyro_rate_rad_s!r}")
        kf = self._kf
        kf.predict(u=np.array([[gyro_rate_rad_s]]))
        if observation is not None:
            # The window's tilt brought to now with the gyro is θ(now) + b·lever: the bias
            # over the time since the window's centre (H = [1, lever] on x = [θ, b]).
            H = np.array([[1.0, observation.bias_lever_s]])
            kf.update(np.array([[observation.tilt_now_rad]]), R=observation.variance_rad2, H=H)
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

    def estimate_noise(self, imu: ImuNoise | None = None) -> tuple[float, float]:
        """(σ_θ̂ [rad], σ_θ̇̂ [rad/s]): the noise the filter leaves on its outputs when the
        gyro and the accelerometer angle carry the IMU's white noise, at rest.

        The filter's steady-state gain K is fixed by its own Q, R; the true error covariance
        for that K solves P = (I − K H)(F P Fᵀ + Q_true)(I − K H)ᵀ + K R_true Kᵀ, with
        Q_true = B σ_ω² Bᵀ (the gyro's noise integrated) and R_true = (σ_a / g)² (the
        accelerometer's noise on a tilt near zero). θ̇̂ = ω − b̂ carries the gyro's noise
        itself (b̂ moves by K_b ≈ 1e-4 of an innovation per period).

        The result depends only on the configuration, so it is computed once per (params,
        dt, imu) and cached: a sweep builds a master per run.
        """
        return _output_noise(self.params, self.dt, imu if imu is not None else ImuNoise())


@functools.lru_cache(maxsize=64)
def _output_noise(params: PitchFilterParams, dt: float, imu: ImuNoise) -> tuple[float, float]:
    """`PitchFilter.estimate_noise` for a configuration (see there)."""
    f = PitchFilter(params, dt)
    kf, P_steady = f._kf, f._P_steady
    sigma_w = math.radians(imu.gyro_noise_dps)
    r_true = (imu.accel_noise_g) ** 2  # [rad²]: σ_a/g with σ_a in g
    prior = kf.F @ P_steady @ kf.F.T + kf.Q
    K = prior @ kf.H.T / (kf.H @ prior @ kf.H.T + kf.R)[0, 0]
    IKH = np.eye(2) - K @ kf.H
    Q_true = kf.B @ kf.B.T * sigma_w**2
    P = np.zeros((2, 2))
    for _ in range(20000):
        P_new = IKH @ (kf.F @ P @ kf.F.T + Q_true) @ IKH.T + K @ K.T * r_true
        if np.max(np.abs(P_new - P)) <= 1e-15 * max(np.max(np.abs(P_new)), 1e-30):
            P = P_new
            break
        P = P_new
    return math.sqrt(P[0, 0]), sigma_w


def steady_state_covariance(
    F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """The a-posteriori P the filter settles to.

    The prior P⁻ solves the filter's discrete algebraic Riccati equation
    P⁻ = F P⁻ Fᵀ − F P⁻ Hᵀ (H P⁻ Hᵀ + R)⁻¹ H P⁻ Fᵀ + Q, found by the structure-preserving
    doubling algorithm (Chu, Fan & Lin 2005) on the dual pair (Fᵀ, Hᵀ): A₀ = Fᵀ,
    G₀ = Hᵀ R⁻¹ H, X₀ = Q; W = (I + G X)⁻¹, A ← A W A, G ← G + A W G Aᵀ, X ← X + Aᵀ X W A.
    It converges quadratically (~11 steps here, where plain iteration of the recursion takes
    ~1300). Then P = P⁻ − P⁻ Hᵀ (H P⁻ Hᵀ + R)⁻¹ H P⁻.
    """
    eye = np.eye(F.shape[0])
    A, G, X = F.T.copy(), H.T @ np.linalg.inv(R) @ H, Q.copy()
    for _ in range(100):
        W = np.linalg.inv(eye + G @ X)
        A, G, X_new = A @ W @ A, G + A @ W @ G @ A.T, X + A.T @ X @ W @ A
        converged = np.max(np.abs(X_new - X)) <= 1e-14 * np.max(np.abs(X_new))
        X = X_new
        if converged:
            break
    else:
        raise RuntimeError("the pitch filter's Riccati equation did not converge")
    K = X @ H.T @ np.linalg.inv(H @ X @ H.T + R)
    P = (eye - K @ H) @ X
    return 0.5 * (P + P.T)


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


@dataclass(frozen=True)
class WindowTilt:
    """A tilt observation from `TiltWindow`: the window's mean tilt brought to now with the
    gyro, and what the filter needs to fuse it."""

    tilt_now_rad: float  # z = θ̄_window + ∫ω dt from the window's centre to now
    bias_lever_s: float  # z = θ(now) + b · lever + noise: the time from the centre to now
    variance_rad2: float  # R of z


class TiltWindow:
    """The tilt from the accelerometer averaged over a window against the odometry's own
    acceleration over the same window, for when the instantaneous angle is useless (a
    chattering torque: the accelerometer then feels tens of m/s² that the odometry's lagging
    d/dt cannot compensate sample by sample).

    The accelerometer on the platform reads f_x = cos θ ẍ + h θ̈ − g sin θ. Weighted by a
    triangle w_j of half-width N periods around a centre c (Σ w_j = 1), the vehicle's part
    is the odometry's second difference of the axle's position p = R (φ_rel + θ):

        Σ w_j ẍ_j ≈ (p_{c+N} − 2 p_c + p_{c−N}) / (N dt)²,

    in which the chatter's accelerations cancel, the position's quantisation is divided by
    (N dt)² and the gyro bias in θ = ∫ω cancels exactly. So g sin θ̄ = that − Σ w_j f_x,j
    and g cos θ̄ ≈ Σ w_j f_z,j; only the direction is used, as in `accel_tilt`. The IMU's own
    h θ̈ term is left out: including it changed the error by < 0.03° (measured). A new
    observation comes every N periods (consecutive triangles share half their samples).

    R: the accelerometer's white noise through the weights, σ_a² Σ w_j², plus the part of
    the chatter the sampling leaves (the motors' current loop moves the torque within a
    period, so a sample per period is not the period's mean): measured as
    `chatter_share` × √(Σ w_j² Δf_x,j²)/g, with Δf_x the sample-to-sample change.
    """

    # What the triangle leaves of the chatter, relative to √(Σ w² Δf_x²)/g: measured 0.01
    # rms (0.05 at most) on the paper's law in `balance`, `ride` and the hard stop at 200 Hz.
    CHATTER_SHARE = 0.02

    def __init__(
        self,
        dt: float,
        half_width_s: float = 0.25,
        accel_noise_g: float = 0.004,
        odometry_lag_periods: int = 1,
    ) -> None:
        check_positive("TiltWindow", dt=dt, half_width_s=half_width_s, accel_noise_g=accel_noise_g)
        if not isinstance(odometry_lag_periods, int) or odometry_lag_periods < 0:
            raise ValueError(
                "TiltWindow.odometry_lag_periods must be a whole number >= 0, "
                f"got {odometry_lag_periods!r}"
            )
        self.dt = dt
        self.n = max(2, round(half_width_s / dt))
        self.lag = odometry_lag_periods
        tri = np.array([self.n - abs(j) for j in range(-self.n, self.n + 1)], dtype=float)
        self._weights = tri / tri.sum()
        self._white_rad2 = accel_noise_g**2 * float(np.sum(self._weights**2))
        span = 2 * self.n + 1
        # f_x, f_z and ∫ω per IMU sample; the odometry's wheel angle arrives `lag` periods
        # after the IMU sample of the same instant, so it is paired with ∫ω of then.
        self._fx: deque[float] = deque(maxlen=span + 1 + self.lag)
        self._fz: deque[float] = deque(maxlen=span + 1 + self.lag)
        self._gyro_angle: deque[float] = deque(maxlen=span + 1 + self.lag)
        self._position: deque[float] = deque(maxlen=span)
        self._integral = 0.0
        self._since = 0

    def push(
        self,
        f_x: float,
        f_z: float,
        gyro_rate_rad_s: float,
        wheel_rel_angle_rad: float,
        wheel_radius_m: float,
    ) -> WindowTilt | None:
        """One period's samples (the wheel angle being the odometry's latest, `lag` periods
        old); returns an observation every N periods once the window is full."""
        self._integral += gyro_rate_rad_s * self.dt
        self._fx.append(f_x)
        self._fz.append(f_z)
        self._gyro_angle.append(self._integral)
        if len(self._gyro_angle) <= self.lag:
            return None
        theta_then = self._gyro_angle[-1 - self.lag]
        self._position.append(wheel_radius_m * (wheel_rel_angle_rad + theta_then))
        self._since += 1
        span = 2 * self.n + 1
        if len(self._fx) < span + 1 + self.lag or self._since < self.n:
            return None
        self._since = 0
        n, lag, w = self.n, self.lag, self._weights

        def window(samples: deque[float], extra: int = 0) -> np.ndarray:
            # The last `span` (+ `extra` before) of the samples that are `lag` periods old.
            a = np.array(samples)
            return a[len(a) - lag - span - extra : len(a) - lag]

        fx = window(self._fx, extra=1)
        p = self._position
        W2 = (n * self.dt) ** 2
        g_sin = (p[-1] - 2.0 * p[-1 - n] + p[-1 - 2 * n]) / W2 - float(np.dot(w, fx[1:]))
        g_cos = float(np.dot(w, window(self._fz)))
        mean_tilt = math.atan2(g_sin, g_cos)
        to_now = self._integral - float(np.dot(w, window(self._gyro_angle)))
        chatter = math.sqrt(float(np.dot(w**2, np.diff(fx) ** 2))) / STANDARD_GRAVITY
        return WindowTilt(
            tilt_now_rad=mean_tilt + to_now,
            bias_lever_s=(n + lag) * self.dt,
            variance_rad2=self._white_rad2 + (self.CHATTER_SHARE * chatter) ** 2,
        )
