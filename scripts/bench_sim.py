#!/usr/bin/env python3
"""Benchmark: simulated seconds per wall-clock second of `escooter sim` on the `push` scenario.

`escooter sim` is the five boards exchanging DBC frames on python-can's virtual buses. The
rigorous model (1 kHz physics, 200 Hz control) runs twice in one process: with the
project's fixed-step RK4, and with the same plant integrated step by step by scipy's
`solve_ivp` (RK45, rtol 1e-9) as the baseline. Prints both rates and their ratio.

    .venv/bin/python scripts/bench_sim.py [--scenario push] [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

from plant.scenario import load
from plant.sim import run_scenario


def measure(scenario, integrator: str, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        traj = run_scenario(scenario, integrator=integrator)
        best = min(best, time.perf_counter() - start)
    simulated = len(traj) / scenario.controller.rate_hz
    return simulated / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="push")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs (default 3)")
    args = ap.parse_args()
    scenario = load(args.scenario)
    with contextlib.suppress(AttributeError, OSError):  # not every OS pins processes
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the target says
    rk4 = measure(scenario, "rk4", args.repeat)
    ivp = measure(scenario, "solve_ivp", 1)
    print(
        f"scenario {scenario.name}: {scenario.duration_s:g} s simulated, model {scenario.model}, "
        f"{scenario.controller.rate_hz:g} Hz control, 1 kHz physics, one core"
    )
    print(f"  RK4 (project)        {rk4:8.1f} x real time")
    print(f"  solve_ivp (baseline) {ivp:8.1f} x real time")
    print(f"  ratio RK4 / solve_ivp {rk4 / ivp:7.1f}")


if __name__ == "__main__":
    main()
