"""Plots of a run, in the spirit of the paper's figures.

- fig6_response.png, like Figure 6 (simulation): tilt, yaw, wheel torques, ĝ, τ̂ and ĥ, each
  estimate beside its truth.
- fig10_tilt.png, like Figure 10 (experiment): tilt with the push shaded and the ±0.5° band.
- speed.png: speed and yaw-rate tracking (Figure 11 rides backward and forward).

Figures are built on `matplotlib.figure.Figure` with an Agg canvas of their own, never
through pyplot, so nothing is left in pyplot's global state and no display is needed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from plant.metrics import SETTLE_BAND_DEG
from plant.scenario import Scenario
from plant.trajectory import Trajectory

log = logging.getLogger(__name__)

DPI = 110


def _title(scenario: Scenario, what: str) -> str:
    c = scenario.controller
    return (
        f"{what} - scenario {scenario.name!r}, model {scenario.model}, "
        f"controller {c.kind} @ {c.rate_hz:g} Hz, delay {c.delay_periods}"
    )


def _new_figure(rows: int, height_in: float) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(9.0, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # attaches itself to fig
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time t [s]")
    return fig, list(axes)


def _shade_pushes(ax: Axes, scenario: Scenario, label: bool) -> None:
    for i, p in enumerate(scenario.pushes):
        ax.axvspan(
            p.at_s,
            p.end_s,
            color="tab:orange",
            alpha=0.25,
            label=f"push {p.force_n:g} N at {p.height_m:g} m" if label and i == 0 else None,
        )


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path)
    log.info("wrote %s", path)
    return path


def _truth_and_estimate(
    ax: Axes,
    t: np.ndarray,
    truth: np.ndarray,
    estimate: np.ndarray,
    names: tuple[str, str],
    unit: str,
) -> None:
    """The truth solid, the estimate dashed on top: where they agree, both still show."""
    what, hat = names
    ax.plot(t, truth, color="tab:gray", lw=2.0, label=f"{what} (true)")
    # The estimate's range in the legend: τ̂ may stay far below the scale of the truth.
    # (+ 0.0 turns a −0 into 0.)
    span = f", {np.min(estimate) + 0.0:.3g} … {np.max(estimate) + 0.0:.3g}" if estimate.size else ""
    ax.plot(t, estimate, "--", color="tab:blue", lw=1.2, label=f"{hat} (master{span})")
    ax.set_ylabel(f"{what}, {hat} [{unit}]")
    ax.legend(loc="upper right", fontsize="small")


def _fig6(traj: Trajectory, scenario: Scenario, path: Path) -> Path:
    t = traj["t"]
    fig, (ax_tilt, ax_yaw, ax_torque, ax_g, ax_tau, ax_h) = _new_figure(6, 15.0)
    fig.suptitle(_title(scenario, "Response (cf. Figure 6)"))

    ax_tilt.plot(t, np.degrees(traj["theta"]), color="tab:gray", lw=2.0, label="θ (true)")
    ax_tilt.plot(
        t, np.degrees(traj["theta_est"]), "--", color="tab:blue", lw=1.0, label="θ̂ (master)"
    )
    ax_tilt.axhline(0.0, color="k", lw=0.8, label="θ_ref = 0")
    _shade_pushes(ax_tilt, scenario, label=True)
    ax_tilt.set_ylabel("tilt θ [deg]")
    ax_tilt.legend(loc="upper right", fontsize="small")

    ax_yaw.plot(t, np.degrees(traj["delta"]), color="tab:gray", lw=2.0, label="δ (true)")
    ax_yaw.plot(
        t, np.degrees(traj["delta_est"]), "--", color="tab:blue", lw=1.0, label="δ̂ (master)"
    )
    ax_yaw.plot(
        t, np.degrees(traj["delta_ref"]), ":", color="tab:orange", lw=1.6, label="δ_ref (master)"
    )
    ax_yaw.set_ylabel("yaw δ [deg]")
    ax_yaw.legend(loc="upper right", fontsize="small")

    # C_R over C_L: different colour, dashed and thinner, so both show where they agree.
    ax_torque.plot(t, traj["C_L"], color="tab:blue", lw=1.8, label="C_L applied")
    ax_torque.plot(t, traj["C_R"], "--", color="tab:red", lw=1.0, label="C_R applied")
    # Scaled to the torques, not the limit: 8 N·m on a ±80 N·m axis would be a flat line.
    limit = traj.torque_limit_nm
    peak = float(np.max(np.abs(np.concatenate([traj["C_L"], traj["C_R"]])), initial=0.0))
    span = max(1.15 * peak, 1.0)
    off_scale = span < limit
    for sign in (1.0, -1.0):
        label = f"±{limit:g} N·m limit" + (" (off scale)" if off_scale else "")
        ax_torque.axhline(sign * limit, color="r", ls=":", label=label if sign > 0 else None)
    ax_torque.set_ylim(-min(span, 1.1 * limit), min(span, 1.1 * limit))
    ax_torque.set_ylabel("wheel torque [N·m]")
    ax_torque.legend(loc="upper right", fontsize="small")

    # The true g, τ, h: eqs. (35) and (51) with the true vehicle in the true state.
    g, tau, h = traj["g_true"], traj["tau_true"], traj["h_true"]
    _truth_and_estimate(ax_g, t, g, traj["ghat"], ("g", "ĝ"), "kg·m²")
    _truth_and_estimate(ax_tau, t, tau, traj["tauhat"], ("τ", "τ̂"), "rad/s²")
    _truth_and_estimate(ax_h, t, h, traj["hhat"], ("h = gτ", "ĥ = ĝτ̂"), "N·m")
    return _save(fig, path)


def _fig10(traj: Trajectory, scenario: Scenario, path: Path) -> Path:
    t = traj["t"]
    fig, (ax,) = _new_figure(1, 4.0)
    fig.suptitle(_title(scenario, "Tilt (cf. Figure 10)"))
    ax.axhspan(
        -SETTLE_BAND_DEG,
        SETTLE_BAND_DEG,
        color="tab:green",
        alpha=0.15,
        label=f"±{SETTLE_BAND_DEG:g}° band",
    )
    _shade_pushes(ax, scenario, label=True)
    ax.plot(t, np.degrees(traj["theta"]), label="θ (true)")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("tilt θ [deg]")
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def _speed(traj: Trajectory, scenario: Scenario, path: Path) -> Path:
    t = traj["t"]
    fig, (ax_v, ax_r) = _new_figure(2, 6.0)
    fig.suptitle(_title(scenario, "Speed and turn tracking"))
    ax_v.plot(t, traj["v"], label="v")
    ax_v.plot(t, traj["speed_ref"], "--", label="target speed")
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="upper right", fontsize="small")

    ax_r.plot(t, np.degrees(traj["delta_dot"]), label="δ̇")
    ax_r.plot(t, np.degrees(traj["yaw_rate_ref"]), "--", label="yaw-rate demand (scenario)")
    ax_r.plot(t, np.degrees(traj["delta_dot_ref"]), ":", label="δ̇_ref read from the handlebar")
    ax_r.set_ylabel("yaw rate [deg/s] (+ right)")
    ax_r.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def write_figures(traj: Trajectory, scenario: Scenario, out_dir: Path) -> list[Path]:
    """Write the run's PNG figures into `out_dir` (created if missing); their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        _fig6(traj, scenario, out_dir / "fig6_response.png"),
        _fig10(traj, scenario, out_dir / "fig10_tilt.png"),
        _speed(traj, scenario, out_dir / "speed.png"),
    ]
