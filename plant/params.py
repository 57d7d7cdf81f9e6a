"""Parameters of the emulated hardware, as dataclasses that reject impossible values.

Table 1 of the paper gives M_W, R, D and g; M_B and L are left blank (they are the uncertain
ones). The body is the platform (20 kg) plus the rider. Inertias follow the paper's own
choices where it makes one: J_B = M_B L²/3 about the centre of gravity (eq. 12),
J_δ = M_B D²/12 (eq. 29), J_W = M_W R²/2 (eq. 5).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

from firmware.design_model import PendulumParams, check_positive

log = logging.getLogger(__name__)

RATED_RIDER_MASS_KG = 85.0  # "it can carry the human load up to 85 kg" (Section 1)


def _check_non_negative(owner: str, **fields: float) -> None:
    for name, value in fields.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0:
            raise ValueError(f"{owner}.{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """The true vehicle the plant emulates (the controller only knows a nominal one)."""

    rider_mass_kg: float = 70.0
    platform_mass_kg: float = 20.0
    body_cog_height_m: float = 0.85  # L, from the axle to the body's centre of gravity
    wheel_mass_kg: float = 7.0  # M_W
    wheel_radius_m: float = 0.2  # R
    track_m: float = 0.6  # D
    gravity_mps2: float = 9.8
    imu_height_m: float = 0.10  # IMU above the axle, along the platform's axis
    rolling_resistance: float = 0.01  # c_rr: F = c_rr · m · g, smoothed through zero speed
    bearing_damping_nms: float = 0.05  # viscous, on each wheel's rotation relative to the body

    def __post_init__(self) -> None:
        check_positive(
            "vehicle",
            rider_mass_kg=self.rider_mass_kg,
            platform_mass_kg=self.platform_mass_kg,
            body_cog_height_m=self.body_cog_height_m,
            wheel_mass_kg=self.wheel_mass_kg,
            wheel_radius_m=self.wheel_radius_m,
            track_m=self.track_m,
            gravity_mps2=self.gravity_mps2,
        )
        _check_non_negative(
            "vehicle",
            imu_height_m=self.imu_height_m,
            rolling_resistance=self.rolling_resistance,
            bearing_damping_nms=self.bearing_damping_nms,
        )
        if self.rider_mass_kg > RATED_RIDER_MASS_KG:
            log.warning(
                "rider of %.0f kg is above the paper's rated %.0f kg: running anyway",
                self.rider_mass_kg,
                RATED_RIDER_MASS_KG,
            )

    @property
    def body_mass_kg(self) -> float:
        """M_B = platform + rider."""
        return self.platform_mass_kg + self.rider_mass_kg

    @property
    def pendulum(self) -> PendulumParams:
        """The paper's symbols for this vehicle."""
        return PendulumParams(
            M_W=self.wheel_mass_kg,
            M_B=self.body_mass_kg,
            R=self.wheel_radius_m,
            L=self.body_cog_height_m,
            D=self.track_m,
            g=self.gravity_mps2,
        )

    def without_friction(self) -> VehicleParams:
        return VehicleParams(
            **{**self.__dict__, "rolling_resistance": 0.0, "bearing_damping_nms": 0.0}
        )

    # Inertias of the rigid bodies (see the module docstring for where each comes from).
    @property
    def J_W(self) -> float:
        """Wheel spin inertia, eq. (5)."""
        return 0.5 * self.wheel_mass_kg * self.wheel_radius_m**2

    @property
    def J_W_diametral(self) -> float:
        """Wheel inertia about a diameter (a disc), felt when the scooter yaws."""
        return 0.25 * self.wheel_mass_kg * self.wheel_radius_m**2

    @property
    def I_pitch(self) -> float:
        """Body pitch inertia about its centre of gravity, J_B of eq. (12)."""
        return self.body_mass_kg * self.body_cog_height_m**2 / 3.0

    @property
    def I_yaw(self) -> float:
        """Body inertia about its own vertical axis, J_δ of eq. (29)."""
        return self.body_mass_kg * self.track_m**2 / 12.0

    @property
    def I_roll(self) -> float:
        """Body roll inertia about its centre of gravity (a flat slab: I_roll = I_pitch + I_yaw)."""
        return self.I_pitch + self.I_yaw


@dataclass(frozen=True)
class MotorParams:
    """One hub BLDC wheel motor at scooter scale, on a 48 V pack.

    The torque available falls with speed as the back-EMF k_e ω eats the pack voltage:
    |C| ≤ k_t (V_pack − k_e |ω|) / R_phase, and never above the peak torque. The current
    loop follows its demand with a first-order lag.
    """

    peak_torque_nm: float = 80.0
    continuous_torque_nm: float = 40.0  # reported, not enforced (no thermal model)
    pack_voltage_v: float = 48.0
    back_emf_v_per_rad_s: float = 1.73  # k_e = k_t in SI; no-load speed ≈ 27.7 rad/s ≈ 20 km/h
    phase_resistance_ohm: float = 0.41
    current_loop_tau_s: float = 0.0015

    def __post_init__(self) -> None:
        check_positive(
            "motor",
            peak_torque_nm=self.peak_torque_nm,
            continuous_torque_nm=self.continuous_torque_nm,
            pack_voltage_v=self.pack_voltage_v,
            back_emf_v_per_rad_s=self.back_emf_v_per_rad_s,
            phase_resistance_ohm=self.phase_resistance_ohm,
            current_loop_tau_s=self.current_loop_tau_s,
        )


@dataclass(frozen=True)
class SensorParams:
    """Noise and offsets of the emulated sensors, in physical units (the scales are the
    firmware's `BoardConfig`)."""

    gyro_bias_dps: tuple[float, float, float] = (0.8, -0.6, 0.3)
    gyro_noise_dps: float = 0.05  # white, one sigma per sample
    accel_noise_g: float = 0.004  # white, one sigma per sample
    pot_noise_counts: float = 1.5
    noise: bool = True

    def __post_init__(self) -> None:
        if len(self.gyro_bias_dps) != 3 or not all(math.isfinite(b) for b in self.gyro_bias_dps):
            raise ValueError(
                f"sensors.gyro_bias_dps must be three finite numbers, got {self.gyro_bias_dps!r}"
            )
        _check_non_negative(
            "sensors",
            gyro_noise_dps=self.gyro_noise_dps,
            accel_noise_g=self.accel_noise_g,
            pot_noise_counts=self.pot_noise_counts,
        )

    def with_imu_noise_scaled(self, factor: float) -> SensorParams:
        """These sensors with the gyro's and the accelerometer's white noise × factor (the
        scenario's noise_scale); biases and the potentiometer unchanged."""
        _check_non_negative("sensors", imu_noise_factor=factor)
        return replace(
            self,
            gyro_noise_dps=self.gyro_noise_dps * factor,
            accel_noise_g=self.accel_noise_g * factor,
        )


@dataclass(frozen=True)
class PlantParams:
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    motor: MotorParams = field(default_factory=MotorParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    # The slowest the mechanics may be integrated: each control period holds the fewest
    # equal RK4 steps that reach this rate (plant.hardware.physics_substeps).
    physics_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        check_positive("plant", physics_rate_hz=self.physics_rate_hz)
        if self.physics_rate_hz < 1000.0:
            raise ValueError(
                f"plant.physics_rate_hz must be at least 1000 Hz, got {self.physics_rate_hz}"
            )
