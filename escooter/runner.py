"""One board in its own process: `escooter node KIND`.

`run_node` builds the board a scenario asks for (`escooter.bench.make_boards`, the same
objects `escooter sim` runs in-process), opens its buses, binds them with a
`firmware.runtime.node.Node` and runs it:

- master, wheel, hmi: until SIGINT/SIGTERM, then the node's stop path (zero torque, a
  STOPPED heartbeat). The HMI draws its LCD on stdout (`HmiDisplay`).
- plant, lock-step: waits until the expected boards have said they are up (a heartbeat of
  each on the vehicle bus; in lock-step a board sends only its boot-up heartbeat before the
  first tick, so the plant must be listening before the boards start: `ready_file` tells a
  launcher when it is), then publishes tick 0 and lets the boards clock it. A tick whose
  two drive frames do not come within `RESEND_TIMEOUT_S` is sent again (a frame lost on
  the multicast fallback), and counted.
- plant, real time: its TICK task paces the plant at the control period.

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

import contextlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

import can_db
from can_db.codec import Codec
from escooter.bench import make_boards
from escooter.exit_codes import EXIT_FAILURE, EXIT_OK, EXIT_USAGE
from escooter.keys import KeyFileError, Security
from escooter.process_priority import prioritise, quiet_garbage_collector
from firmware.boards.base import IO, VEHICLE, Board
from firmware.boards.hmi import HmiBoard
from firmware.boards.standby import PrimaryMasterBoard, StandbyMasterBoard
from firmware.runtime.bus import BusOpenError, BusSpec, SpecError, open_bus, resolve_spec
from firmware.runtime.clock import Mode
from firmware.runtime.node import BUS_ERRORS, BUS_GRACE_S, Node
from firmware.runtime.stats import percentiles_ms
from firmware.runtime.waiting import MAX_WAIT_S
from firmware.wheel_driver import SIDES
from plant.board import PlantBoard
from plant.scenario import Scenario

log = logging.getLogger(__name__)

KINDS = ("master", "wheel", "hmi", "plant", "master_standby")
BOARD_NODES = ("MASTER", "WHEEL_L", "WHEEL_R", "HMI")  # the DBC names; the plant's --expect
# Lock-step: wall time without a new tick before it is sent again. At least this, and at
# least RESEND_LATENCY_FACTOR times the typical tick latency so far: a slow machine (the
# QEMU guest ticks in ~60 ms) would otherwise re-send every tick, a fast one waits 15 ms.
RESEND_TIMEOUT_S = 0.015
RESEND_LATENCY_FACTOR = 8.0
# How long the plant waits for the boards' boot-up heartbeats. Imports alone take ~45 s in
# the QEMU guest of scripts/vcan_vm.sh on a healthy host, and over 120 s on a slow one (a
# board's start-up is ~3.7 s of CPU on the host, the guest runs Python 20-100x slower); a
# board that dies meanwhile is reported by the launcher at once, not after this wait.
BOOT_TIMEOUT_S = 600.0
# Real time under a launcher: the longest the plant ticks on after the scenario's end while
# the boards are stopped in order (each gets KILL_AFTER_S there; four of them fit).
LINGER_MAX_S = 15.0
LOOP_WAIT_S = 0.005  # the plant's poll slice in lock-step
HMI_POLL_S = 0.05
HMI_VIEW_PERIOD_S = 0.05  # how often the HMI's LCD view is built (node time)


class NodeError(Exception):
    """A node that cannot run; the message is one line: what is wrong and what to do."""

    def __init__(self, message: str, status: int = EXIT_FAILURE) -> None:
        super().__init__(message)
        self.status = status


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


def reopener(specs: Mapping[str, BusSpec]) -> Callable[[str], can.BusABC]:
    """What a `Node` calls to reopen a lost bus: the role's SPEC opened again."""

    def reopen(role: str) -> can.BusABC:
        try:
            return open_bus(specs[role], role)
        except BusOpenError as error:
            # Reported beside the SPEC and a remedy already: the cause alone is what is new.
            cause = error.__cause__ or error
            raise can.CanInitializationError(" ".join(str(cause).split())) from error

    return reopen


def bus_lost_error(node: Node, name: str, specs: Mapping[str, BusSpec]) -> NodeError | None:
    """The one line for a node that stopped because a bus was lost, or None."""
    failure = node.failure
    if failure is None:
        return None
    buses = " and ".join(f"{role} bus {specs.get(role, '?')}" for role in failure.roles)
    if failure.attempts:
        tried = f"{failure.attempts} reopen attempts failed, the last: {failure.last_error}"
    else:
        tried = "nothing reopened it"
    return NodeError(
        f"{name} stopped with zero torque: lost the {buses} ({failure.cause}), not back "
        f"within {failure.lost_for_s:.1f} s ({tried}); check the adapter, its cable and "
        "termination, then start the node again"
    )


