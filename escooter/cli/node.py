"""`escooter node`: one board, or the plant, as its own process on the CAN buses."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from escooter.cli.common import (
    PROG,
    CliError,
    add_bus_args,
    add_scenario_args,
    bus_epilog,
    check_specs,
    clock_mode,
    load_scenario,
    writable_dir,
)
from firmware.wheel_driver import SIDES

if TYPE_CHECKING:
    from escooter.keys import Security


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "node",
        help="run one board (or the plant) in this process, on CAN buses",
        description=(
            "Run one emulated board (master, wheel, hmi) or the plant as its own process on "
            "the vehicle and io buses. Boards run until SIGINT/SIGTERM, then send zero torque "
            "and a STOPPED heartbeat; the plant runs the scenario and writes trajectory.csv, "
            "metrics.json and plant.json into --log-dir."
        ),
        epilog=bus_epilog(),
    )
    p.add_argument(
        "kind",
        choices=("master", "wheel", "hmi", "plant", "master_standby"),
        help="which node (master_standby: the hot-standby master, real time only)",
    )
    p.add_argument("--side", choices=SIDES, help="the wheel's side (wheel only)")
    add_bus_args(p)
    add_scenario_args(p)
    p.add_argument("--log-dir", type=Path, metavar="DIR", help="where to write <node>.json")
    p.add_argument(
        "--with-standby",
        action="store_true",
        help="master only: a hot-standby master (master_standby) runs beside it; yield to "
        "its takeover instead of going to FAULT on its frames (real time only)",
    )
    p.add_argument(
        "--expect",
        metavar="NODES",
        help="plant only: the boards to wait for, comma-separated DBC names "
        "(default MASTER,WHEEL_L,WHEEL_R,HMI; '' for none)",
    )
    p.add_argument(
        "--bus-grace",
        type=float,
        metavar="S",
        help="how long a lost bus (adapter unplugged, bus-off) is reopened before the node "
        "stops with zero torque and exits 1 (default: the runtime's BUS_GRACE_S, 2 s)",
    )
    add_auth_args(p)
    p.add_argument("--ready-file", type=Path, metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--done-file", type=Path, metavar="FILE", help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def add_auth_args(p: argparse.ArgumentParser) -> None:
    """--secoc-key / --no-auth, for `escooter node` and `escooter run` alike."""
    p.add_argument(
        "--secoc-key",
        type=Path,
        metavar="FILE",
        help="the boards' shared AES-128 key (32 hex digits, mode 0600) that authenticates "
        "TORQUE_CMD and WHEEL_STATUS_L/R (default: the per-user key, "
        "$XDG_CONFIG_HOME/escooter/secoc.key or ~/.config/escooter/secoc.key, made on "
        "first use; docs/security.md)",
    )
    p.add_argument(
        "--no-auth",
        action="store_true",
        help="authentication off, for hardware without AES: a CRC only, and anyone on the "
        "bus can command torque (a warning says so)",
    )


def security_of(args: argparse.Namespace) -> Security:
    """The `Security` the options ask for; a CliError (exit 2) for a key file that cannot be
    used."""
    from escooter.keys import KeyFileError, Security  # the runtime's imports: only when run

    try:
        return Security.from_options(args.secoc_key, args.no_auth)
    except KeyFileError as error:
        raise CliError(str(error)) from error


def run(args: argparse.Namespace) -> int:
    from escooter.launch import die_with_launcher
    from escooter.node_io import NodeError
    from escooter.runner import run_node

    die_with_launcher()

    if args.kind == "wheel" and args.side is None:
        raise CliError("escooter node wheel needs --side left|right")
    if args.kind != "wheel" and args.side is not None:
        raise CliError(f"--side is for wheel nodes, not {args.kind}")
    if args.with_standby and args.kind != "master":
        raise CliError(f"--with-standby is for the master node, not {args.kind}")
    if args.bus_grace is not None and not 0 < args.bus_grace < float("inf"):
        raise CliError(f"--bus-grace {args.bus_grace}: give a positive number of seconds")
    scenario = load_scenario(args)
    check_specs(args)  # a SPEC's syntax is bad input (exit 2), found before anything starts
    if args.log_dir is not None:
        writable_dir(args.log_dir, "--log-dir")
    security = security_of(args)
    try:
        return run_node(
            args.kind,
            args.side,
            args.vehicle,
            args.io,
            clock_mode(args.mode),
            scenario,
            args.log_dir,
            args.expect,
            ready_file=args.ready_file,
            done_file=args.done_file,
            security=security,
            with_standby=args.with_standby,
            **({} if args.bus_grace is None else {"bus_grace_s": args.bus_grace}),
        )
    except NodeError as e:
        sys.stderr.write(f"{PROG} node {args.kind}: {' '.join(str(e).split())}\n")
        return e.status
