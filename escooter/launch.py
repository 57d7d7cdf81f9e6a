"""`escooter run`: the plant and the boards as processes, and a recorder of both buses.

`launch` resolves both bus SPECs once (every child gets the same explicit SPEC), starts a
`Recorder` in this process (a thread per bus, its own bus objects) writing ``vehicle.log``
and ``io.log`` in candump ``-L`` format, then starts the plant, waits until it listens on
the vehicle bus (its ``--ready-file``: in lock-step a board sends its boot-up heartbeat only
once, so the plant must hear it), then starts the boards. When the plant exits the boards
get SIGTERM (SIGKILL after `KILL_AFTER_S`). In real time the plant instead says the
scenario is done (``.plant.done``) and ticks on, so the boards are stopped one by one in
`STOP_ORDER` while their inputs still come, then the plant. A board that dies first, SIGINT
or SIGTERM of this process, or any error: every child is stopped, none is left behind.

Boards not in ``nodes`` may be real hardware on the vehicle bus: the plant waits only for
the boot-up heartbeats of the boards launched here (``--expect``), since a board that is
not launched may never come (real hardware cannot follow a lock-step clock at all).
"""

from __future__ import annotations

import _thread
import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from escooter.bus_check import check_bus_is_free
from escooter.exit_codes import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_TERMINATED
from escooter.host_steal import StealMonitor
from escooter.process_cpu import CpuMonitor
from escooter.recorder import Recorder
from escooter.run_metrics import run_metrics
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import (
    LOOPBACK_INTERFACE,
    ROLES,
    BusOpenError,
    BusSpec,
    SpecError,
    resolve_spec,
)
from firmware.runtime.loopback import free_ports

log = logging.getLogger(__name__)

BOARDS: dict[str, tuple[tuple[str, ...], str]] = {
    # launch name → (escooter node arguments, DBC node name)
    "master": (("master",), "MASTER"),
    "wheel_left": (("wheel", "--side", "left"), "WHEEL_L"),
    "wheel_right": (("wheel", "--side", "right"), "WHEEL_R"),
    "hmi": (("hmi",), "HMI"),
    # The optional hot-standby master (firmware/boards/standby.py): only when asked for.
    "master_standby": (("master_standby",), "MASTER_B"),
}
DEFAULT_NODES = ("master", "wheel_left", "wheel_right", "hmi")
# Either master may die while the other runs: the ride goes on (a takeover, or no standby).
REDUNDANT = frozenset({"master", "master_standby"})
ALIASES = {dbc.lower(): name for name, (_, dbc) in BOARDS.items()}
KILL_AFTER_S = 3.0
# At a scenario's end: who stops first. The master first, so that no wheel or HMI sees its
# commands or status lapse; the HMI last, so that it sees every node say STOPPED.
STOP_ORDER = ("master", "master_standby", "wheel_left", "wheel_right", "hmi")
# Until the plant listens: its imports alone took over 60 s in the QEMU guest on a slow host
# (scripts/vcan_vm.sh); a plant that dies meanwhile is reported at once, not after this.
READY_TIMEOUT_S = 600.0
RECORDER_SETTLE_S = 0.2  # after the last child exited: its last frames are in flight
POLL_S = 0.05
LAUNCHER_PID_ENV = "ESCOOTER_LAUNCHER_PID"  # set for the nodes it starts
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class LaunchError(Exception):
    """The run could not be done; one line: which node or bus, and what to do."""


def parse_nodes(text: str | None, mode: str | None = None) -> tuple[str, ...]:
    """`--nodes`: comma-separated master, wheel_left, wheel_right, hmi, master_standby (or
    DBC names); the standby only in real time (`mode`)."""
    if text is None:
        return DEFAULT_NODES
    names: list[str] = []
    for raw in (part.strip().lower() for part in text.split(",")):
        if not raw:
            continue
        name = ALIASES.get(raw, raw)
        if name not in BOARDS:
            raise LaunchError(
                f"--nodes: unknown node {raw!r}; use a comma-separated subset of {','.join(BOARDS)}"
            )
        if name not in names:
            names.append(name)
    if mode == "lockstep" and "master_standby" in names:
        raise LaunchError(
            "--nodes master_standby needs --mode realtime: in lock-step a master that stops "
            "stops the plant's clock, so a standby has no silence to take over from"
        )
    return tuple(names)