def open_buses(
    vehicle_spec: str | BusSpec | None, io_spec: str | BusSpec | None
) -> tuple[dict[str, can.BusABC], dict[str, BusSpec]]:
    """Resolve and open both buses (one object for both roles when the SPECs agree).

    :raises NodeError: one line, the `BusOpenError` or `SpecError` message.
    """
    specs: dict[str, BusSpec] = {}
    buses: dict[str, can.BusABC] = {}
    try:
        specs[VEHICLE] = resolve_spec(VEHICLE, vehicle_spec)
        specs[IO] = resolve_spec(IO, io_spec)
        buses[VEHICLE] = open_bus(specs[VEHICLE], VEHICLE)
        if str(specs[IO]) == str(specs[VEHICLE]):
            buses[IO] = buses[VEHICLE]  # one physical bus carries both databases
        else:
            buses[IO] = open_bus(specs[IO], IO)
    except (BusOpenError, SpecError) as error:
        for bus in {id(b): b for b in buses.values()}.values():
            bus.shutdown()
        raise NodeError(str(error)) from error
    return buses, specs


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """:raises NodeError: the file cannot be written (a full disk): one line."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False, default=_jsonable) + "\n")
        os.replace(tmp, path)  # a launcher never reads half a file
    except OSError as error:
        with contextlib.suppress(OSError):  # no stray .tmp file, where it can go
            tmp.unlink()
        raise results_error(path, error) from error


def results_error(path: Path, error: OSError) -> NodeError:
    return NodeError(
        f"cannot write {path}: {error.strerror or error}; free some space or give "
        "--log-dir a directory you can write"
    )


def _jsonable(value: object) -> object:
    if hasattr(value, "item"):  # numpy scalars
        return value.item()  # type: ignore[attr-defined]
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


@dataclass
class PlantRunStats:
    """What the plant's runner measures besides the board's own counters."""

    tick_latency_s: list[float] = field(default_factory=list)
    resends: int = 0
    drive_misses: int = 0  # real time: of the scenario, not of the ticks after it
    wall_s: float = 0.0
    simulated_s: float = 0.0
    # When the ticks ran, on CLOCK_MONOTONIC (every process's): the launcher's window for
    # the CPU per tick (escooter/process_cpu.py).
    run_window: tuple[float, float] | None = None

    @property
    def realtime_factor(self) -> float | None:
        return self.simulated_s / self.wall_s if self.wall_s > 0 else None


def wait_for_boot(
    bus: can.BusABC,
    expect: Iterable[str],
    timeout_s: float = BOOT_TIMEOUT_S,
    stop: Callable[[], bool] = lambda: False,
) -> bool:
    """Read the vehicle bus raw until a heartbeat of every node in `expect` came; False
    if `stop()` said to give up first.

    :raises NodeError: after `timeout_s`, naming the nodes still missing.
    """
    codec = Codec(can_db.load_vehicle())
    wanted = {can_db.heartbeat_name(n): n for n in expect}
    missing = set(wanted.values())
    end = time.monotonic() + timeout_s
    while missing:
        if stop():
            return False
        remaining = end - time.monotonic()
        if remaining <= 0:
            raise NodeError(
                f"no boot-up heartbeat from {', '.join(sorted(missing))} within {timeout_s:g} s "
                "on the vehicle bus: start those boards on the same buses after the plant "
                "(or pass --expect with only the boards that run)"
            )
        try:
            msg = bus.recv(min(remaining, 0.1))
        except BUS_ERRORS as error:
            raise NodeError(
                f"the vehicle bus failed while waiting for the boards' boot-up: {error}; "
                "check the adapter and start the plant again"
            ) from error
        if msg is None or msg.is_error_frame:
            continue
        name = codec.name_of(msg)
        if name in wanted and wanted[name] in missing:
            missing.discard(wanted[name])
            log.info("plant: %s is up", wanted[name])
    return True


def _run_plant_lockstep(node: Node, board: PlantBoard, stats: PlantRunStats) -> None:
    node.start()
    dt = board.plant.dt_control
    start = published = last_sent = time.monotonic()
    tick = board.tick
    first_tick = tick
    typical = 0.0  # an average of the recent tick latencies [s]
    while not board.finished and not node.stop_requested:
        node.poll(LOOP_WAIT_S)
        now = time.monotonic()
        if board.tick != tick:
            # From the first publication of the tick, resends included: what a tick cost.
            latency = now - published
            stats.tick_latency_s.append(latency)
            typical += 0.05 * (latency - typical)
            tick, published = board.tick, now
            last_sent = now
        elif (
            now - last_sent >= max(RESEND_TIMEOUT_S, RESEND_LATENCY_FACTOR * typical)
            and not board.finished
        ):
            node.send(board.resend())
            stats.resends += 1
            last_sent = now
    if board.finished:
        node.drain()  # the master's last commands, which the last rows of the record wait for
    end = time.monotonic()
    stats.wall_s, stats.run_window = end - start, (start, end)
    stats.simulated_s = (board.tick - first_tick) * dt


def _run_plant_realtime(node: Node, board: PlantBoard, stats: PlantRunStats) -> None:
    node.start()
    dt = board.plant.dt_control
    start = time.monotonic()
    first_tick = board.tick
    while not board.finished and not node.stop_requested:
        node.poll(0.05)
    end = time.monotonic()
    stats.wall_s, stats.run_window = end - start, (start, end)
    stats.simulated_s = (board.tick - first_tick) * dt
    stats.resends = board.resends
    stats.drive_misses = board.drive_misses
    stats.tick_latency_s = list(board.latencies_s)


def run_plant(
    node: Node,
    board: PlantBoard,
    scenario: Scenario,
    mode: Mode,
    expect: Sequence[str],
    log_dir: Path | None,
    ready_file: Path | None = None,
    specs: Mapping[str, BusSpec] | None = None,
    done_file: Path | None = None,
) -> int:
    """The plant node's life: wait for the boards, run the scenario, write the results.

    With `done_file` in real time, the plant writes that file at the scenario's end and goes
    on ticking, unrecorded and without a pause, until SIGTERM (at most `LINGER_MAX_S`): its
    launcher stops the boards in order meanwhile (`escooter.launch`). The results (of the
    scenario alone) are written after that.

    :raises NodeError: a bus was lost for good (after the results are written).
    """
    if ready_file is not None:
        ready_file.parent.mkdir(parents=True, exist_ok=True)
        ready_file.write_text(f"{os.getpid()}\n")
    stats = PlantRunStats()
    try:
        up = not expect or wait_for_boot(
            node.buses[VEHICLE], expect, stop=lambda: node.stop_requested
        )
        if not up:
            log.warning("plant stopped while waiting for %s", ", ".join(expect))
        elif mode is Mode.LOCKSTEP:
            _run_plant_lockstep(node, board, stats)
        else:
            _run_plant_realtime(node, board, stats)
            if board.finished and done_file is not None and not node.stop_requested:
                _linger(node, board, done_file)
    finally:
        node.stop_node()
    _write_plant_results(board, scenario, mode, node, stats, log_dir)
    if not board.finished:
        log.warning("plant stopped at tick %d before the scenario's end", board.tick)
    error = bus_lost_error(node, "plant", specs or {})
    if error is not None:
        raise error
    return EXIT_OK


def _linger(node: Node, board: PlantBoard, done_file: Path) -> None:
    board.keep_ticking()
    done_file.parent.mkdir(parents=True, exist_ok=True)
    done_file.write_text(f"{os.getpid()}\n")
    end = time.monotonic() + LINGER_MAX_S
    while not node.stop_requested and time.monotonic() < end:
        node.poll(0.05)
    if not node.stop_requested:
        log.warning("plant: not stopped within %g s of the scenario's end: stopping", LINGER_MAX_S)


def _write_plant_results(
    board: PlantBoard,
    scenario: Scenario,
    mode: Mode,
    node: Node,
    stats: PlantRunStats,
    log_dir: Path | None,
) -> None:
    from plant.metrics import compute_metrics

    metrics = (
        compute_metrics(
            board.trajectory,
            scenario,
            # Once finished, the scenario's verdict: a plant ticking on while the boards
            # stop in order (`_linger`) lets the body fall after it, unrecorded.
            plant_fell=board.fell if board.finished else board.plant.fell,
        )
        if len(board.trajectory)
        else None
    )
    report: dict[str, Any] = {
        "node": "plant",
        "pid": os.getpid(),
        "mode": mode.name.lower(),
        "finished": board.finished,
        "metrics": metrics,
        "ticks": board.tick,
        "control_period_s": board.plant.dt_control,
        "resends": stats.resends,
        "drive_misses": stats.drive_misses,
        "latency_ms": percentiles_ms(stats.tick_latency_s),
        "latency_samples": len(stats.tick_latency_s),
        "wall_s": stats.wall_s,
        "simulated_s": stats.simulated_s,
        "realtime_factor": stats.realtime_factor,
        "run_window": stats.run_window,
        "stats": node.stats.as_dict(),
    }
    if log_dir is not None:
        try:
            board.trajectory.write_csv(log_dir / "trajectory.csv")
        except OSError as error:
            raise results_error(log_dir / "trajectory.csv", error) from error
        if metrics is not None:
            write_json(log_dir / "metrics.json", metrics)
        write_json(log_dir / "plant.json", report)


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
