"""One board in its own process: `escooter node KIND`.

`run_node` builds the board a scenario asks for (`escooter.bench.make_boards`, the same
objects `escooter sim` runs in-process), opens its buses (`escooter.node_io`), binds them
with a `firmware.runtime.node.Node` and runs it:

- master, wheel, hmi: until SIGINT/SIGTERM, then the node's stop path (zero torque, a
  STOPPED heartbeat). The HMI draws its LCD on stdout (`HmiDisplay`).
- plant: `escooter.plant_runner.run_plant` waits for the boards' boot-up and clocks the
  run (lock-step: its ticks; real time: its TICK task).

Every node buses: both. The boards need the io bus (their ADC, encoder and motor wiring,
and the lock-step clock) and the vehicle bus (the scooter's own CAN); the plant listens on
the vehicle bus as a bench does (what the master reports) and to see the boards come up.

A bus lost while a node runs (an adapter unplugged, bus-off: see "Lost buses" in
`firmware.runtime.node`) is reopened from its SPEC for `bus_grace_s`; one that does not
come back stops the node cleanly (zero torque, a STOPPED heartbeat where it can still be
sent) and `run_node` raises `NodeError`: one line with the bus, its SPEC and what happened.
An SLCAN adapter that comes back under another name (/dev/ttyACM1 for /dev/ttyACM0) is not
found again: name it by a path that survives a replug (/dev/serial/by-id/...).

On exit a node writes ``<log_dir>/<name>.json``; the plant also writes
``trajectory.csv`` and ``metrics.json`` there.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import can_db
from escooter.bench import make_boards
from escooter.exit_codes import EXIT_OK, EXIT_USAGE
from escooter.keys import KeyFileError, Security
from escooter.node_io import NodeError, bus_lost_error, open_buses, reopener, write_json
from escooter.plant_runner import run_plant
from escooter.process_priority import prioritise, quiet_garbage_collector
from firmware.boards.base import IO, VEHICLE, Board
from firmware.boards.hmi import HmiBoard
from firmware.boards.standby import PrimaryMasterBoard, StandbyMasterBoard
from firmware.runtime.bus import BusSpec
from firmware.runtime.clock import Mode
from firmware.runtime.node import BUS_GRACE_S, Node
from firmware.runtime.waiting import MAX_WAIT_S
from firmware.wheel_driver import SIDES
from plant.board import PlantBoard
from plant.scenario import Scenario

log = logging.getLogger(__name__)

KINDS = ("master", "wheel", "hmi", "plant", "master_standby")
BOARD_NODES = ("MASTER", "WHEEL_L", "WHEEL_R", "HMI")  # the DBC names; the plant's --expect
HMI_POLL_S = 0.05
HMI_VIEW_PERIOD_S = 0.05  # how often the HMI's LCD view is built (node time)


@dataclass(frozen=True)
class NodeChoice:
    """Which board of `make_boards` a node runs, and its file name in the log dir."""

    kind: str
    side: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise NodeError(f"unknown node kind {self.kind!r}: use one of {', '.join(KINDS)}", 2)
        if self.kind == "wheel" and self.side not in SIDES:
            raise NodeError(f"a wheel node needs --side {'|'.join(SIDES)}", EXIT_USAGE)

    @property
    def attr(self) -> str:
        """The `escooter.bench.Boards` field, also the node's log name (wheel_left, ...)."""
        return f"wheel_{self.side}" if self.kind == "wheel" else self.kind


def parse_expect(text: str | None) -> tuple[str, ...]:
    """`--expect`: comma-separated DBC node names (MASTER,WHEEL_L,...); '' means none."""
    if text is None:
        return BOARD_NODES
    names = tuple(n.strip().upper() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in can_db.NODE_IDS]
    if unknown:
        raise NodeError(
            f"--expect {text!r}: unknown node(s) {', '.join(unknown)}; "
            f"use a comma-separated subset of {','.join(BOARD_NODES)}",
            2,
        )
    return names


