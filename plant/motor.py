"""A hub BLDC wheel motor as its torque envelope and its current loop's lag.

The drive's phase current, hence the torque C = k_t i, is limited by the peak rating and by
what the pack voltage can push through the phase resistance against the back-EMF:

    motoring (C and ω of the same sign):   |C| ≤ min(C_peak, k_t (V − k_e |ω|) / R_phase)
    braking  (C against ω, regenerating):  |C| ≤ min(C_peak, k_t (V + k_e |ω|) / R_phase)

(k_t = k_e in SI units). Braking is where the back-EMF helps the current, so a motor can
always brake at full rating, even above its no-load speed.
"""

from __future__ import annotations

import math

from plant.params import MotorParams


class WheelMotor:
    """One wheel's motor and drive, stepped at the physics rate.

    `torque_nm` is the torque the motor produces now, on the wheel (its reaction is on the
    stator, i.e. the body).
    """

    def __init__(self, params: MotorParams, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"motor step dt must be a positive finite number, got {dt!r}")
        self.params = params
        self.dt = dt
        # Exact discretisation of the first-order lag dC/dt = (C_target − C)/τ over dt.
        self._lag_gain = 1.0 - math.exp(-dt / params.current_loop_tau_s)
        self._k = params.back_emf_v_per_rad_s  # k_t = k_e
        self.torque_nm = 0.0

    def limit_nm(self, rel_speed_rad_s: float, sign: float) -> float:
        """The largest |torque| available at speed ω (wheel relative to stator) for a torque
        of the given sign: motoring when it has ω's sign, braking otherwise."""
        p = self.params
        motoring = sign * rel_speed_rad_s > 0.0
        back_emf = self._k * abs(rel_speed_rad_s)
        voltage = p.pack_voltage_v - back_emf if motoring else p.pack_voltage_v + back_emf
        return min(p.peak_torque_nm, max(0.0, self._k * voltage / p.phase_resistance_ohm))

    def step(self, demand_nm: float, rel_speed_rad_s: float) -> float:
        """Advance one dt toward `demand_nm` at wheel speed ω; returns the new torque."""
        if math.isnan(demand_nm):
            raise ValueError("motor torque demand is NaN")
        demand_limit = self.limit_nm(rel_speed_rad_s, demand_nm)
        target = max(-demand_limit, min(demand_limit, demand_nm))
        torque = self.torque_nm + self._lag_gain * (target - self.torque_nm)
        # The speed may have moved the envelope under a torque still lagging its target; the
        # envelope only depends on the torque's sign, so reuse it when that did not change.
        same_sign = (torque > 0.0) == (demand_nm > 0.0) and (torque < 0.0) == (demand_nm < 0.0)
        limit = demand_limit if same_sign else self.limit_nm(rel_speed_rad_s, torque)
        self.torque_nm = max(-limit, min(limit, torque))
        return self.torque_nm

    def reset(self) -> None:
        self.torque_nm = 0.0
