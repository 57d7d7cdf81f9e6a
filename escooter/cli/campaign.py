"""`escooter campaign`: the fault matrix against real-time rides, as one table."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from escooter.cli.common import CliError
from escooter.exit_codes import EXIT_OK, EXIT_USAGE


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "campaign",
        help="inject every fault of the safety matrix into real-time rides and tabulate them",
        description=(
            "Runs each probe (kill -9 of each node, SIGSTOP of the master, rogue torque, "
            "replay, duplicate node id, fuzz, two instances, the launcher's SIGTERM, a full "
            "disk) against its own `escooter run --mode realtime --scenario ride` on private "
            "loopback ports of this host, and prints one table: detection time, reaction "
            "time (to zero torque), attacker frames that reached a motor, fell, exit code. "
            "About 30 s a probe."
        ),
    )
    p.add_argument("--only", nargs="+", metavar="WORD", help="the probes whose names contain WORD")
    p.add_argument("--list", action="store_true", help="list the probes and exit")
    p.add_argument(
        "--out", type=Path, default=Path("out/campaign"), help="the rides' logs (out/campaign)"
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON, not a table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from escooter.campaign.report import names, run_campaign, select, table

    if args.list:
        print("\n".join(names()))
        return EXIT_OK
    try:
        chosen = select(args.only)
    except ValueError as e:
        raise CliError(f"campaign: {e}", EXIT_USAGE) from e
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"campaign: cannot write --out {args.out}: {e.strerror}", EXIT_USAGE) from e
    rows = run_campaign(chosen, args.out, progress=not args.json)
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in rows], indent=2))
    else:
        print(table(rows))
    return EXIT_OK
