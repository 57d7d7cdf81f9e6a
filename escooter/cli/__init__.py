"""The `escooter` command: one module per subcommand, each with `add_subparser(subparsers)`
that registers its arguments and sets `func` to the function that runs it, `(args) -> int`
(as cantools' `subparsers/`).

    escooter sim     a scenario in one process: trajectory, metrics, figures
    escooter node    one board (or the plant) as its own process on the CAN buses
    escooter run     the plant and the boards as processes, both buses recorded
    escooter bridge  frames forwarded both ways between two CAN buses
    escooter sweep   a grid and/or a Monte Carlo of `escooter sim` runs, on a pool or Dask
    escooter campaign  the fault matrix injected into real-time rides, as one table
    escooter nmt     a CiA 301 NMT reset on the vehicle bus (clears a latched master loss)

Bad input ends with status 2 and one line `escooter: error: ...` on stderr, never a
traceback.
"""

from __future__ import annotations

import argparse

from escooter.cli import bridge, campaign, nmt, node, run, sim, sweep
from escooter.cli.common import PROG, CliError, error, install_logging
from escooter.exit_codes import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from plant.scenario import ScenarioError

SUBCOMMANDS = (sim, node, run, bridge, sweep, campaign, nmt)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Emulator of Son & Anh's self-balancing two-wheel e-scooter.",
    )
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="also log informational messages"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for subcommand in SUBCOMMANDS:
        subcommand.add_subparser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed its usage message (or --help)
        if e.code is None:
            return EXIT_OK
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    remove_logging = install_logging(args.verbose)
    try:
        return args.func(args)
    except ScenarioError as e:
        error(str(e))
        return EXIT_USAGE
    except CliError as e:
        error(str(e))
        return e.status
    except KeyboardInterrupt:
        error("interrupted")
        return EXIT_INTERRUPTED
    finally:
        remove_logging()
