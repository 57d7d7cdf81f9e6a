#!/usr/bin/env python3
"""Where the paper's law holds and where it fails, next to the robust one.

Runs the `push` scenario (or --scenario) on the rigorous plant for each controller, control
rate, bus delay and rider mass, with the real sensors and filters in the loop, and prints
one row per run: fell, max tilt, settling time, saturated fraction, final ĝ.

    .venv/bin/python scripts/compare_controllers.py [--scenario push] [--rates 200 500]
        [--delays 0 1 2] [--riders 40 70 100] [--push-height 1.0]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import replace

from escooter.sim import run_scenario
from plant.metrics import compute_metrics
from plant.params import VehicleParams
from plant.scenario import ControllerSpec, load


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="push")
    ap.add_argument("--kinds", nargs="+", default=["paper", "robust"])
    ap.add_argument("--rates", nargs="+", type=float, default=[200.0, 500.0])
    ap.add_argument("--delays", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--riders", nargs="+", type=float, default=[40.0, 70.0, 100.0])
    ap.add_argument("--heights", nargs="+", type=float, default=[0.85], help="L values [m]")
    args = ap.parse_args()
    base = load(args.scenario)
    print(
        f"{'ctrl':7}{'Hz':>5}{'delay':>6}{'rider':>6}{'L':>6}  {'fell':5}{'max°':>7}"
        f"{'settle s':>9}{'sat %':>7}{'ĝ end':>8}"
    )
    runs = list(itertools.product(args.kinds, args.rates, args.delays, args.riders, args.heights))
    for i, (kind, rate, delay, rider, L) in enumerate(runs, 1):
        s = replace(
            base,
            controller=ControllerSpec(kind=kind, rate_hz=rate, delay_periods=delay),
            vehicle=VehicleParams(
                **{**base.vehicle.__dict__, "rider_mass_kg": rider, "body_cog_height_m": L}
            ),
        )
        m = compute_metrics(run_scenario(s), s)
        settle = "-" if m["settle_time_s"] is None else f"{m['settle_time_s']:.2f}"
        if not m["settled"]:
            settle = "never"
        print(
            f"{kind:7}{rate:5.0f}{delay:6d}{rider:6.0f}{L:6.2f}  {str(m['fell']):5}"
            f"{m['max_tilt_deg']:7.2f}{settle:>9}{100 * m['saturated_fraction']:7.1f}"
            f"{m['ghat_final']:8.2f}",
            flush=True,
        )
        print(f"[{i}/{len(runs)}]", file=sys.stderr, end="\r")


if __name__ == "__main__":
    main()