@dataclass(frozen=True)
class LaunchConfig:
    log_dir: Path
    mode: str = "lockstep"
    scenario: str = "push"
    duration: float | None = None
    seed: int | None = None
    vehicle: str | None = None
    io: str | None = None
    nodes: tuple[str, ...] = DEFAULT_NODES
    hmi_on_terminal: bool = False  # the HMI draws on this process's stdout (launch_bus.sh)
    python: str = sys.executable
    # Told the buses once they are chosen, before anything starts (where to sniff them).
    announce: Callable[[Mapping[str, BusSpec]], None] | None = None
    # SecOC (escooter.keys): the key file every node is given; None: each finds the
    # per-user one. no_auth: every node runs with authentication off.
    secoc_key: Path | None = None
    no_auth: bool = False
    # A board that dies lets the ride go on to the scenario's end (the fault campaign: what
    # the rider lives through); the run still fails, naming it.
    keep_going: bool = False


@dataclass
class Child:
    name: str
    argv: list[str]
    process: subprocess.Popen[bytes] | None = None
    output: TextIO | None = None

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.poll()


# --- processes ------------------------------------------------------------------------------


class _InterruptedError(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _node_argv(config: LaunchConfig, specs: Mapping[str, BusSpec]) -> list[str]:
    argv = [
        "--vehicle",
        str(specs[VEHICLE]),
        "--io",
        str(specs[IO]),
        "--mode",
        config.mode,
        "--scenario",
        config.scenario,
        "--log-dir",
        str(config.log_dir),
    ]
    if config.duration is not None:
        argv += ["--duration", repr(config.duration)]
    if config.seed is not None:
        argv += ["--seed", str(config.seed)]
    if config.no_auth:
        argv.append("--no-auth")
    elif config.secoc_key is not None:
        argv += ["--secoc-key", str(config.secoc_key)]
    return argv


def _board_args(name: str, nodes: Sequence[str]) -> tuple[str, ...]:
    """`escooter node` arguments of board `name`: the primary master beside a standby
    yields to its takeover (`firmware.boards.standby.PrimaryMasterBoard`)."""
    args = BOARDS[name][0]
    if name == "master" and "master_standby" in nodes:
        return (*args, "--with-standby")
    return args


def die_with_launcher() -> None:
    """In a node this launcher started: be sent SIGTERM (a clean stop: zero torque, a last
    heartbeat) when the launcher dies, even of a SIGKILL, which it cannot pass on (Linux
    ``PR_SET_PDEATHSIG``; elsewhere nothing)."""
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not launcher or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    except (OSError, AttributeError) as error:
        log.info("cannot follow the launcher's death (%s)", error)
        return
    if str(os.getppid()) != launcher:  # it died before prctl: nobody will send the signal
        os.kill(os.getpid(), signal.SIGTERM)


def _spawn(config: LaunchConfig, child: Child, stdout_terminal: bool = False) -> None:
    child.output = open(config.log_dir / f"{child.name}.out", "w")  # noqa: SIM115
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{LAUNCHER_PID_ENV: str(os.getpid())})
    child.process = subprocess.Popen(
        child.argv,
        stdin=subprocess.DEVNULL,
        stdout=None if stdout_terminal else child.output,
        stderr=child.output,
        env=env,
        # Its own process group: a Ctrl-C on the terminal reaches this launcher only, which
        # then stops every node in order (the plant must not die before writing its results).
        process_group=0,
    )
    log.info("started %s (pid %d): %s", child.name, child.process.pid, " ".join(child.argv))


