"""The plant's process (`escooter node plant`): it waits for the boards' boot-up, clocks
the run and writes the results.

- Lock-step: it waits until the expected boards have said they are up (a heartbeat of each
  on the vehicle bus; in lock-step a board sends only its boot-up heartbeat before the
  first tick, so the plant must be listening before the boards start: `ready_file` tells a
  launcher when it is), then publishes tick 0 and lets the boards clock it. A tick whose
  two drive frames do not come within `RESEND_TIMEOUT_S` is sent again (a frame lost on
  the multicast fallback), and counted.
- Real time: its TICK task paces the plant at the control period.

It writes ``<log_dir>/plant.json``, ``trajectory.csv`` and ``metrics.json``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

import can_db
from can_db.codec import Codec
from escooter.exit_codes import EXIT_OK
from escooter.node_io import NodeError, bus_lost_error, results_error, write_json
from firmware.boards.base import VEHICLE
from firmware.runtime.bus import BusSpec
from firmware.runtime.clock import Mode
from firmware.runtime.node import BUS_ERRORS, Node
from firmware.runtime.stats import percentiles_ms
from plant.board import PlantBoard
from plant.scenario import Scenario

log = logging.getLogger(__name__)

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
