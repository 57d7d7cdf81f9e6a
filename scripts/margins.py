"""Robustness margins of the balance laws, found by bisection on the rigorous plant.

Every probe is one `escooter sim` closed loop (escooter.sim.run_scenario: the five boards on
the bus, the real sensors, filters and noise) judged by plant.metrics.compute_metrics:

* a `balance` run (5 s of it, from the 3° start) passes when the scooter did not fall, was
  saturated at most 5 % of the time (more is a saturated limit cycle) and ended within ±0.5°
  (held for the last 0.5 s); for the delay and noise margins, without the last condition
  (the issue's "without falling or a saturated limit cycle");
* a push run passes when it did not fall and the tilt came back within ±0.5° to stay
  (plant.metrics.settle_index).

The margins, each for every controller, all else nominal (70 kg, L = 0.85 m, 200 Hz, one
period of delay, the controller tuned for the nominal rider):

  delay (told)      most periods of delay at 200 Hz in `balance`, the master told the delay
                    (the robust rule, the LQR and the PID retune for it; the paper's gains
                    are fixed)
  delay (tuned 1)   the same with every law tuned for one period (tuned_delay_periods = 1):
                    the delay margin proper
  slowest rate      the lowest control rate (one period of delay) that passes `balance` and
                    the default `push`
  rider mass, L     the range that passes `balance` and the default `push`
  push @1.5 m, 1.0 m  the largest impulse (0.2 s long, at 2 s, 6 s run) that the scooter
                    survives and recovers from, at shoulder height and at the default height;
                    with the peak axle speed of the last run that passed and of the first
                    that fell, against the motors' no-load speed
  noise ×k          the largest multiplier of the gyro's and accelerometer's white noise
                    (scenario noise_scale) at which `balance` neither falls nor saturates
                    more than 5 % of the time

Bisection assumes a margin is one threshold (pass below, fail above); the table shows the
bracket [last pass, first fail]. Searches run in a process pool (one search per task).

Usage:
    .venv/bin/python scripts/margins.py [--controllers paper robust lqr pid] [--workers 2]
                                        [--out docs/margins-table.md] [--json out/margins.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from escooter.sim import run_scenario
from firmware.master import CONTROLLER_KINDS
from plant.metrics import compute_metrics
from plant.params import MotorParams, VehicleParams
from plant.scenario import Push, Scenario, builtin
from plant.scenario_ranges import MAX_CONTROL_RATE_HZ, MIN_CONTROL_RATE_HZ

log = logging.getLogger("margins")

MAX_SATURATED_FRACTION = 0.05
PUSH_DURATION_S = 0.2  # the default push's
PUSH_AT_S = 2.0
PUSH_RUN_S = 6.0  # 4 s after the push: the PID's speed loop brakes on the tilt for ~2 s
# `balance` is 8 s long; 5 s shows a saturated limit cycle as well (it starts at once) and
# saves a third of the searches' time.
BALANCE_RUN_S = 5.0
# The wheels find the command they drive by its 4-bit rolling counter (k − d mod 16,
# firmware.boards.wheel): 16 periods of delay would be read as none. 15 is the most the bus
# emulation can show.
MAX_DELAY = 15


@dataclass(frozen=True)
class Search:
    """One margin: the value at which `good` passes (nominal) and the far end `bad`.

    integer: bisect whole numbers; otherwise stop when the bracket is within rel_tol (of the
    value) or abs_tol. geometric: bisect on a log scale (wide ranges)."""

    key: str
    label: str
    unit: str
    good: float
    bad: float
    integer: bool = False
    rel_tol: float = 0.0
    abs_tol: float = 0.0
    geometric: bool = False


# The far ends are past where any law held in a first look; the tolerances keep a search
# to 5-9 runs (the machine is shared: the whole table is ~330 runs).
SEARCHES = (
    Search("delay_told", "delay (told) [periods]", "periods", 1, MAX_DELAY, integer=True),
    Search("delay_tuned1", "delay (tuned for 1) [periods]", "periods", 1, MAX_DELAY, integer=True),
    Search("rate", "slowest rate [Hz]", "Hz", 200.0, MIN_CONTROL_RATE_HZ, abs_tol=5.0),
    Search("mass_low", "lightest rider [kg]", "kg", 70.0, 10.0, abs_tol=3.0),
    Search("mass_high", "heaviest rider [kg]", "kg", 70.0, 250.0, abs_tol=3.0),
    Search("L_low", "lowest L [m]", "m", 0.85, 0.4, abs_tol=0.02),
    Search("L_high", "highest L [m]", "m", 0.85, 1.8, abs_tol=0.03),
    Search("push_1.5", "push @1.5 m [N·s]", "N·s", 10.0, 1500.0, rel_tol=0.03, geometric=True),
    Search("push_1.0", "push @1.0 m [N·s]", "N·s", 10.0, 1500.0, rel_tol=0.03, geometric=True),
    Search("noise", "noise ×k", "×", 1.0, 300.0, rel_tol=0.05, geometric=True),
)
BY_KEY = {s.key: s for s in SEARCHES}


def no_load_speed_mps(
    motor: MotorParams | None = None, vehicle: VehicleParams | None = None
) -> float:
    """Axle speed at which the back-EMF eats the whole pack: V_pack / k_e · R."""
    m = motor or MotorParams()
    v = vehicle or VehicleParams()
    return m.pack_voltage_v / m.back_emf_v_per_rad_s * v.wheel_radius_m


# --- the runs a probe needs ----------------------------------------------------------------


def _with_controller(s: Scenario, kind: str, **changes: Any) -> Scenario:
    return dataclasses.replace(
        s, controller=dataclasses.replace(s.controller, kind=kind, **changes)
    )


def _with_vehicle(s: Scenario, **changes: float) -> Scenario:
    return dataclasses.replace(s, vehicle=dataclasses.replace(s.vehicle, **changes))


def _push_run(kind: str, impulse_ns: float, height_m: float) -> Scenario:
    push = Push(
        at_s=PUSH_AT_S,
        force_n=impulse_ns / PUSH_DURATION_S,
        duration_s=PUSH_DURATION_S,
        height_m=height_m,
    )
    s = dataclasses.replace(builtin("push"), pushes=(push,), duration_s=PUSH_RUN_S)
    return _with_controller(s, kind)


def runs_for(kind: str, key: str, x: float) -> list[tuple[str, Scenario]]:
    """The (criterion, scenario) runs that must all pass for margin `key` at value x."""
    balance = dataclasses.replace(builtin("balance"), duration_s=BALANCE_RUN_S)
    push = builtin("push")
    if key == "delay_told":
        return [("no-fall", _with_controller(balance, kind, delay_periods=int(x)))]
    if key == "delay_tuned1":
        s = _with_controller(balance, kind, delay_periods=int(x), tuned_delay_periods=1)
        return [("no-fall", s)]
    if key == "noise":
        return [("no-fall", dataclasses.replace(_with_controller(balance, kind), noise_scale=x))]
    if key.startswith("push_"):
        return [("push", _push_run(kind, x, float(key.split("_")[1])))]
    if key == "rate":
        pair = [_with_controller(s, kind, rate_hz=x) for s in (balance, push)]
    elif key.startswith("mass_"):
        pair = [_with_vehicle(_with_controller(s, kind), rider_mass_kg=x) for s in (balance, push)]
    elif key.startswith("L_"):
        pair = [
            _with_vehicle(_with_controller(s, kind), body_cog_height_m=x) for s in (balance, push)
        ]
    elif key == "nominal":
        pair = [_with_controller(s, kind) for s in (balance, push)]
    else:
        raise ValueError(f"unknown margin {key!r}: use one of {', '.join(BY_KEY)} or nominal")
    return [("balance", pair[0]), ("push", pair[1])]


def judge(criterion: str, m: dict[str, Any]) -> str | None:
    """None if the run passes its criterion, else why not."""
    if m["fell"]:
        return "fell"
    if m["ended_early"]:  # cut short upright: no verdict on the margin, so not a pass
        return "ended early"
    sat = m["saturated_fraction"] or 0.0
    if criterion in ("balance", "no-fall") and sat > MAX_SATURATED_FRACTION:
        return f"saturated {100 * sat:.0f} %"
    if criterion in ("balance", "push") and not m["settled"]:
        return "not settled"
    return None


def probe(kind: str, key: str, x: float) -> dict[str, Any]:
    """Run margin `key` at x; stop at the first run that fails."""
    for criterion, scenario in runs_for(kind, key, x):
        traj = run_scenario(scenario)
        m = compute_metrics(traj, scenario)
        why = judge(criterion, m)
        peak_v = float(np.max(np.abs(traj["v"]))) if len(traj) else None
        if why is not None:
            return {"x": x, "ok": False, "why": f"{criterion}: {why}", "peak_speed_mps": peak_v}
    return {"x": x, "ok": True, "why": None, "peak_speed_mps": peak_v}


# --- bisection -----------------------------------------------------------------------------


def _converged(s: Search, good: float, bad: float) -> bool:
    if s.integer:
        return abs(bad - good) <= 1
    width = abs(bad - good)
    return width <= s.abs_tol or width <= s.rel_tol * min(abs(good), abs(bad))


def _midpoint(s: Search, good: float, bad: float) -> float:
    if s.integer:
        return float(int((good + bad) // 2))
    if s.geometric:
        return math.sqrt(good * bad)
    return 0.5 * (good + bad)


def bisect(s: Search, passes: Callable[[float], dict[str, Any]]) -> dict[str, Any]:
    """The bracket [last pass, first fail] between s.good (assumed to pass) and s.bad."""
    probes = []
    far = passes(s.bad)
    probes.append(far)
    if far["ok"]:
        return {"pass": s.bad, "fail": None, "why": None, "probes": probes}
    good, bad, why = s.good, s.bad, far["why"]
    last_good: dict[str, Any] | None = None
    first_bad = far
    while not _converged(s, good, bad):
        mid = _midpoint(s, good, bad)
        r = passes(mid)
        probes.append(r)
        if r["ok"]:
            good, last_good = mid, r
        else:
            bad, why, first_bad = mid, r["why"], r
    return {
        "pass": good,
        "fail": bad,
        "why": why,
        "probes": probes,
        "pass_peak_speed_mps": last_good["peak_speed_mps"] if last_good else None,
        "fail_peak_speed_mps": first_bad["peak_speed_mps"],
    }


def _quiet_worker() -> None:
    # Riders above the paper's rated 85 kg are what the mass search is for.
    logging.getLogger("plant.params").setLevel(logging.ERROR)


def run_search(kind: str, key: str) -> dict[str, Any]:
    _quiet_worker()
    t0 = time.process_time()
    s = BY_KEY[key]
    if key == "rate":
        nominal = probe(kind, key, s.good)
        if not nominal["ok"]:
            # Too slow already at 200 Hz: look for the rate it needs above it.
            up = dataclasses.replace(s, good=MAX_CONTROL_RATE_HZ, bad=s.good, abs_tol=10.0)
            result = bisect(up, lambda x: probe(kind, key, x))
            result["searched_up"] = True
            result["probes"].insert(0, nominal)
        else:
            result = bisect(s, lambda x: probe(kind, key, x))
    else:
        result = bisect(s, lambda x: probe(kind, key, x))
    result.update(kind=kind, key=key, cpu_s=time.process_time() - t0)
    return result


def run_nominal(kind: str) -> dict[str, Any]:
    _quiet_worker()
    return {"kind": kind, **probe(kind, "nominal", 0.0)}


# --- the table -----------------------------------------------------------------------------


def _fmt(s: Search, x: float | None) -> str:
    if x is None:
        return "—"
    if s.integer:
        return f"{int(x)}"
    if s.unit == "m":
        return f"{x:.2f}"
    if s.unit == "×":
        return f"{x:.3g}"
    return f"{x:.0f}"


def cell(s: Search, r: dict[str, Any] | None, nominal_ok: bool) -> str:
    if r is None:
        return "—" if nominal_ok else "fails nominal"
    if r["fail"] is None:
        beyond = "≤" if s.bad < s.good else "≥"
        return f"{beyond} {_fmt(s, r['pass'])} (range end)"
    if r.get("searched_up") and r["pass"] == MAX_CONTROL_RATE_HZ and r["fail"] == s.good:
        return f"> {_fmt(s, s.good)} (needs more)"
    text = f"{_fmt(s, r['pass'])} ({_fmt(s, r['fail'])}: {r['why']})"
    if s.key.startswith("push_") and r.get("fail_peak_speed_mps") is not None:
        text += f"; v_max {r['pass_peak_speed_mps'] or 0:.1f}/{r['fail_peak_speed_mps']:.1f} m/s"
    return text


def table(
    results: dict[tuple[str, str], dict[str, Any]],
    nominal: dict[str, dict[str, Any]],
    kinds: list[str],
    keys: list[str],
) -> str:
    lines = ["| margin | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    for key in keys:
        s = BY_KEY[key]
        row = [cell(s, results.get((k, key)), nominal[k]["ok"]) for k in kinds]
        lines.append(f"| {s.label} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--controllers", nargs="+", default=list(CONTROLLER_KINDS), choices=CONTROLLER_KINDS
    )
    parser.add_argument("--margins", nargs="+", default=list(BY_KEY), choices=list(BY_KEY))
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=Path("docs/margins-table.md"))
    parser.add_argument("--json", type=Path, default=Path("out/margins.json"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    log.setLevel(logging.INFO)
    try:
        from tqdm import tqdm
    except ImportError:  # the progress bar is a nicety
        tqdm = None

    start = time.monotonic()
    kinds, keys = args.controllers, args.margins
    nominal: dict[str, dict[str, Any]] = {}
    results: dict[tuple[str, str], dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=args.workers, initializer=_quiet_worker) as pool:
        for r in pool.map(run_nominal, kinds):
            nominal[r["kind"]] = r
            log.info("nominal %s: %s", r["kind"], "passes" if r["ok"] else r["why"])
        # Every law gets the rate search (it says how fast a failing law must run); the
        # others only start from a nominal point that passes.
        jobs = [(k, key) for k in kinds for key in keys if nominal[k]["ok"] or key == "rate"]
        futures = [pool.submit(run_search, k, key) for k, key in jobs]
        done = as_completed(futures)
        if tqdm is not None:
            done = tqdm(done, total=len(futures), desc="margins", unit="search")
        for f in done:
            r = f.result()
            results[(r["kind"], r["key"])] = r
            # What is done so far, in case the run is cut short.
            _write_json(args.json, nominal, results, time.monotonic() - start, argv)
    elapsed = time.monotonic() - start
    cpu = sum(r["cpu_s"] for r in results.values())
    n_probes = sum(len(r["probes"]) for r in results.values())

    command = _command(argv)
    md = table(results, nominal, kinds, keys)
    nominal_line = "; ".join(
        f"{k}: {'passes' if nominal[k]['ok'] else nominal[k]['why']}" for k in kinds
    )
    footer = (
        f"\n\nNominal (70 kg, L 0.85 m, 200 Hz, 1 period of delay, `balance` and `push`): "
        f"{nominal_line}.\n"
        f"Each cell: last value that passed (first that failed: why). Motors' no-load speed "
        f"{no_load_speed_mps():.2f} m/s. {n_probes} closed-loop runs, {elapsed / 60:.1f} min "
        f"on {args.workers} workers ({cpu / 60:.1f} CPU-min in the searches). "
        f"Command: `{command}`.\n"
    )
    print(md + footer)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        "<!-- written by scripts/margins.py: rerun it rather than edit -->\n\n" + md + footer,
        encoding="utf-8",
    )
    _write_json(args.json, nominal, results, elapsed, argv)
    return 0


def _command(argv: list[str] | None) -> str:
    return " ".join(["python scripts/margins.py", *(argv if argv is not None else sys.argv[1:])])


def _write_json(
    path: Path,
    nominal: dict[str, dict[str, Any]],
    results: dict[tuple[str, str], dict[str, Any]],
    elapsed_s: float,
    argv: list[str] | None,
) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "nominal": nominal,
        "results": [results[k] for k in sorted(results)],
        "elapsed_s": elapsed_s,
        "command": _command(argv),
    }
    path.write_text(json.dumps(doc, indent=1), encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
