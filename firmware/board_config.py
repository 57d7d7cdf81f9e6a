"""What the firmware knows of its hardware: the datasheet scales of its sensors.

The plant's sensor models produce raw counts with these same scales, as the real parts would,
and the master converts counts back to physical units with them.

Axes of the IMU, fixed to the platform: x forward, y to the left, z up (right-handed).
A forward tilt θ > 0 is a positive rotation about y, so the gyro's y axis reads θ̇.
The yaw δ of eq. (6) grows when the left wheel runs ahead, i.e. when the scooter turns
clockwise seen from above, so the gyro's z axis reads −δ̇.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware.design_model import check_positive

STANDARD_GRAVITY = 9.80665  # the "g" of an accelerometer datasheet


@dataclass(frozen=True)
class ImuScale:
    """A 6-axis MEMS IMU at ±4 g and ±500 °/s, 16-bit (MPU-6050 class)."""

    accel_lsb_per_g: float = 8192.0
    gyro_lsb_per_dps: float = 65.5
    full_scale_counts: int = 32767

    def __post_init__(self) -> None:
        check_positive(
            "ImuScale", accel_lsb_per_g=self.accel_lsb_per_g, gyro_lsb_per_dps=self.gyro_lsb_per_dps
        )


@dataclass(frozen=True)
class PotScale:
    """The handlebar potentiometer on a 12-bit ADC: centre count at straight ahead."""

    adc_counts: int = 4096
    centre_count: int = 2048
    travel_rad: float = math.radians(20.0)  # handlebar angle at either end of the usable span
    span_counts: int = 1800  # counts from centre to either end of the span

    def __post_init__(self) -> None:
        check_positive("PotScale", travel_rad=self.travel_rad, span_counts=self.span_counts)

    @property
    def counts_per_rad(self) -> float:
        return self.span_counts / self.travel_rad


@dataclass(frozen=True)
class EncoderScale:
    """Wheel encoder counts per wheel revolution, measured against the motor's stator.

    The stator is bolted to the platform, so the encoder reads the wheel's angle relative
    to the body (φ − θ), not relative to the ground.
    """

    counts_per_rev: int = 16384  # a 14-bit magnetic encoder (AS5047 class)

    def __post_init__(self) -> None:
        check_positive("EncoderScale", counts_per_rev=self.counts_per_rev)

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev / (2.0 * math.pi)


@dataclass(frozen=True)
class TurnDemandScale:
    """How the master reads the handlebar: angle β → demanded yaw rate δ̇_ref = gain · β."""

    yaw_rate_per_rad: float = 3.0  # 20° of handlebar asks for 60 °/s

    def __post_init__(self) -> None:
        check_positive("TurnDemandScale", yaw_rate_per_rad=self.yaw_rate_per_rad)


@dataclass(frozen=True)
class BoardConfig:
    imu: ImuScale = ImuScale()
    pot: PotScale = PotScale()
    encoder: EncoderScale = EncoderScale()
    turn: TurnDemandScale = TurnDemandScale()
