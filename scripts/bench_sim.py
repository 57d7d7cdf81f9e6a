#!/usr/bin/env python3
"""Benchmark: simulated seconds per CPU second of `escooter sim`, and where the CPU goes.

`escooter sim` is the five boards exchanging DBC frames on in-process python-can buses
under the deterministic lock-step scheduler (`escooter.sim`). The rigorous model (1 kHz
physics, 200 Hz control) runs in one process, pinned to one core: with the project's
fixed-step RK4 (best of --repeat runs), and with the same plant integrated step by step by
scipy's `solve_ivp` as the baseline. Rates are simulated seconds (the scenario's rows; the
1 s calibration hold before t = 0 is run and paid for, not counted) per second of this
process's CPU time (`time.process_time`), so other load on the machine does not count;
the wall-clock rate is printed beside it.

Then one more RK4 run is sampled (SIGPROF every --sample-ms of CPU time) and each sample
is given to the innermost part of the code it was in — codec (can_db, cantools), bus
(python-can, the in-process bus), runtime (node, scheduler), physics (dynamics,
integrator, motor), sensors and rider (sensors, rider, hardware, scenario), estimation
(pitch and yaw filters, filterpy), control (the master's controller, backstepping, yaw PD,
mixer, wheel drive), boards (the boards' logic, the plant board and its recording) — with
library and standard-library frames given to the project frame that called them (numpy
under the filters is estimation). The parts' shares of the samples times the unsampled
run's CPU give ms of CPU per simulated second, beside the budget (1000 / 20 = 50 ms at
20x real time).

    .venv/bin/python scripts/bench_sim.py [--scenario push] [--repeat 3] [--no-parts]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from collections import Counter
from pathlib import Path
from types import FrameType

from escooter.sim import run_scenario
from plant.scenario import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
TARGET_FACTOR = 20.0  # × real time, issue 10

# (part, path prefixes relative to the project root or site-packages), first match wins.
PROJECT_PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("codec", ("can_db/",)),
    ("bus", ("firmware/runtime/inproc.py", "firmware/runtime/loopback.py")),
    ("runtime", ("firmware/runtime/", "escooter/")),
    ("physics", ("plant/dynamics.py", "plant/integrator.py", "plant/motor.py")),
    (
        "sensors and rider",
        ("plant/sensors.py", "plant/rider.py", "plant/hardware.py", "plant/scenario.py"),
    ),
    ("estimation", ("firmware/pitch_filter.py", "firmware/yaw_filter.py")),
    (
        "control",
        (
            "firmware/master.py",
            "firmware/backstepping.py",
            "firmware/design_model.py",
            "firmware/yaw_pd.py",
            "firmware/mixer.py",
            "firmware/wheel_driver.py",
        ),
    ),
    ("boards", ("firmware/", "plant/")),
)
LIBRARY_PARTS: dict[str, str] = {"cantools": "codec", "bitstruct": "codec", "can": "bus"}
PARTS = (*(part for part, _ in PROJECT_PARTS), "other")


def part_of(filename: str) -> str | None:
    """The part a code file belongs to; None for a library or the standard library, whose
    time goes to the project frame that called it."""
    path = Path(filename)
    parts = path.parts
    if "site-packages" in parts:
        package = parts[parts.index("site-packages") + 1].split(".")[0]
        return LIBRARY_PARTS.get(package)
    with contextlib.suppress(ValueError):
        relative = path.resolve().relative_to(ROOT).as_posix()
        for part, prefixes in PROJECT_PARTS:
            if relative.startswith(prefixes):
                return part
    return None  # the standard library, scripts, tests: look further out


class PartSampler:
    """SIGPROF every `interval_s` of CPU time; each sample to the innermost part's count."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self.samples: Counter[str] = Counter()
        self._parts: dict[str, str | None] = {}

    def _on_sample(self, signum: int, frame: FrameType | None) -> None:
        parts = self._parts
        while frame is not None:
            filename = frame.f_code.co_filename
            part = parts.get(filename, "?")
            if part == "?":
                part = parts[filename] = part_of(filename)
            if part is not None:
                self.samples[part] += 1
                return
            frame = frame.f_back
        self.samples["other"] += 1

    def __enter__(self) -> PartSampler:
        signal.signal(signal.SIGPROF, self._on_sample)
        signal.setitimer(signal.ITIMER_PROF, self.interval_s, self.interval_s)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.setitimer(signal.ITIMER_PROF, 0.0, 0.0)
        signal.signal(signal.SIGPROF, signal.SIG_DFL)


def simulated_s(scenario: Scenario, rows: int) -> float:
    return rows / scenario.controller.rate_hz


def measure(scenario: Scenario, integrator: str, repeat: int) -> tuple[float, float]:
    """(best CPU seconds, best wall seconds) per simulated second."""
    cpu = wall = float("inf")
    for _ in range(repeat):
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        traj = run_scenario(scenario, integrator=integrator)
        cpu = min(cpu, time.process_time() - start_cpu)
        wall = min(wall, time.perf_counter() - start_wall)
    simulated = simulated_s(scenario, len(traj))
    return cpu / simulated, wall / simulated


def parts(scenario: Scenario, interval_s: float) -> Counter[str]:
    with PartSampler(interval_s) as sampler:
        run_scenario(scenario)
    return sampler.samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="push")
    ap.add_argument("--repeat", type=int, default=3, help="best of N RK4 runs (default 3)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the solve_ivp run")
    ap.add_argument("--no-parts", action="store_true", help="skip the sampled run")
    ap.add_argument("--sample-ms", type=float, default=1.0, help="CPU ms between samples")
    args = ap.parse_args()
    scenario = load(args.scenario)
    with contextlib.suppress(AttributeError, OSError):  # not every OS pins processes
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the target says
    rk4_cpu, rk4_wall = measure(scenario, "rk4", args.repeat)
    print(
        f"scenario {scenario.name}: {scenario.duration_s:g} s simulated, model {scenario.model}, "
        f"{scenario.controller.rate_hz:g} Hz control, 1 kHz physics, one core"
    )
    print(
        f"  RK4 (project)         {1 / rk4_cpu:7.1f} x real time on CPU time "
        f"({1e3 * rk4_cpu:.0f} ms of CPU per simulated s; wall clock {1 / rk4_wall:.1f} x)"
    )
    if not args.no_baseline:
        ivp_cpu, ivp_wall = measure(scenario, "solve_ivp", 1)
        print(
            f"  solve_ivp (baseline)  {1 / ivp_cpu:7.1f} x real time on CPU time "
            f"(wall clock {1 / ivp_wall:.1f} x)"
        )
        print(f"  ratio RK4 / solve_ivp {ivp_cpu / rk4_cpu:7.1f}")
    if args.no_parts:
        return
    samples = parts(scenario, args.sample_ms * 1e-3)
    total = sum(samples.values())
    if total == 0:
        print("  no samples: the run was shorter than one sampling interval", file=sys.stderr)
        return
    budget = 1e3 / TARGET_FACTOR
    print(
        f"  CPU per simulated second by part ({total} samples every {args.sample_ms:g} ms of "
        f"CPU; budget {budget:.0f} ms at {TARGET_FACTOR:g}x):"
    )
    for part in PARTS:
        share = samples.get(part, 0) / total
        print(f"    {part:<18} {1e3 * rk4_cpu * share:6.1f} ms  {100 * share:5.1f} %")
    print(f"    {'total':<18} {1e3 * rk4_cpu:6.1f} ms")


if __name__ == "__main__":
    main()
