"""`escooter bridge`: frames forwarded both ways between two CAN buses."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from escooter.cli.common import PROG, CliError
from escooter.exit_codes import EXIT_FAILURE, EXIT_OK


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bridge",
        help="forward frames both ways between two CAN buses (e.g. an adapter and the fallback)",
        description=(
            "Repeat every frame of bus A on bus B and every frame of B on A, once: frames the "
            "bridge sent that come back as echoes are not forwarded again, error frames are "
            "counted and not forwarded. Runs until SIGINT/SIGTERM (exit 0) or --duration, then "
            "prints the counters."
        ),
        epilog=(
            "SPECs as for `escooter node`, e.g. `escooter bridge socketcan:can0@1000000 "
            "loopback:239.74.67.1,port=43110`. Keep bridged buses a tree: two bridges between "
            "the same buses repeat every frame."
        ),
    )
    p.add_argument("a", metavar="A_SPEC", help="one bus, INTERFACE[:CHANNEL][@BITRATE][,k=v...]")
    p.add_argument("b", metavar="B_SPEC", help="the other bus")
    p.add_argument(
        "--role",
        choices=("vehicle", "io"),
        default="vehicle",
        help="which scooter bus the pair carries: a bare `loopback` SPEC is its default group "
        "(default: vehicle)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the counters as JSON on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from escooter.bridge import BridgeConfig, BridgeError, run_bridge
    from firmware.runtime.bus import BusOpenError, SpecError

    if args.duration is not None and not 0 < args.duration < float("inf"):
        raise CliError(f"--duration {args.duration}: give a positive number of seconds")

    def started(bridge: Any) -> None:
        # Also the sign, for scripts and tests, that both buses are open.
        sys.stderr.write(f"{PROG} bridge: forwarding {bridge.a.label} <-> {bridge.b.label}\n")
        sys.stderr.flush()

    try:
        stats = run_bridge(BridgeConfig(args.a, args.b, args.role), args.duration, started)
    except SpecError as e:
        raise CliError(f"bridge: {e}") from e
    except (BusOpenError, BridgeError) as e:
        raise CliError(f"bridge: {e}", EXIT_FAILURE) from e
    print(json.dumps(stats.to_dict(), indent=2) if args.json else stats.summary())
    return EXIT_OK
