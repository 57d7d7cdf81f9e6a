"""Runs per second of `escooter sweep` on the local process pool against one process.

    .venv/bin/python scripts/bench_sweep.py [--runs 16] [--duration 0.5] [--workers N]

The same short sweep (push scenarios, two laws, random riders and pushes) runs twice: in
this process, one run after another (--workers 1), then on the pool (default: all cores).
Each timing covers the whole sweep, the pool's start-up included; the two results.csv must
be the same row for row (a row that differs is printed with its columns). A run here is
mostly its fixed cost (building the boards, the master's calibration), so this measures
the pool's scaling, not the simulator's speed (scripts/bench_sim.py does that).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from escooter.sweep.engine import default_workers, run_sweep  # noqa: E402
from escooter.sweep.results import read_rows  # noqa: E402
from escooter.sweep.spec import load_sweep  # noqa: E402

SWEEP = """
name = "bench"
base = "push"
seed = 3
[set]
duration_s = {duration}
"push.0.at_s" = 0.2
[grid]
"controller.kind" = ["paper", "robust"]
[monte_carlo]
runs = {samples}
"vehicle.rider_mass_kg" = {{ uniform = [50.0, 85.0] }}
"push.0.force_n" = {{ uniform = [-2000.0, 2000.0] }}
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=16, help="runs per sweep (even; default 16)")
    ap.add_argument("--duration", type=float, default=0.5, help="simulated s per run (0.5)")
    ap.add_argument("--workers", type=int, default=default_workers(), help="pool size")
    args = ap.parse_args()
    if args.workers < 2:
        ap.error("--workers must be at least 2: the pool is compared with one process")
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        file = Path(tmp) / "bench.toml"
        file.write_text(SWEEP.format(duration=args.duration, samples=max(args.runs // 2, 1)))
        spec = load_sweep(file)
        rates = {}
        for label, workers in (("one process", 1), (f"pool of {args.workers}", args.workers)):
            out = Path(tmp) / f"w{workers}"
            start = time.perf_counter()
            outcome = run_sweep(spec, out, workers=workers)
            wall = time.perf_counter() - start
            rates[workers] = outcome.ran / wall
            print(
                f"{label:<14} {outcome.ran} runs of {args.duration:g} s in {wall:6.1f} s: "
                f"{rates[workers]:.3f} runs/s"
            )
        one, pool = (read_rows(Path(tmp) / f"w{w}" / "results.csv") for w in (1, args.workers))
        same = one == pool
        for a, b in zip(one, pool, strict=True):
            differ = [k for k in a if a[k] != b[k]]
            if differ:
                print(f"run {a['index']} differs in {', '.join(differ)}")
    print(
        f"speed-up      {rates[args.workers] / rates[1]:.2f}x on {args.workers} workers "
        f"({default_workers()} cores here); results.csv identical: {'yes' if same else 'NO'}"
    )
    # A pool is only faster on idle cores: say how busy the machine was.
    print(f"load average  {os.getloadavg()[0]:.1f} at the end (over the last minute)")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
