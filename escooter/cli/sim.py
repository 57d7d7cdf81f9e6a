"""`escooter sim`: a scenario in one process, with its trajectory, metrics and figures."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from escooter.cli.common import (
    CliError,
    Progress,
    ProgressLine,
    add_scenario_choice,
    error,
    fmt,
    load_scenario,
    writable_dir,
)
from escooter.exit_codes import EXIT_FAILURE, epilog, ride_status
from plant.scenario import CONTROLLER_KINDS, MODELS, Scenario
from plant.trajectory import Trajectory


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run a scenario in-process and write its trajectory, metrics and figures",
        description=(
            "Run a scenario (a built-in or a TOML file) with the plant and the four boards "
            "in one process, exchanging their DBC frames on an in-process python-can bus under a "
            "deterministic scheduler (the same as a lock-step `escooter run`, float for "
            "float), print a summary, and write trajectory.csv, metrics.json and PNG figures."
        ),
        epilog=epilog(),
    )
    add_scenario_choice(p)
    p.add_argument("--model", choices=MODELS, help="plant model (default: the scenario's)")
    p.add_argument(
        "--controller", choices=CONTROLLER_KINDS, help="balance law (default: the scenario's)"
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output directory (default: out/<scenario>)"
    )
    p.add_argument("--json", action="store_true", help="print only the metrics, as JSON, on stdout")
    p.set_defaults(func=run)


def _safe_dir_name(name: str) -> str:
    # Scenario names come from files too: keep the default output path one plain directory.
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "scenario"


def _run_scenario(scenario: Scenario, progress: Progress | None) -> Trajectory:
    """The simulator, imported only when a run is asked for (tests replace escooter.sim)."""
    try:
        from escooter.sim import run_scenario
    except ModuleNotFoundError as e:
        if e.name != "escooter.sim":
            raise
        raise CliError(
            "the simulator (escooter/sim.py) is not installed in this checkout", EXIT_FAILURE
        ) from e
    return run_scenario(scenario, progress=progress)


def _summary(m: dict[str, Any], files: list[Path], out_dir: Path) -> str:
    if m["fell"]:
        verdict = "FELL"
    elif m["ended_early"]:
        verdict = "ENDED EARLY (no fall in the record)"
    elif m["settle_time_s"] is not None:
        verdict = f"balanced; settled {m['settle_time_s']:.2f} s after the push"
    elif m["settled"]:
        verdict = "balanced; tilt ends within the band"
    else:
        verdict = "balanced but NOT settled (tilt still outside the band at the end)"
    sat = m["saturated_fraction"]
    sat_pct = None if sat is None else 100.0 * sat
    lines = [
        f"scenario     {m['scenario']}: model {m['model']}, controller {m['controller']} "
        f"@ {m['rate_hz']:g} Hz, delay {m['delay_periods']} period(s), seed {m['seed']}",
        f"simulated    {fmt(m['duration_s'], '.3f', ' s')} "
        f"of {m['requested_duration_s']:g} s ({m['rows']} control periods)",
        f"result       {verdict}",
        f"tilt         max {fmt(m['max_tilt_deg'], '.2f', ' deg')}, "
        f"rms after 2 s {fmt(m['rms_tilt_deg'], '.3f', ' deg')}",
        f"wheels       peak {fmt(m['peak_wheel_torque_nm'], '.1f', ' N*m')} "
        f"(limit {fmt(m['torque_limit_nm'], 'g', ' N*m')}), "
        f"saturated {fmt(sat_pct, '.1f', ' %')} of periods",
        f"tracking     speed rms error {fmt(m['speed_rms_error_mps'], '.3f', ' m/s')}, "
        f"yaw-rate rms error {fmt(m['yaw_rate_rms_error_dps'], '.2f', ' deg/s')}",
        f"adaptation   ghat {fmt(m['ghat_final'], '.4g')}, "
        f"tauhat {fmt(m['tauhat_final'], '.4g')}, "
        f"hhat {fmt(m['hhat_final'], '.4g', ' N*m')} (final values)",
        f"files        {out_dir}/: {', '.join(f.name for f in files)}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args)
    out_dir: Path = (
        args.out if args.out is not None else Path("out") / _safe_dir_name(scenario.name)
    )
    writable_dir(out_dir, "--out")  # before the run, not after it
    # Imported once the input is known good, so that `escooter --help` and a bad input
    # stay quick (matplotlib is slow to import).
    from escooter.figures import write_figures
    from plant.metrics import compute_metrics

    progress = ProgressLine(sys.stderr, scenario.duration_s) if sys.stderr.isatty() else None
    try:
        traj = _run_scenario(scenario, progress)
    finally:
        if progress is not None:
            progress.close()
    metrics = compute_metrics(traj, scenario)

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        files = [out_dir / "trajectory.csv", out_dir / "metrics.json"]
        traj.write_csv(files[0])
        files[1].write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
        files += write_figures(traj, scenario, out_dir)
    except OSError as e:
        raise CliError(f"cannot write the results to {str(out_dir)!r}: {e.strerror or e}") from e

    if args.json:
        print(json.dumps(metrics, indent=2, allow_nan=False))
    else:
        print(_summary(metrics, files, out_dir))
    status = ride_status(fell=metrics["fell"], ended_early=metrics["ended_early"])
    if metrics["fell"]:
        error(f"the rider fell at t = {fmt(metrics['duration_s'], '.3f', ' s')} (exit {status})")
    elif metrics["ended_early"]:
        error(f"the run ended early at {fmt(metrics['duration_s'], '.3f', ' s')} (exit {status})")
    return status
