"""What the boards receive and report, in the units their hardware gives them.

These are the payloads that travel as frames once the boards sit on a CAN bus; here they are
plain values so that the same board logic runs in one process or across processes.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ImuSample:
    """Raw signed counts of the platform's 6-axis IMU (axes in `board_config`)."""

    accel_x: int
    accel_y: int
    accel_z: int
    gyro_x: int
    gyro_y: int
    gyro_z: int


@dataclass(frozen=True)
class WheelStatus:
    """What a wheel driver reports: its wheel against the motor's stator (see `EncoderScale`)."""

    speed_rad_s: float  # wheel speed relative to the platform
    angle_rad: float  # wheel angle relative to the platform since power-up
    torque_nm: float  # torque the driver is commanding its motor
    fault: int = 0  # fault bits, `wheel_driver.Fault`


STANDSTILL = WheelStatus(speed_rad_s=0.0, angle_rad=0.0, torque_nm=0.0)
