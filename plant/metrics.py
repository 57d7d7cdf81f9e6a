"""The numbers a run is judged by, from its trajectory.

Every value is a plain JSON type (bool, int, float, str or None); a quantity that cannot be
computed (no rows, no push, a run shorter than the window it needs, a non-finite value) is
None rather than NaN, so `json.dumps(..., allow_nan=False)` always works.

Two verdicts stay apart: `fell`, the body fell (past FALL_TILT_DEG); `ended_early`, the
record stops before the scenario's end, for whatever reason (a fall ends a run early too,
but so does a node stopped by a signal, or a bus lost, with the rider upright).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from plant.scenario import Scenario
from plant.trajectory import Trajectory

FALL_TILT_DEG = 45.0  # past this the rider is on the ground, whatever the controller does
# The plant stops the moment the tilt passes FALL_TILT_DEG (plant.hardware), so its record
# ends one period before: the last row, carried on one period at its rate, lands within
# 0.5 deg of the plant's fallen state (measured at 50-1000 Hz with pushes of 3-20 kN for
# 0.2 s). A run that ended early with that extrapolation this close to the limit fell; one
# that was cut short upright (a stopped node, a signal) did not.
FALL_EXTRAPOLATION_SLACK_DEG = 1.0
SETTLE_BAND_DEG = 0.5  # "returns to equilibrium": the tilt stays within ±0.5°
# A tilt that enters the band in the last moments of a run has not shown it stays there:
# ask for this long inside the band (or the rest of the run if shorter) before calling it
# settled.
SETTLE_HOLD_S = 0.5
RMS_TILT_SKIP_S = 2.0  # the first 2 s hold the start-up transient (Figure 10's 1.8 s)
# ĝ started this close to the true g (relative) had nothing to learn: no error ratio.
GHAT_START_ERROR_MIN = 0.01


def _num(x: float | np.floating | None) -> float | None:
    """A plain float, or None for NaN/inf/None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _rms(a: np.ndarray) -> float | None:
    if a.size == 0:
        return None
    return _num(np.sqrt(np.mean(np.square(a))))


def _last(traj: Trajectory, name: str) -> float | None:
    return _num(traj[name][-1]) if len(traj) else None


def ghat_error_ratio(traj: Trajectory) -> float | None:
    """|ĝ_end − g_end| / |ĝ_start − g_end|, g the true g(θ) of the last row: 0 when ĝ
    learned g, 1 when it ended where it began, > 1 when it went away from it. None for an
    empty run, or when ĝ started within GHAT_START_ERROR_MIN of g."""
    if not len(traj):
        return None
    g_end = float(traj["g_true"][-1])
    start_error = abs(float(traj["ghat"][0]) - g_end)
    if not start_error > GHAT_START_ERROR_MIN * abs(g_end):  # NaN: None too
        return None
    return _num(abs(float(traj["ghat"][-1]) - g_end) / start_error)


def settle_index(t: np.ndarray, tilt_deg: np.ndarray, start_s: float) -> int | None:
    """Index of the first row from which |tilt| stays within the band to the end, looking
    from `start_s` on; None if it never does, or has not yet for long enough to tell: the
    stretch inside must last SETTLE_HOLD_S, or the whole window when that is shorter.
    """
    after = np.flatnonzero(t >= start_s)
    if after.size == 0:
        return None
    inside = np.abs(tilt_deg[after]) <= SETTLE_BAND_DEG  # NaN compares False: outside
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return int(after[0])
    first = int(after[outside[-1]]) + 1
    if first >= len(t) or t[-1] - t[first] < SETTLE_HOLD_S:
        return None
    return first


def body_fell(traj: Trajectory, dt: float, ended_early: bool) -> bool:
    """Whether the body fell: its tilt passed FALL_TILT_DEG (or went non-finite, which the
    plant also stops at), in the record or, for a run that ended early, within the period
    after its last row (see FALL_EXTRAPOLATION_SLACK_DEG). A run that stopped short upright
    did not fall: that is `ended_early` alone."""
    if not len(traj):
        return False
    theta_deg = np.degrees(traj["theta"])
    if not np.all(np.isfinite(theta_deg)) or np.max(np.abs(theta_deg)) > FALL_TILT_DEG:
        return True
    if not ended_early:
        return False
    ahead = theta_deg[-1] + np.degrees(traj["theta_dot"][-1]) * dt
    return bool(not np.isfinite(ahead) or abs(ahead) > FALL_TILT_DEG - FALL_EXTRAPOLATION_SLACK_DEG)


