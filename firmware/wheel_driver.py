"""A wheel driver board (slave 1 or 2 of the paper): torque command in, motor demand out,
encoder counts in, wheel status out.

The BLDC's commutation and current loop live in the motor (emulated by the plant); this
board's job is the torque interface: it holds the last valid command, and turns the encoder
into the speed and angle the master needs for eq. (6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntFlag

from firmware.board_config import EncoderScale
from firmware.design_model import check_positive
from firmware.samples import WheelStatus

SIDES = ("left", "right")


class Fault(IntFlag):
    NONE = 0
    COMMAND_TIMEOUT = 1  # no valid torque command in time: zero torque
    BAD_COMMAND = 2  # a command failed its counter, CRC or range check
    OVER_RANGE = 4  # a command beyond the motor's limit was clipped


@dataclass(frozen=True)
class WheelDriverConfig:
    side: str = "left"
    rate_hz: float = 200.0
    torque_limit_nm: float = 80.0
    encoder: EncoderScale = field(default_factory=EncoderScale)
    speed_window_s: float = 0.02  # the speed is counts over this long (encoder quantisation)

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"wheel side must be 'left' or 'right', got {self.side!r}")
        check_positive(
            "wheel",
            rate_hz=self.rate_hz,
            torque_limit_nm=self.torque_limit_nm,
            speed_window_s=self.speed_window_s,
        )


class WheelDriver:
    def __init__(self, config: WheelDriverConfig) -> None:
        self.config = config
        self.torque_nm = 0.0
        self.fault = Fault.NONE
        self._counts: list[int] = []
        self._window = max(1, round(config.speed_window_s * config.rate_hz))

    def command(self, torque_nm: float) -> float:
        """Accept a torque command; returns the demand handed to the motor."""
        if not math.isfinite(torque_nm):
            self.fault |= Fault.BAD_COMMAND
            return self.torque_nm
        limit = self.config.torque_limit_nm
        if abs(torque_nm) > limit:
            self.fault |= Fault.OVER_RANGE
            torque_nm = math.copysign(limit, torque_nm)
        self.torque_nm = torque_nm
        return torque_nm

    def read_encoder(self, counts: int) -> WheelStatus:
        """One control period's encoder reading → the status the master gets."""
        cfg = self.config
        self._counts.append(counts)
        if len(self._counts) > self._window + 1:
            self._counts.pop(0)
        per_rad = cfg.encoder.counts_per_rad
        span = len(self._counts) - 1
        speed = 0.0
        if span:
            speed = (self._counts[-1] - self._counts[0]) / per_rad * cfg.rate_hz / span
        return WheelStatus(
            speed_rad_s=speed,
            angle_rad=counts / per_rad,
            torque_nm=self.torque_nm,
            fault=int(self.fault),
        )
