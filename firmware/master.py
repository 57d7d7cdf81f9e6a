"""The master board's control period: ADC samples in, wheel torques out (Figure 5).

One call of `MasterController.step` is one control period of the master dsPIC:

1. IMU counts → gyro rate and accelerometer tilt, the latter compensated with the forward
   acceleration the wheel odometry shows (the accelerometer feels the vehicle's own
   acceleration, not only gravity) → pitch Kalman filter → θ̂, θ̇̂. While the torque
   chatters, the tilt of a window in which its accelerations cancel instead (`TiltWindow`).
2. Wheel angles from the wheel drivers → eq. (6) → yaw Kalman filter → δ̂, δ̇̂.
3. Handlebar potentiometer → filtered → the rider's turn demand δ̇_ref, integrated to δ_ref.
   The paper says the potentiometer "measures the yaw angle"; a potentiometer on the
   handlebar cannot measure the vehicle's heading, so it is read as the turn demand and δ
   itself comes from the wheels (eq. 6).
4. Adaptive backstepping → C_θa (eq. 52); yaw PD → C_δ (eq. 34).
5. Decoupling and per-wheel saturation (Figure 4) → C_L, C_R.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

from firmware.backstepping import (
    PAPER_GAINS,
    VARIANTS,
    AdaptiveBackstepping,
    BacksteppingGains,
    RobustOptions,
    gains_for_rate,
)
from firmware.board_config import STANDARD_GRAVITY, BoardConfig
from firmware.design_model import PendulumParams, check_positive
from firmware.lqr import DelayedLQR
from firmware.mixer import decouple
from firmware.pid import CascadedPID, pid_gains_for
from firmware.pitch_filter import ImuNoise, PitchFilter, PitchFilterParams, TiltWindow, accel_tilt
from firmware.samples import ImuSample, WheelStatus
from firmware.yaw_filter import HandlebarFilter, YawFilter
from firmware.yaw_pd import YawPD, YawPDParams

# The balance laws the master can run: the adaptive backstepping (firmware.backstepping) and
# two baselines to compare it with, a discrete LQR (firmware.lqr) and a cascaded PID
# (firmware.pid). The one home of the list: plant.scenario imports it.
CONTROLLER_KINDS = (*VARIANTS, "lqr", "pid")


class MasterState(IntEnum):
    """The master's states, numbered as MASTER_STATUS.STATE in the DBC."""

    INIT = 0  # powered, no sensor sample yet (the board reports it; the controller starts
    # calibrating with its first sample)
    CALIBRATING = 1  # scooter held still: averaging the gyro's bias and the tilt
    BALANCING = 2
    FAULT = 3
    STOPPED = 4  # stopped in order (SIGTERM, NMT STOP at rest): the board's last report


