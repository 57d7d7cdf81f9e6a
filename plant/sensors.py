"""The sensors as the master's ADC and SPI/I²C see them: raw integer counts.

Scales come from `firmware.board_config` (the datasheet numbers the firmware also uses);
noise and offsets from `plant.params.SensorParams`. Every random draw comes from the numpy
Generator passed in, so a run is reproducible from its seed.
"""

from __future__ import annotations

import math

import numpy as np

from firmware.board_config import STANDARD_GRAVITY, EncoderScale, ImuScale, PotScale
from firmware.samples import ImuSample
from plant.dynamics import DELTA_DOT, THETA, THETA_DOT, X_DOT
from plant.params import SensorParams, VehicleParams

# Re-exported: the sample is the master's input type; an accelerometer's "g" is standard
# gravity, whatever the local gravity of the plant.
__all__ = [
    "STANDARD_GRAVITY",
    "Imu",
    "ImuSample",
    "Potentiometer",
    "WheelEncoder",
]


def _to_counts(value: float, full_scale: int) -> int:
    return max(-full_scale, min(full_scale, round(value)))


class Imu:
    """Accelerometer and gyro fixed to the platform, on its centre line, at
    `vehicle.imu_height_m` along the body axis above the axle."""

    def __init__(
        self,
        sensors: SensorParams,
        scale: ImuScale,
        vehicle: VehicleParams,
        rng: np.random.Generator,
    ) -> None:
        self.sensors = sensors
        self.scale = scale
        self._h = vehicle.imu_height_m
        self._g = vehicle.gravity_mps2
        self._rng = rng
        self._accel_counts_per_mps2 = scale.accel_lsb_per_g / STANDARD_GRAVITY
        self._gyro_counts_per_rad_s = scale.gyro_lsb_per_dps * math.degrees(1.0)
        self._gyro_bias_counts = tuple(b * scale.gyro_lsb_per_dps for b in sensors.gyro_bias_dps)

    def specific_force(self, state: np.ndarray, state_dot: np.ndarray) -> tuple[float, ...]:
        """What the accelerometer measures, f = a − g_vec, in body axes [m/s²]."""
        h = self._h
        theta = float(state[THETA])
        x_dot, theta_dot, delta_dot = (
            float(state[X_DOT]),
            float(state[THETA_DOT]),
            float(state[DELTA_DOT]),
        )
        x_ddot, theta_ddot, delta_ddot = (
            float(state_dot[X_DOT]),
            float(state_dot[THETA_DOT]),
            float(state_dot[DELTA_DOT]),
        )
        s, c = math.sin(theta), math.cos(theta)
        # Acceleration of the IMU point in the heading frame (forward, left, up). The heading
        # turns counter-clockwise at ψ̇ = −δ̇ (δ of eq. 6 is clockwise); the IMU point sits at
        # h s ahead of and h c above the axle's midpoint.
        psi_dot = -delta_dot
        a_fwd = x_ddot + h * (c * theta_ddot - s * theta_dot**2) - h * s * psi_dot**2
        # Lateral: the axle's centripetal ẋψ̇, plus the IMU's own swing around the yaw axis
        # (vanishes for an IMU at the axle).
        a_lat = x_dot * psi_dot + 2.0 * h * c * theta_dot * psi_dot - h * s * delta_ddot
        a_up = -h * (s * theta_ddot + c * theta_dot**2)
        f_up = a_up + self._g
        # Rotate into body axes (the body is pitched forward by θ about y).
        return (c * a_fwd - s * f_up, a_lat, s * a_fwd + c * f_up)

    def body_rates(self, state: np.ndarray) -> tuple[float, float, float]:
        """The body's angular velocity in body axes [rad/s]: (−s ψ̇, θ̇, c ψ̇), ψ̇ = −δ̇."""
        theta = float(state[THETA])
        psi_dot = -float(state[DELTA_DOT])
        return (
            -math.sin(theta) * psi_dot,
            float(state[THETA_DOT]),
            math.cos(theta) * psi_dot,
        )

    def sample(self, state: np.ndarray, state_dot: np.ndarray) -> ImuSample:
        """One reading. `state_dot` is the plant's derivative at `state` (it carries the
        accelerations the accelerometer feels)."""
        full = self.scale.full_scale_counts
        accel = [v * self._accel_counts_per_mps2 for v in self.specific_force(state, state_dot)]
        gyro = [
            w * self._gyro_counts_per_rad_s + b
            for w, b in zip(self.body_rates(state), self._gyro_bias_counts, strict=True)
        ]
        if self.sensors.noise:
            accel_sigma = self.sensors.accel_noise_g * self.scale.accel_lsb_per_g
            gyro_sigma = self.sensors.gyro_noise_dps * self.scale.gyro_lsb_per_dps
            noise = self._rng.standard_normal(6).tolist()
            accel = [a + accel_sigma * n for a, n in zip(accel, noise[:3], strict=True)]
            gyro = [w + gyro_sigma * n for w, n in zip(gyro, noise[3:], strict=True)]
        return ImuSample(
            accel_x=_to_counts(accel[0], full),
            accel_y=_to_counts(accel[1], full),
            accel_z=_to_counts(accel[2], full),
            gyro_x=_to_counts(gyro[0], full),
            gyro_y=_to_counts(gyro[1], full),
            gyro_z=_to_counts(gyro[2], full),
        )


class Potentiometer:
    """The handlebar's potentiometer on the master's 12-bit ADC."""

    def __init__(self, sensors: SensorParams, scale: PotScale, rng: np.random.Generator) -> None:
        self.sensors = sensors
        self.scale = scale
        self._rng = rng

    def sample(self, handlebar_rad: float) -> int:
        counts = self.scale.centre_count + handlebar_rad * self.scale.counts_per_rad
        if self.sensors.noise:
            counts += self.sensors.pot_noise_counts * float(self._rng.standard_normal())
        return max(0, min(self.scale.adc_counts - 1, round(counts)))


class WheelEncoder:
    """A wheel's incremental encoder against its stator, as an absolute count (the slave
    keeps the running count); quantised, no noise."""

    def __init__(self, scale: EncoderScale) -> None:
        self.scale = scale

    def sample(self, rel_angle_rad: float) -> int:
        """Count for the wheel's angle relative to the stator, φ − θ (see
        `plant.dynamics.wheel_rel_angles`)."""
        return math.floor(rel_angle_rad * self.scale.counts_per_rad)
