"""The yaw-side estimators of Section 4: the heading from the wheels, the turn demand from
the handlebar.

How the paper is read here. The paper says a potentiometer "measures the yaw angle", but a
potentiometer on the handlebar cannot know the vehicle's heading: it measures the angle the
rider has turned the bar to. So

* δ, the yaw of eq. (6), comes from the two wheel positions the wheel drivers report,
  δ = (x_L − x_R) / D, filtered by `YawFilter`;
* the handlebar angle β is the rider's turn demand (the master maps it to δ̇_ref), filtered
  by `HandlebarFilter`.

Both are Kalman filters (filterpy) on a constant-velocity model, state x = [y, ẏ]ᵀ:

    x⁻ = F x,   F = [[1, dt], [0, 1]]
    P⁻ = F P Fᵀ + Q,   Q = q · [[dt³/3, dt²/2], [dt²/2, dt]]    (white acceleration of
                                                                 spectral density q)
    z  = H x + v,   H = [[1, 0]],   R = [[r]]

In steady state this is a second-order low-pass on y with natural frequency
ω_f ≈ (q / (r dt))^¼ and damping ≈ 0.7, which tracks a constant rate with no lag (the model
is type 2). The tunings below are chosen by that bandwidth.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from firmware.board_config import EncoderScale, PotScale
from firmware.design_model import PendulumParams, check_positive
from firmware.pitch_filter import steady_state_covariance

# Per-sample noise of the handlebar potentiometer's 12-bit ADC, in counts (1σ): the plant's
# default, typical of a dsPIC ADC on a shielded pot line.
POT_ADC_NOISE_COUNTS = 1.5

DEFAULT_DT = 0.005  # the 200 Hz control period the bandwidths below are quoted at


def encoder_yaw_variance(counts_per_rev: int, wheel_radius_m: float, track_m: float) -> float:
    """Variance of δ = (x_L − x_R)/D (eq. 6) from the encoders' quantisation [rad²].

    One count is Δ = 2πR / N of travel; rounding to a count is uniform, variance Δ²/12, on
    each wheel independently, so var δ = 2 (Δ²/12) / D². The encoders count against the
    stator, i.e. relative to the body (φ − θ), but the pitch θ is common to both wheels and
    cancels in x_L − x_R.
    """
    check_positive(
        "encoder_yaw_variance",
        counts_per_rev=counts_per_rev,
        wheel_radius_m=wheel_radius_m,
        track_m=track_m,
    )
    step = 2.0 * math.pi * wheel_radius_m / counts_per_rev
    return 2.0 * (step**2 / 12.0) / track_m**2


def q_for_bandwidth(omega_f: float, r: float, dt: float) -> float:
    """Spectral density q giving a CV Kalman filter the steady-state bandwidth ω_f [rad/s]:
    q = ω_f⁴ r dt (the continuous equivalent of the sampled noise is r dt)."""
    check_positive("q_for_bandwidth", omega_f=omega_f, r=r, dt=dt)
    return omega_f**4 * r * dt


_NOMINAL = PendulumParams()

# δ: the board's encoder (board_config.EncoderScale, 16384 counts/rev; the brief's 4096 gives
# 4× the step) on R = 0.2 m is 77 µm a count; over D = 0.6 m that is σ_δ ≈ 5.2e-5 rad
# (2.1e-4 rad at 4096 counts). r follows the encoder; q is set from r for a fixed bandwidth.
DEFAULT_YAW_R = encoder_yaw_variance(EncoderScale().counts_per_rev, _NOMINAL.R, _NOMINAL.D)
# Bandwidth 50 rad/s, five times the yaw PD's ω_n = 10 rad/s, so the filter costs the yaw
# loop only ~10° of phase at its crossover, while the quantisation steps (which are white
# only while the wheels turn) are smoothed to a δ̇̂ noise of a few mrad/s.
YAW_BANDWIDTH_RAD_S = 50.0
DEFAULT_YAW_Q = q_for_bandwidth(YAW_BANDWIDTH_RAD_S, DEFAULT_YAW_R, DEFAULT_DT)

# β: 1800 counts over 20° of handlebar; ADC noise and rounding give σ_β ≈ 3e-4 rad.
DEFAULT_HANDLEBAR_R = (POT_ADC_NOISE_COUNTS**2 + 1.0 / 12.0) / PotScale().counts_per_rad ** 2
# Bandwidth 15 rad/s (2.4 Hz): a rider swings the bar at up to ~2 Hz, and anything faster
# than that is ADC noise, not a turn demand.
HANDLEBAR_BANDWIDTH_RAD_S = 15.0
DEFAULT_HANDLEBAR_Q = q_for_bandwidth(HANDLEBAR_BANDWIDTH_RAD_S, DEFAULT_HANDLEBAR_R, DEFAULT_DT)


def _cv_filter(owner: str, dt: float, q: float, r: float) -> KalmanFilter:
    check_positive(owner, dt=dt, q=q, r=r)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q)
    kf.R = np.array([[r]])
    return kf


class _CVFilter:
    """The constant-velocity Kalman filter shared by the two estimators, run at its
    steady-state gain.

    F, H, Q and R never change, so P converges to the solution of the Riccati equation
    within a fraction of a second whatever it starts from; a dsPIC would store that K and
    skip the covariance update, and so does this (filterpy's `predict_steadystate` and
    `update_steadystate`): x⁻ = F x, x = x⁻ + K (z − H x⁻), K = P Hᵀ R⁻¹ with P the
    converged a-posteriori covariance.
    """

    def __init__(self, owner: str, dt: float, q: float, r: float) -> None:
        self.dt, self.q, self.r = dt, q, r
        self._owner = owner
        self._kf = kf = _cv_filter(owner, dt, q, r)
        kf.P = steady_state_covariance(kf.F, kf.H, kf.Q, kf.R)
        kf.K = kf.P @ kf.H.T @ np.linalg.inv(kf.R)
        self._started = False

    def reset(self, value: float = 0.0, rate: float = 0.0) -> None:
        """Start at the given value and rate."""
        self._kf.x = np.array([[float(value)], [float(rate)]])
        self._started = True

    def _step(self, z: float) -> tuple[float, float]:
        if not math.isfinite(z):
            raise ValueError(f"{self._owner}.update needs a finite sample, got {z!r}")
        if not self._started:
            # The first sample is the best guess of y; starting at 0 would show a false
            # transient when the master boots with the handlebar turned or the wheels moved.
            self.reset(z)
            return z, 0.0
        self._kf.predict_steadystate()
        self._kf.update_steadystate(np.array([[z]]))
        return float(self._kf.x[0, 0]), float(self._kf.x[1, 0])

    @property
    def K(self) -> np.ndarray:
        """The steady-state Kalman gain [[K_y], [K_ẏ]]."""
        return self._kf.K.copy()

    @property
    def P(self) -> np.ndarray:
        return self._kf.P.copy()


class YawFilter(_CVFilter):
    """δ̂, δ̇̂ from the wheel positions (eq. 6), x = [δ, δ̇]; see the module docstring.

    Defaults: r is the encoders' quantisation (`encoder_yaw_variance` for the board's
    encoder, R = 0.2 m, D = 0.6 m: 2.7e-9 rad² at 16384 counts/rev, 4.4e-8 rad² at 4096);
    q = ω_f⁴ r dt gives a 50 rad/s bandwidth at 200 Hz whichever the encoder
    (`q_for_bandwidth`). The bandwidth, not the quantisation, is the real choice: the
    quantisation is only white while the wheels turn, so a finer encoder buys a quieter δ̇̂
    rather than a faster filter.
    """

    def __init__(self, dt: float = DEFAULT_DT, q: float = DEFAULT_YAW_Q, r: float = DEFAULT_YAW_R):
        super().__init__("YawFilter", dt, q, r)

    def update(self, x_left_m: float, x_right_m: float, track_m: float) -> tuple[float, float]:
        """Measure δ = (x_L − x_R)/D (eq. 6) and return (δ̂, δ̇̂) [rad, rad/s]."""
        check_positive("YawFilter.update", track_m=track_m)
        return self._step((x_left_m - x_right_m) / track_m)

    @property
    def delta(self) -> float:
        return float(self._kf.x[0, 0])

    @property
    def delta_dot(self) -> float:
        return float(self._kf.x[1, 0])


class HandlebarFilter(_CVFilter):
    """The handlebar angle β from the potentiometer: the rider's turn demand, not the yaw.

    x = [β, β̇]; see the module docstring. Defaults: r = 8.8e-8 rad² (1.5 counts of ADC
    noise plus rounding, 1800 counts per 20°); q = 2.2e-5 rad²/s³, a 15 rad/s bandwidth at
    200 Hz.
    """

    def __init__(
        self, dt: float = DEFAULT_DT, q: float = DEFAULT_HANDLEBAR_Q, r: float = DEFAULT_HANDLEBAR_R
    ):
        super().__init__("HandlebarFilter", dt, q, r)

    def update(self, angle_rad: float) -> float:
        """One potentiometer sample [rad] in, the filtered handlebar angle [rad] out."""
        return self._step(angle_rad)[0]

    @property
    def angle(self) -> float:
        return float(self._kf.x[0, 0])