@dataclass(frozen=True)
class MasterConfig:
    """What the master firmware is built with. `design` is the nominal vehicle: the true
    rider's mass and height are unknown to the controller (that is what ĝ, τ̂ adapt to)."""

    controller: str = "robust"
    rate_hz: float = 200.0
    delay_periods: int = 1  # bus delay the gains are chosen for (robust only)
    torque_limit_nm: float = 80.0  # per wheel
    design: PendulumParams = field(default_factory=PendulumParams)
    board: BoardConfig = field(default_factory=BoardConfig)
    pitch_filter: PitchFilterParams = field(default_factory=PitchFilterParams)
    yaw_pd: YawPDParams = field(default_factory=YawPDParams)
    gains: BacksteppingGains | None = None  # None: the paper's, or the rate rule for robust
    robust: RobustOptions | None = None
    tilt_cutoff_rad: float = math.radians(45.0)
    # The rider holds the scooter still this long at power-up while the master averages
    # the gyro (its bias) and the accelerometer (the starting tilt): started from a
    # moving accelerometer the filter would believe a tilt that is not there.
    calibration_s: float = 1.0
    # d/dt of the wheel speed is taken over a fixed time, not one period: the encoder's
    # quantisation divided by a short period would look like a hard acceleration.
    odometry_accel_window_s: float = 0.02
    odometry_accel_tau_s: float = 0.02  # then low-passed
    # The odometry's acceleration lags the accelerometer, so the compensation is only good
    # for slow accelerations. While the vehicle accelerates hard (a push, a catch) the
    # accelerometer's R grows as 1 + (a / accel_trust_mps2)² and the gyro carries the tilt.
    accel_trust_mps2: float = 0.3
    # Beyond this surprise the accelerometer's angle is not a noisy tilt but something else
    # (under a chattering torque it reads tens of degrees, with an error that follows the
    # chatter and so is not zero-mean noise): it is not used at all, and only again once
    # the surprise has stayed below it for accel_quiet_s. Meanwhile the gyro alone carries
    # θ̂ with the bias learnt before.
    accel_reject_mps2: float = 1.0
    accel_quiet_s: float = 0.1
    # Meanwhile the tilt comes from the accelerometer averaged over a triangle of this
    # half-width against the odometry's second difference of position over the same window
    # (`TiltWindow`: the chatter cancels), the wheels' angle arriving this many periods
    # after the IMU sample of the same instant (one in the lock-step bench: measured).
    tilt_window_s: float = 0.25
    odometry_lag_periods: int = 1
    imu_noise: ImuNoise = field(default_factory=ImuNoise)  # sets the robust dead-zone
    max_yaw_error_rad: float = 0.35  # δ_ref is held within this of δ̂ (no wind-up)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(
                f"controller must be one of {', '.join(CONTROLLER_KINDS)}, got {self.controller!r}"
            )
        check_positive(
            "controller",
            rate_hz=self.rate_hz,
            torque_limit_nm=self.torque_limit_nm,
            tilt_cutoff_rad=self.tilt_cutoff_rad,
            odometry_accel_window_s=self.odometry_accel_window_s,
            odometry_accel_tau_s=self.odometry_accel_tau_s,
            accel_trust_mps2=self.accel_trust_mps2,
            accel_reject_mps2=self.accel_reject_mps2,
            accel_quiet_s=self.accel_quiet_s,
            tilt_window_s=self.tilt_window_s,
            max_yaw_error_rad=self.max_yaw_error_rad,
            calibration_s=self.calibration_s,
        )
        if not isinstance(self.delay_periods, int) or self.delay_periods < 0:
            raise ValueError(
                f"controller.delay_periods must be a whole number >= 0, got {self.delay_periods!r}"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def balance_gains(self) -> BacksteppingGains:
        if self.gains is not None:
            return self.gains
        if self.controller == "paper":
            return PAPER_GAINS
        return gains_for_rate(self.rate_hz, self.delay_periods)


@dataclass(frozen=True)
class MasterOutput:
    torque_left_nm: float
    torque_right_nm: float
    saturated: bool
    state: MasterState
    theta: float  # θ̂
    theta_dot: float  # θ̇̂
    delta: float  # δ̂
    delta_dot: float  # δ̇̂
    delta_ref: float
    delta_dot_ref: float
    C_theta: float
    C_delta: float
    ghat: float
    tauhat: float


class MasterController:
    def __init__(self, config: MasterConfig) -> None:
        self.config = config
        dt = config.dt
        self.pitch_filter = PitchFilter(config.pitch_filter, dt)
        self.yaw_filter = YawFilter(dt)
        self.handlebar_filter = HandlebarFilter(dt)
        self.balance: AdaptiveBackstepping | DelayedLQR | CascadedPID
        if config.controller == "lqr":
            self.balance = DelayedLQR(
                config.design, config.rate_hz, config.delay_periods, config.torque_limit_nm
            )
        elif config.controller == "pid":
            gains = pid_gains_for(config.design, config.rate_hz, config.delay_periods)
            self.balance = CascadedPID(config.design, gains, dt)
        else:
            self.balance = AdaptiveBackstepping(
                config.design,
                config.balance_gains(),
                dt,
                variant=config.controller,
                robust=config.robust,
                estimate_noise=self.pitch_filter.estimate_noise(config.imu_noise),
            )
        self.yaw_pd = YawPD(config.design, config.yaw_pd)
        self.state = MasterState.CALIBRATING
        self._calibration_left = max(1, round(config.calibration_s * config.rate_hz))
        self._gyro_sum = 0.0
        self._tilt_sum = 0.0
        self._calibration_n = 0
        window = max(1, round(config.odometry_accel_window_s * config.rate_hz))
        self._speeds: deque[float] = deque(maxlen=window + 1)
        self._accel = 0.0
        self._delta_ref = 0.0
        self._saturated = False
        self._accel_quiet_ticks = max(1, round(config.accel_quiet_s * config.rate_hz))
        self._accel_quiet_left = 0
        self._tilt_window = TiltWindow(
            dt, config.tilt_window_s, config.imu_noise.accel_noise_g, config.odometry_lag_periods
        )

    def _gyro_rad_s(self, counts: int) -> float:
        return math.radians(counts / self.config.board.imu.gyro_lsb_per_dps)

    def _accel_mps2(self, counts: int) -> float:
        return counts / self.config.board.imu.accel_lsb_per_g * STANDARD_GRAVITY

    def _calibrate(self, gyro_pitch: float, tilt_acc: float) -> MasterOutput:
        self._gyro_sum += gyro_pitch
        self._tilt_sum += tilt_acc
        self._calibration_n += 1
        if self._calibration_n >= self._calibration_left:
            n = self._calibration_n
            self.pitch_filter.reset(self._tilt_sum / n, self._gyro_sum / n)
            self.state = MasterState.BALANCING
        return MasterOutput(
            torque_left_nm=0.0,
            torque_right_nm=0.0,
            saturated=False,
            state=MasterState.CALIBRATING,
            theta=self._tilt_sum / self._calibration_n,
            theta_dot=0.0,
            delta=0.0,
            delta_dot=0.0,
            delta_ref=0.0,
            delta_dot_ref=0.0,
            C_theta=0.0,
            C_delta=0.0,
            ghat=self.balance.ghat,
            tauhat=self.balance.tauhat,
        )

    def step(
        self, imu: ImuSample, pot_counts: int, left: WheelStatus, right: WheelStatus
    ) -> MasterOutput:
        cfg = self.config
        dt = cfg.dt
        R, D = cfg.design.R, cfg.design.D

        # Axle speed over ground: the encoders see the wheel against the platform, so add
        # the platform's own pitch rate back (φ̇ = ω_rel + θ̇).
        gyro_pitch = self._gyro_rad_s(imu.gyro_y)
        f_x, f_z = self._accel_mps2(imu.accel_x), self._accel_mps2(imu.accel_z)
        if self.state is MasterState.CALIBRATING:
            return self._calibrate(gyro_pitch, accel_tilt(f_x, f_z))

        speed = R * (0.5 * (left.speed_rad_s + right.speed_rad_s) + self.pitch_filter.rate)
        speeds = self._speeds
        speeds.append(speed)
        if len(speeds) > 1:
            a = (speeds[-1] - speeds[0]) / ((len(speeds) - 1) * dt)
            self._accel += (a - self._accel) * dt / (cfg.odometry_accel_tau_s + dt)
        # Hard acceleration shows as the odometry's a, or as a specific force whose size
        # is not 1 g; either way the accelerometer's angle is not the tilt.
        surprise = max(abs(self._accel), abs(math.hypot(f_x, f_z) - STANDARD_GRAVITY))
        r_scale = 1.0 + (surprise / cfg.accel_trust_mps2) ** 2
        if surprise > cfg.accel_reject_mps2:
            self._accel_quiet_left = self._accel_quiet_ticks
        elif self._accel_quiet_left > 0:
            self._accel_quiet_left -= 1
        window = self._tilt_window.push(
            f_x, f_z, gyro_pitch, 0.5 * (left.angle_rad + right.angle_rad), R
        )
        if self._accel_quiet_left == 0:
            tilt_acc = accel_tilt(f_x, f_z, self._accel)
            theta, theta_dot = self.pitch_filter.update(gyro_pitch, tilt_acc, r_scale)
        else:
            theta, theta_dot = self.pitch_filter.update_with_window(gyro_pitch, window)

        # Eq. (6) with x = R·(φ_rel + θ): the θ terms cancel in the difference.
        delta, delta_dot = self.yaw_filter.update(R * left.angle_rad, R * right.angle_rad, D)

        pot = cfg.board.pot
        handlebar = self.handlebar_filter.update(
            (pot_counts - pot.centre_count) / pot.counts_per_rad
        )
        delta_dot_ref = cfg.board.turn.yaw_rate_per_rad * handlebar
        self._delta_ref += delta_dot_ref * dt
        err = self._delta_ref - delta
        if abs(err) > cfg.max_yaw_error_rad:
            self._delta_ref = delta + math.copysign(cfg.max_yaw_error_rad, err)

        if abs(theta) > cfg.tilt_cutoff_rad:
            self.state = MasterState.FAULT
        if self.state is MasterState.FAULT:
            C_theta = C_delta = 0.0
        else:
            if isinstance(self.balance, CascadedPID):  # its speed loop needs the wheels
                C_theta = self.balance.step(theta, theta_dot, self._saturated, speed)
            else:
                C_theta = self.balance.step(theta, theta_dot, self._saturated)
            C_delta = self.yaw_pd.step(self._delta_ref, delta_dot_ref, delta, delta_dot)
            if cfg.controller != "paper":
                # Balance first: give the turn only the torque the wheels have left, so a
                # hard turn can never starve the balance loop (Figure 4 saturates blindly).
                room = max(0.0, 2.0 * cfg.torque_limit_nm - abs(C_theta))
                C_delta = max(-room, min(room, C_delta))
        wheels = decouple(C_theta, C_delta, cfg.torque_limit_nm)
        self._saturated = wheels.saturated
        return MasterOutput(
            torque_left_nm=wheels.left_nm,
            torque_right_nm=wheels.right_nm,
            saturated=wheels.saturated,
            state=self.state,
            theta=theta,
            theta_dot=theta_dot,
            delta=delta,
            delta_dot=delta_dot,
            delta_ref=self._delta_ref,
            delta_dot_ref=delta_dot_ref,
            C_theta=C_theta,
            C_delta=C_delta,
            ghat=self.balance.ghat,
            tauhat=self.balance.tauhat,
        )
