"""What a scenario may hold: the limits of every number in it, each with its reason
(`RANGES`), and the checks that say, in the user's words, what is wrong and where
(`ScenarioError`). `plant.scenario` applies them to its dataclasses and to TOML files, so a
sweep's axes (escooter/sweep, through `plant.scenario.from_dict`) meet the same table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# The control rates a scenario may ask for. Below 50 Hz the loop's delay leaves the balance
# gains (firmware.backstepping.gains_for_rate) too little bandwidth: on the true state the
# scooter already rocks at 40 Hz and falls at 25 Hz; and the wheels' 50 ms command watchdog
# would see fewer than three commands per window. Above 1 kHz the vehicle bus at 1 Mbit/s
# fills up (about 14 % at 200 Hz, 68 % at 1 kHz) and a period is shorter than the plant's
# slowest physics step (1 ms).
MIN_CONTROL_RATE_HZ = 50.0
MAX_CONTROL_RATE_HZ = 1000.0


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message says what is wrong and where."""


def finite(where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def one_of(where: str, value: object, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ScenarioError(
            f"{where} must be one of {', '.join(map(repr, allowed))}, got {value!r}"
        )
    return value


@dataclass(frozen=True)
class Range:
    """Where a numeric field may lie, and why there: the bound is the reason's, not a guess."""

    low: float
    high: float
    unit: str
    reason: str
    low_open: bool = False  # `low` itself is not allowed (a duration of 0)

    def text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        low, high = (str(v) if isinstance(v, int) else f"{v:g}" for v in (self.low, self.high))
        return f"{'>' if self.low_open else '>='} {low} and <= {high}{unit}"

    def contains(self, x: float) -> bool:
        # A hair of tolerance: a yaw rate given in °/s is checked after the round trip
        # through rad/s.
        slack = 1e-12 * max(1.0, abs(x))
        above = x > self.low if self.low_open else x >= self.low - slack
        return above and x <= self.high + slack


# The longest run: a trajectory row per control period stays in memory (about 1.1 kB each),
# so it is bounded in periods too: 120,000 is 10 min at 200 Hz, 2 min at 1 kHz, ~130 MB.
MAX_DURATION_S = 600.0
MAX_CONTROL_PERIODS = 120_000
# The wheels find the command they drive by its 4-bit rolling counter (k − d mod 16,
# firmware.boards.wheel): a delay of 16 periods would read as none.
MAX_DELAY_PERIODS = 15

# Keyed by the field's dotted name (as a sweep writes it: "vehicle.rider_mass_kg"); a TOML
# file writes the same field `rider_mass_kg` under [vehicle]. Profiles are checked in the
# units a file gives them: [[steer]] in °/s.
RANGES: dict[str, Range] = {
    "duration_s": Range(
        0.0, MAX_DURATION_S, "s", "ten minutes; the longest built-in ride is 35 s", low_open=True
    ),
    "seed": Range(
        0, 2**32 - 1, "", "the sweep draws run seeds as 32-bit words: one range for every seed"
    ),
    "initial_tilt_deg": Range(
        -45.0, 45.0, "deg", "past 45 deg the body is on the ground (plant.hardware's fall)"
    ),
    "noise_scale": Range(
        0.0,
        1000.0,
        "",
        "0 is no noise; scripts/margins.py searches up to x300; x1000 is 50 "
        "deg/s of gyro noise, no IMU's",
    ),
    "vehicle.rider_mass_kg": Range(
        10.0,
        300.0,
        "kg",
        "the paper's rated load is 85 kg (a warning above it); "
        "scripts/margins.py searches 10-250 kg",
    ),
    "vehicle.platform_mass_kg": Range(
        1.0, 200.0, "kg", "the paper's platform is 20 kg; a body needs one to stand on"
    ),
    "vehicle.body_cog_height_m": Range(
        0.1,
        3.0,
        "m",
        "L, axle to the body's centre of gravity: the Monte Carlo draws "
        "0.65-1.05 m, scripts/margins.py searches 0.4-1.8 m",
    ),
    "vehicle.wheel_mass_kg": Range(
        0.5, 100.0, "kg", "Table 1's M_W is 7 kg: a hub motor weighs kilograms"
    ),
    "vehicle.wheel_radius_m": Range(
        0.05, 1.0, "m", "Table 1's R is 0.2 m; the encoder and motors are of that scale"
    ),
    "vehicle.track_m": Range(0.1, 3.0, "m", "Table 1's D is 0.6 m"),
    "vehicle.gravity_mps2": Range(1.0, 30.0, "m/s^2", "the Moon's 1.6 to past Jupiter's 24.8"),
    "vehicle.imu_height_m": Range(
        0.0, 2.0, "m", "above the axle along the platform: on the scooter"
    ),
    "vehicle.rolling_resistance": Range(
        0.0, 0.5, "", "c_rr of a tyre on asphalt is about 0.01; 0.5 is a wheel in sand"
    ),
    "vehicle.bearing_damping_nms": Range(
        0.0,
        10.0,
        "N*m*s",
        "0.05 by default; at 10 the bearings outbrake the motors' 80 N*m from 8 rad/s",
    ),
    "controller.rate_hz": Range(
        MIN_CONTROL_RATE_HZ,
        MAX_CONTROL_RATE_HZ,
        "Hz",
        "see MIN/MAX_CONTROL_RATE_HZ: slower "
        "leaves the gains no bandwidth and starves the wheels' 50 ms watchdog, faster fills "
        "the bus; 200 is the default",
    ),
    "controller.delay_periods": Range(
        0,
        MAX_DELAY_PERIODS,
        "periods",
        "the wheels match a command by its 4-bit counter: 16 periods of delay would read as none",
    ),
    "controller.tuned_delay_periods": Range(
        0, MAX_DELAY_PERIODS, "periods", "the same range as delay_periods"
    ),
    "push.at_s": Range(0.0, MAX_DURATION_S, "s", "within the longest run"),
    "push.force_n": Range(
        -20_000.0,
        20_000.0,
        "N",
        "the Monte Carlo draws +-3 kN, scripts/margins.py up to "
        "7.5 kN; 20 kN topples any rider within a period",
    ),
    "push.duration_s": Range(0.0, MAX_DURATION_S, "s", "within the longest run", low_open=True),
    "push.height_m": Range(
        0.0, 3.0, "m", "on the body, above the ground: shoulder height is about 1.5 m"
    ),
    "speed.at_s": Range(0.0, MAX_DURATION_S, "s", "scenario time, within the longest run"),
    "speed.mps": Range(
        -10.0, 10.0, "m/s", "twice the motors' no-load speed (27.7 rad/s x R 0.2 m, 5.5 m/s)"
    ),
    "steer.at_s": Range(0.0, MAX_DURATION_S, "s", "scenario time, within the longest run"),
    "steer.yaw_rate_dps": Range(-360.0, 360.0, "deg/s", "a full turn a second"),
}


def ranged(key: str, value: object, where: str | None = None) -> float:
    """`value` as a float, if it is a finite number within RANGES[key]; else ScenarioError
    naming `where` (default: the key), the range and its reason."""
    where = where or key
    bounds = RANGES[key]
    x = finite(where, value)
    if not bounds.contains(x):
        raise ScenarioError(f"{where} must be {bounds.text()}, got {value!r}: {bounds.reason}")
    return x


def ranged_int(key: str, value: object, where: str | None = None) -> int:
    """As `ranged`, for a whole number."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(f"{where or key} must be an integer, got {value!r}")
    ranged(key, value, where)
    return value
