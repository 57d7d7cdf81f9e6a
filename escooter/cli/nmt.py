"""`escooter nmt reset [NODE]`: CiA 301's NMT reset from the host, as an NMT master does.

The documented way (docs/faults.md, "NMT") to clear the boards' latched faults at rest,
beside the HMI's 2 s button press: one NMT_NODE_CONTROL frame (ID 0) on the vehicle bus,
the same as ``cansend vcan0 000#8100``. An NMT frame carries no MAC, so while the scooter
balances the master and the wheels refuse it and send EMCY NMT_REFUSED, which `candump`
or the HMI shows.
"""

from __future__ import annotations

import argparse
import sys

from escooter.cli.common import PROG, CliError
from escooter.exit_codes import EXIT_FAILURE, EXIT_OK

NMT_COMMAND = "NMT_NODE_CONTROL"
ALL = "all"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from can_db import NODE_IDS

    p = subparsers.add_parser(
        "nmt",
        help="send a CiA 301 NMT reset on the vehicle bus (clears latched faults at rest)",
        description=(
            "Send one NMT node-control frame (CAN ID 0x000, can_db/escooter.dbc "
            "NMT_NODE_CONTROL): RESET_NODE, or RESET_COMMUNICATION with --communication, to "
            "NODE or to all nodes. At rest the boards clear their latched faults and restart "
            "(a boot-up heartbeat, then OPERATIONAL); while the scooter balances they refuse "
            "it and send EMCY NMT_REFUSED."
        ),
        epilog=(
            "The same frame by hand: `cansend vcan0 000#8100` (RESET_NODE, all nodes), "
            "`000#8102` (WHEEL_L only). On the loopback fallback give the --vehicle SPEC the "
            "ride prints."
        ),
    )
    p.add_argument("action", choices=("reset",), help="what to send")
    p.add_argument(
        "node",
        nargs="?",
        default=ALL,
        choices=(ALL, *NODE_IDS),
        help="the node addressed (default: all, node id 0)",
    )
    p.add_argument(
        "--communication",
        action="store_true",
        help="RESET_COMMUNICATION instead of RESET_NODE (a wheel treats both alike)",
    )
    p.add_argument(
        "--vehicle",
        metavar="SPEC",
        help="vehicle bus, INTERFACE[:CHANNEL][@BITRATE][,key=value...] (default: as "
        "`escooter node`: config context 'vehicle', else socketcan:vcan0, else the fallback)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import can

    from can_db import NODE_IDS, load_vehicle
    from can_db.codec import Codec
    from firmware.runtime.bus import BusOpenError, SpecError, open_bus, resolve_spec

    command = "RESET_COMMUNICATION" if args.communication else "RESET_NODE"
    node_id = 0 if args.node == ALL else NODE_IDS[args.node]
    try:
        spec = resolve_spec("vehicle", args.vehicle)
    except SpecError as e:
        raise CliError(f"--vehicle {args.vehicle}: {e}") from e
    frame = Codec(load_vehicle()).encode(NMT_COMMAND, {"COMMAND": command, "NODE_ID": node_id})
    wire = f"{frame.arbitration_id:03X}#{bytes(frame.data).hex().upper()}"
    try:
        bus = open_bus(spec, "vehicle")
    except BusOpenError as e:
        raise CliError(str(e), EXIT_FAILURE) from e
    try:
        bus.send(frame, timeout=1.0)
    except can.CanError as e:
        raise CliError(f"sending {wire} on {spec} failed: {e}", EXIT_FAILURE) from e
    finally:
        bus.shutdown()
    target = "all nodes" if node_id == 0 else f"{args.node} (node id {node_id})"
    sys.stderr.write(f"{PROG} nmt: sent {command} to {target} ({wire}) on {spec}\n")
    return EXIT_OK