def _stop_children(children: Sequence[Child]) -> None:
    """SIGTERM every child still running, SIGKILL after KILL_AFTER_S, reap all."""
    running = [c for c in children if c.process is not None and c.process.poll() is None]
    for child in running:
        with contextlib.suppress(ProcessLookupError):
            child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
    end = time.monotonic() + KILL_AFTER_S
    for child in running:
        assert child.process is not None
        try:
            child.process.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) ignored SIGTERM: killing it", child.name, child.pid)
            with contextlib.suppress(ProcessLookupError):
                child.process.kill()
            child.process.wait()
    for child in children:
        if child.output is not None:
            child.output.close()
            child.output = None


def _stop_in_order(plant: Child, boards: Sequence[Child]) -> None:
    """The scenario is done and the plant ticks on: the boards one after the other in
    `STOP_ORDER`, each sending its STOPPED heartbeat while its peers still run and get their
    inputs, then the plant. The HMI's last screen shows every node STOPPED, no fault."""
    rank = {name: i for i, name in enumerate(STOP_ORDER)}
    for board in sorted(boards, key=lambda b: rank.get(b.name, len(rank))):
        _stop_children([board])
    _stop_children([plant])
    if plant.process is not None and plant.process.returncode != 0:
        raise LaunchError(
            f"the plant exited with status {plant.process.returncode}: see its output in "
            f"{plant.output.name if plant.output else 'plant.out'}"
        )