def run_board(
    node: Node,
    board: Board,
    name: str,
    log_dir: Path | None,
    specs: Mapping[str, BusSpec] | None = None,
) -> int:
    """A board's life: run until SIGINT/SIGTERM (the HMI also draws its LCD on stdout).

    :raises NodeError: a bus was lost for good (the node has stopped cleanly first).
    """
    try:
        if isinstance(board, HmiBoard):
            from escooter.hmi_display import HmiDisplay

            display = HmiDisplay(sys.stdout)
            node.start()
            try:
                next_view = -math.inf
                while not node.stop_requested:
                    node.poll(HMI_POLL_S)
                    # An LCD refreshes at tens of hertz: building the view after every
                    # frame would cost the control chain's processes a core for nothing.
                    if node.now >= next_view:
                        display.show(board.view(), node.now)
                        next_view = node.now + HMI_VIEW_PERIOD_S
            finally:
                node.stop_node()
                display.show(board.view(), node.now)  # the last state, skipped or not
                display.close()
        elif isinstance(board, StandbyMasterBoard):
            _run_standby(node, board)
        else:
            node.run()
    finally:
        if log_dir is not None:
            write_json(
                log_dir / f"{name}.json",
                {"node": name, "pid": os.getpid(), "stats": node.stats.as_dict()},
            )
    error = bus_lost_error(node, name, specs or {})
    if error is not None:
        raise error
    return EXIT_OK


def _run_standby(node: Node, board: StandbyMasterBoard) -> None:
    """`Node.run` for the hot-standby master, which at its takeover gets the master's
    real-time priority: it is the master now, and the chain goes through it."""
    node.start()
    raised = False
    try:
        while not node.stop_requested:
            node.poll(MAX_WAIT_S)
            if board.took_over and not raised:
                raised = True
                prioritise("master", node.mode)
    finally:
        node.stop_node()


def run_node(
    kind: str,
    side: str | None,
    vehicle_spec: str | BusSpec | None,
    io_spec: str | BusSpec | None,
    mode: Mode,
    scenario: Scenario,
    log_dir: Path | None,
    expect: str | Sequence[str] | None,
    *,
    ready_file: Path | None = None,
    done_file: Path | None = None,
    bus_grace_s: float = BUS_GRACE_S,
    security: Security | None = None,
    with_standby: bool = False,
) -> int:
    """Run one node in this process; returns the exit status.

    :param expect: the plant's boards to wait for: DBC names, as a list or comma-separated
        (None: all four).
    :param ready_file: the plant writes its pid there once it listens on the vehicle bus.
    :param done_file: the plant writes it at the scenario's end and ticks on (`run_plant`).
    :param bus_grace_s: how long a lost bus is reopened before the node stops.
    :param security: the node's SecOC key or authentication off (`escooter.keys`); None:
        the per-user key, made on first use.
    :param with_standby: the master only: a hot-standby master runs beside it, so it
        yields to its takeover (`firmware.boards.standby.PrimaryMasterBoard`).
    :raises NodeError: a bus that cannot be opened, bad arguments, a board that never came,
        a bus lost and not back within `bus_grace_s`.
    """
    choice = NodeChoice(kind, side)
    expected = parse_expect(expect) if expect is None or isinstance(expect, str) else tuple(expect)
    board = getattr(make_boards(scenario, mode), choice.attr)
    if board is None:  # the hot-standby master (firmware/boards/standby.py)
        raise NodeError(
            f"{choice.attr} runs in real time only (--mode realtime): in lock-step a master "
            "that stops stops the plant's clock, so there is no silence to take over from",
            EXIT_USAGE,
        )
    if with_standby:
        if choice.kind != "master" or mode is not Mode.REALTIME:
            raise NodeError(
                "--with-standby is for the master in real time (--mode realtime): the "
                "standby runs in real time only",
                EXIT_USAGE,
            )
        board = PrimaryMasterBoard(board)
    buses, specs = open_buses(vehicle_spec, io_spec)
    log.info("%s: vehicle bus %s, io bus %s", choice.attr, specs[VEHICLE], specs[IO])
    try:
        if security is None:
            try:
                security = Security.from_options()
            except KeyFileError as error:
                raise NodeError(str(error), EXIT_USAGE) from error
        security.announce(choice.attr)
        node = Node(
            board,
            buses,
            mode,
            codecs=security.codecs(board.node),
            reopen=reopener(specs),
            bus_grace_s=bus_grace_s,
        )
    except Exception:
        for bus in {id(b): b for b in buses.values()}.values():
            bus.shutdown()
        raise
    node.install_signal_handlers()
    prioritise(choice.attr, mode)
    quiet_garbage_collector()
    if isinstance(board, PlantBoard):
        return run_plant(
            node, board, scenario, mode, expected, log_dir, ready_file, specs, done_file
        )
    return run_board(node, board, choice.attr, log_dir, specs)
