"""The record of a run: one row per control period, true plant state beside what the boards saw."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Column name -> unit (the CSV header carries both). An estimate sits beside its truth;
# "est", "ref" and the hats are what the master said on the bus, the rest the plant's own.
COLUMNS: dict[str, str] = {
    "t": "s",
    "x": "m",  # axle position, forward
    "v": "m/s",  # axle speed
    "speed_ref": "m/s",  # rider's target speed (scenario)
    "theta": "rad",  # true pitch (+ forward)
    "theta_est": "rad",  # master's pitch filter (MASTER_STATUS.PITCH)
    "theta_dot": "rad/s",
    "theta_dot_est": "rad/s",
    "delta": "rad",  # true yaw, eq. (6)
    "delta_est": "rad",  # master's yaw filter (MASTER_YAW.YAW, unwrapped)
    "delta_ref": "rad",  # the yaw the master's PD tracks (MASTER_YAW.YAW_REF, unwrapped)
    "delta_dot": "rad/s",
    "delta_dot_est": "rad/s",
    "delta_dot_ref": "rad/s",  # turn demand the master read from the handlebar
    "yaw_rate_ref": "rad/s",  # scenario's turn profile
    "C_theta": "N*m",  # C_L + C_R of the master's command
    "C_delta": "N*m",  # C_L - C_R of the master's command
    "C_L_cmd": "N*m",  # after decoupling and saturation (Figure 4)
    "C_R_cmd": "N*m",
    "C_L": "N*m",  # torque the motors actually produce
    "C_R": "N*m",
    "saturated": "1",  # a wheel command hit its limit this period
    "ghat": "kg*m^2",  # ĝ (MASTER_ADAPT, float32)
    "g_true": "kg*m^2",  # the plant's own g of eq. (35) in this state (plant.truth)
    "tauhat": "rad/s^2",  # τ̂
    "tau_true": "rad/s^2",  # the plant's τ = h/g (eq. 51): −θ̈ with no wheel torque
    "hhat": "N*m",  # ĥ = ĝ τ̂
    "h_true": "N*m",  # the plant's h = g τ of eq. (35)
    "lean": "rad",  # rider's lean
    "handlebar": "rad",  # rider's handlebar angle
    "push_force": "N",
}


@dataclass
class Trajectory:
    """Rows appended during a run, frozen into arrays by `finish()`."""

    torque_limit_nm: float
    rows: list[tuple[float, ...]] = field(default_factory=list)
    _arrays: dict[str, np.ndarray] | None = None

    def append(self, **values: float) -> None:
        self.rows.append(tuple(float(values[name]) for name in COLUMNS))
        self._arrays = None

    def __getitem__(self, name: str) -> np.ndarray:
        if self._arrays is None:
            data = np.array(self.rows, dtype=float).reshape(-1, len(COLUMNS))
            self._arrays = {name: data[:, i] for i, name in enumerate(COLUMNS)}
        return self._arrays[name]

    def __len__(self) -> int:
        return len(self.rows)

    def write_csv(self, path: Path) -> None:
        with path.open("w", newline="") as f:
            out = csv.writer(f)
            out.writerow([f"{name}[{unit}]" for name, unit in COLUMNS.items()])
            out.writerows(self.rows)