def _wait_ready(plant: Child, ready: Path, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not ready.exists():
        assert plant.process is not None
        if plant.process.poll() is not None:
            raise LaunchError(
                f"the plant exited with status {plant.process.returncode} before it was "
                f"ready: see {ready.parent / 'plant.out'}"
            )
        if time.monotonic() > end:
            raise LaunchError(f"the plant was not ready within {timeout_s:g} s")
        time.sleep(POLL_S)


def _supervise(
    plant: Child, boards: Sequence[Child], done: Path, keep_going: bool = False
) -> list[str]:
    """Until the plant exits or says the scenario is done; a board exiting first is an
    error, but for one of two masters while the other runs (`REDUNDANT`); with
    `keep_going`, the ride goes on and the early exits are returned."""
    assert plant.process is not None
    redundant = [b for b in boards if b.name in REDUNDANT]
    gone: set[str] = set()
    early: list[str] = []
    while plant.process.poll() is None and not done.exists():
        for board in boards:
            code = board.exit_code
            if code is None or board.name in gone:
                continue
            if board.name in REDUNDANT and any(
                b.exit_code is None for b in redundant if b is not board
            ):
                gone.add(board.name)
                log.warning(
                    "%s (pid %d) exited with status %d; the other master rides on",
                    board.name,
                    board.pid,
                    code,
                )
                continue
            died = (
                f"node {board.name} (pid {board.pid}) exited early with status {code}: "
                f"see its output in {board.output.name if board.output else board.name}"
            )
            if not keep_going:
                raise LaunchError(died)
            gone.add(board.name)
            early.append(died)
            log.warning("%s; the ride goes on (--keep-going)", died)
        time.sleep(POLL_S)
    if plant.process.poll() is None:
        return early
    if plant.process.returncode != 0:
        raise LaunchError(
            f"the plant exited with status {plant.process.returncode}: see its output in "
            f"{plant.output.name if plant.output else 'plant.out'}"
        )
    return early


# --- the run --------------------------------------------------------------------------------


@dataclass
class LaunchResult:
    status: int
    metrics: dict[str, Any]
    specs: dict[str, BusSpec]
    error: str | None = None


def _resolve_buses(config: LaunchConfig) -> tuple[dict[str, BusSpec], set[str]]:
    """Both buses' SPECs, and which of them are this run's own: a loopback bus whose port
    nobody named gets a port picked free now, so that two launches on one host never meet
    (the others may be shared: `check_bus_is_free`)."""
    try:
        specs = {role: resolve_spec(role, getattr(config, role)) for role in (VEHICLE, IO)}
    except SpecError as error:
        raise LaunchError(str(error)) from error
    private = [
        role
        for role, spec in specs.items()
        if spec.interface == LOOPBACK_INTERFACE
        and ("port" not in spec.options or getattr(config, role) is None)
    ]
    for role, port in zip(private, free_ports(len(private)), strict=True):
        spec = specs[role]
        channel = spec.channel or ROLES[role].group
        specs[role] = BusSpec(
            spec.interface, channel, spec.bitrate, options={**spec.options, "port": port}
        )
    return specs, set(private)


def launch(config: LaunchConfig) -> LaunchResult:
    """Run the plant and `config.nodes` as processes and record both buses.

    SIGINT/SIGTERM of this process stop every child cleanly (boards first get SIGTERM, the
    plant too: it writes what it has). Never leaves a child behind.

    :raises LaunchError: a bus that cannot be opened (before anything was started).
    """
    specs, private = _resolve_buses(config)
    if config.announce is not None:
        config.announce(specs)
    shared = {role: spec for role, spec in specs.items() if role not in private}
    if shared:
        try:
            clash = check_bus_is_free(shared, [BOARDS[name][1] for name in config.nodes])
        except BusOpenError as error:
            raise LaunchError(str(error)) from error
        if clash is not None:
            raise LaunchError(clash)
    config.log_dir.mkdir(parents=True, exist_ok=True)
    ready = config.log_dir / ".plant.ready"
    done = config.log_dir / ".plant.done"
    for stale in (ready, done, config.log_dir / "plant.json"):
        stale.unlink(missing_ok=True)
    try:
        # A log that cannot be written (a full disk) stops the ride: the main thread hears
        # of it as of a SIGTERM (`on_signal`), from the recorder's thread.
        recorder = Recorder(
            specs, config.log_dir, on_failure=lambda _: _thread.interrupt_main(signal.SIGTERM)
        )
    except BusOpenError as error:
        raise LaunchError(str(error)) from error
    except OSError as error:
        raise LaunchError(f"cannot write the logs in {config.log_dir}: {error}") from error

    common = _node_argv(config, specs)
    base = [config.python, "-m", "escooter", "node"]
    expect = ",".join(BOARDS[name][1] for name in config.nodes)
    plant = Child(
        "plant",
        [
            *base,
            "plant",
            *common,
            "--expect",
            expect,
            "--ready-file",
            str(ready),
            "--done-file",
            str(done),
        ],
    )
    boards = [
        Child(name, [*base, *_board_args(name, config.nodes), *common]) for name in config.nodes
    ]
    children = [plant, *boards]

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if recorder.failure is not None:
            raise LaunchError(f"stopped the ride: {recorder.failure}")
        raise _InterruptedError(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    status, error = 0, None
    steal = StealMonitor()
    cpu = CpuMonitor(lambda: {c.name: c.pid for c in children if c.pid is not None})
    try:
        steal.start()
        cpu.start()
        recorder.start()
        _spawn(config, plant)
        _wait_ready(plant, ready, READY_TIMEOUT_S)
        for board in boards:
            _spawn(config, board, stdout_terminal=config.hmi_on_terminal and board.name == "hmi")
        early = _supervise(plant, boards, done, config.keep_going)
        if done.exists():
            _stop_in_order(plant, boards)
        if early:
            raise LaunchError(early[0])
    except LaunchError as e:
        status, error = EXIT_FAILURE, str(e)
    except _InterruptedError as e:
        status = EXIT_TERMINATED if e.signum == signal.SIGTERM else EXIT_INTERRUPTED
        error = f"interrupted by {e}: stopped every node"
    finally:
        try:
            for signum in previous:  # a second Ctrl-C must not cut the clean-up short
                signal.signal(signum, signal.SIG_IGN)
            # The plant gets its SIGTERM with the rest: it stops and writes plant.json.
            _stop_children(children)
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            time.sleep(RECORDER_SETTLE_S)
            recorder.close()
            steal.stop()
            cpu.stop()
    if recorder.failure is not None and error is None:  # in the last frames, after the ride
        status, error = EXIT_FAILURE, str(recorder.failure)
    metrics = run_metrics(config, specs, recorder.recording, children, steal, cpu)
    return LaunchResult(status, metrics, specs, error)
