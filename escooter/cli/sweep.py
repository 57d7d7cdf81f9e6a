"""`escooter sweep`: many `escooter sim` runs over a grid and/or a Monte Carlo of scenario
fields, on a local process pool or a Dask cluster; results.csv, summary.csv, figures."""

from __future__ import annotations

import argparse
import logging
import shlex
from pathlib import Path

from escooter.cli.common import PROG, CliError, writable_dir
from escooter.exit_codes import EXIT_FAILURE, EXIT_OK

log = logging.getLogger(__name__)


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return n


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="run a grid and/or a Monte Carlo of scenarios; results.csv, summary, figures",
        description=(
            "Run every run of a sweep file (a base scenario, fields set on it, a [grid] of "
            "values and a [monte_carlo] of draws; docs/sweep.md), each one `escooter sim` of "
            "the closed loop, on all cores (or --workers, or a Dask cluster with --dask). "
            "Rows go to DIR/results.csv as runs end; a stopped sweep started again with the "
            "same file and seed runs only what is missing. At the end: DIR/summary.csv (per "
            "controller: survival rate, metric percentiles), survival_map.png, metrics.png."
        ),
        epilog=(
            "A run's seed comes from the sweep's seed and the run's index, so each row can "
            "be run alone: --rerun INDEX writes that run's scenario to DIR/rerun/ and prints "
            "the `escooter sim` command that gives the same metrics."
        ),
    )
    p.add_argument("file", type=Path, metavar="FILE.toml", help="the sweep file")
    p.add_argument(
        "--workers",
        type=_positive_int,
        metavar="N",
        help="local worker processes (default: all cores; 1 runs in this process)",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run on the Dask distributed scheduler at ADDRESS (tcp://HOST:8786) instead",
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output directory (default: out/sweep-<name>)"
    )
    p.add_argument("--seed", type=int, metavar="N", help="the sweep's seed (default: the file's)")
    p.add_argument(
        "--rerun",
        type=int,
        metavar="INDEX",
        help="write run INDEX's scenario file and print the escooter sim command; run nothing",
    )
    p.set_defaults(func=run)


def _rerun(spec, out_dir: Path, index: int) -> int:
    import tomli_w

    run_ = spec.run(index)
    scenario = spec.scenario(run_)  # checks it, as the sweep did
    path = out_dir / "rerun" / f"{scenario.name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ", ".join(f"{k} = {v!r}" for k, v in run_.fields.items()) or "no swept fields"
    header = (
        f"# Run {index} of the sweep {spec.path} (id {spec.sweep_id}): {fields}; seed "
        f"{run_.seed}.\n# `{PROG} sim --scenario {path}` gives the metrics of its row in "
        "results.csv.\n"
    )
    path.write_text(header + tomli_w.dumps(spec.document(run_)), encoding="utf-8")
    print(f"{PROG} sim --scenario {shlex.quote(str(path))}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    from escooter.sweep.engine import WorkerError, run_sweep
    from escooter.sweep.report import format_summary, write_report
    from escooter.sweep.results import read_rows
    from escooter.sweep.spec import load_sweep

    spec = load_sweep(args.file, seed=args.seed)
    out_dir: Path = args.out if args.out is not None else Path("out") / f"sweep-{spec.name}"
    if args.rerun is not None:
        return _rerun(spec, out_dir, args.rerun)
    if args.dask is not None and args.workers is not None:
        raise CliError("--workers is for the local pool; a Dask cluster has its own workers")
    writable_dir(out_dir, "--out")  # before the first run, not at its first row

    try:
        outcome = run_sweep(spec, out_dir, workers=args.workers, dask_address=args.dask)
    except KeyboardInterrupt:
        log.warning(
            "stopped: the runs that ended are in %s; the same command resumes",
            out_dir / "results.csv",
        )
        raise
    except WorkerError as e:
        raise CliError(str(e), EXIT_FAILURE) from e
    except OSError as e:
        raise CliError(f"cannot write to {str(out_dir)!r}: {e.strerror or e}") from e

    rows = read_rows(out_dir / "results.csv")
    summary, files = write_report(rows, out_dir)
    if outcome.already_done:
        print(f"resumed      {outcome.already_done} of {outcome.total} runs were already done")
    rate = outcome.ran / outcome.wall_s if outcome.wall_s > 0 else 0.0
    print(
        f"sweep        {spec.name} (id {spec.sweep_id}): {outcome.ran} runs in "
        f"{outcome.wall_s:.1f} s ({rate:.2f} runs/s), {len(rows)} of {outcome.total} in "
        "results.csv"
    )
    print(format_summary(summary))
    print(f"files        {out_dir}/: results.csv, {', '.join(f.name for f in files)}")
    print(f"rerun a row  {PROG} sweep {shlex.quote(str(args.file))} --rerun INDEX")
    for message in outcome.error_messages[:5]:
        log.warning("%s", message)
    if outcome.errors:
        log.warning("%d runs raised an error (column 'error' of results.csv)", outcome.errors)
        return EXIT_FAILURE
    return EXIT_OK