def compute_metrics(
    traj: Trajectory, scenario: Scenario, plant_fell: bool | None = None
) -> dict[str, Any]:
    """Fall, tilt, settling, torque, tracking and adaptation figures of one run.

    :param plant_fell: the plant's own verdict (plant.hardware's `fell`), where the caller
        has it: exact, where `body_fell` infers it from the record (which misses a body
        thrown over within one period from rest, by absurd but in-range parameters).
    """
    n = len(traj)
    t = traj["t"]
    theta_deg = np.degrees(traj["theta"])
    dt = 1.0 / scenario.controller.rate_hz
    # Rows are stamped at the start of the control period they record (plant.board), so the
    # run reached t[-1] + dt. One that stops more than 3/4 of a period short (more than
    # rounding the duration to whole periods explains) was cut short.
    simulated_s = float(t[-1]) + dt if n else None
    ended_early = simulated_s is None or simulated_s < scenario.duration_s - 0.75 * dt
    finite_tilt = bool(np.all(np.isfinite(theta_deg)))
    max_tilt = float(np.max(np.abs(theta_deg))) if n and finite_tilt else None
    fell = body_fell(traj, dt, ended_early) if plant_fell is None else bool(plant_fell)

    last_push = None
    if n:
        started = [p for p in scenario.pushes if p.at_s <= t[-1]]
        last_push = started[-1] if started else None

    settle_time: float | None = None
    if fell or not n:
        settled = False
    elif last_push is not None:
        i = settle_index(t, theta_deg, last_push.at_s)
        settled = i is not None
        if i is not None:
            settle_time = _num(t[i] - last_push.at_s)
    else:
        # No push: the tilt must end within the band, and have been there for the last
        # SETTLE_HOLD_S (one lucky last sample is not an end state).
        settled = bool(np.all(np.abs(theta_deg[t >= t[-1] - SETTLE_HOLD_S]) <= SETTLE_BAND_DEG))

    # Also for runs without a push (e.g. "balance" from a tilted start): when the tilt
    # entered the band for good, counted from t = 0.
    initial_settle: float | None = None
    if n and not fell:
        i0 = settle_index(t, theta_deg, float(t[0]))
        initial_settle = _num(t[i0] - t[0]) if i0 is not None else None

    if n:
        peak_torque = _num(np.max(np.maximum(np.abs(traj["C_L"]), np.abs(traj["C_R"]))))
        saturated = _num(np.mean(traj["saturated"] > 0.5))
    else:
        peak_torque = saturated = None

    return {
        "scenario": scenario.name,
        "model": scenario.model,
        "controller": scenario.controller.kind,
        "rate_hz": float(scenario.controller.rate_hz),
        "delay_periods": int(scenario.controller.delay_periods),
        "seed": int(scenario.seed),
        "rider_mass_kg": float(scenario.vehicle.rider_mass_kg),
        "body_cog_height_m": float(scenario.vehicle.body_cog_height_m),
        "duration_s": _num(simulated_s),  # how far it ran
        "requested_duration_s": float(scenario.duration_s),
        "rows": int(n),
        "ended_early": bool(ended_early),
        "fell": bool(fell),
        "max_tilt_deg": _num(max_tilt),
        "rms_tilt_deg": _rms(theta_deg[t >= RMS_TILT_SKIP_S]),
        "settled": bool(settled),
        "settle_time_s": settle_time,
        "initial_settle_time_s": initial_settle,
        "peak_wheel_torque_nm": peak_torque,
        "torque_limit_nm": _num(traj.torque_limit_nm),
        "saturated_fraction": saturated,
        "speed_rms_error_mps": _rms(traj["v"] - traj["speed_ref"]),
        "yaw_rate_rms_error_dps": _rms(np.degrees(traj["delta_dot"] - traj["yaw_rate_ref"])),
        "ghat_initial": _num(traj["ghat"][0]) if n else None,
        "ghat_final": _last(traj, "ghat"),
        "g_true_final": _last(traj, "g_true"),
        "ghat_error_ratio": ghat_error_ratio(traj),
        "tauhat_final": _last(traj, "tauhat"),
        "tau_true_final": _last(traj, "tau_true"),
        "hhat_final": _last(traj, "hhat"),
        "h_true_final": _last(traj, "h_true"),
    }
