"""What the subcommands share: the one-line errors, logging, progress, the scenario and
bus arguments."""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from escooter.exit_codes import EXIT_USAGE
from plant.scenario import BUILTIN_NAMES, Scenario, ScenarioError, load, with_overrides

PROG = "escooter"

Progress = Callable[[float], None]


class CliError(Exception):
    """A failure to report as one line; `status` is the exit status."""

    def __init__(self, message: str, status: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.status = status


class _OneLineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = " ".join(record.getMessage().split())  # whatever it contains, one line
        return f"{PROG}: {record.levelname.lower()}: {text}"


class _Once(logging.Filter):
    """Drops repeats: the same warning may be logged each time an object is rebuilt (a
    VehicleParams copy warns about a heavy rider again) but the user needs it once."""

    def __init__(self) -> None:
        super().__init__()
        self._seen: set[tuple[str, str]] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, record.getMessage())
        if key in self._seen:
            return False
        self._seen.add(key)
        return True


class _StderrHandler(logging.Handler):
    """Writes to whatever sys.stderr is at the time (it may be replaced, e.g. by tests)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # logging must never crash the run
            self.handleError(record)


def install_logging(verbose: bool) -> Callable[[], None]:
    """Attach the handler to the root logger; returns the function that removes it again,
    so repeated in-process calls of main() do not stack handlers."""
    root = logging.getLogger()
    handler = _StderrHandler(level=logging.INFO if verbose else logging.WARNING)
    handler.setFormatter(_OneLineFormatter())
    handler.addFilter(_Once())
    old_level = root.level
    root.addHandler(handler)
    if verbose:
        root.setLevel(logging.INFO)

    def remove() -> None:
        root.removeHandler(handler)
        root.setLevel(old_level)

    return remove


class ProgressLine:
    """`t = 3.2 / 35.0 s` on one rewritten stderr line, only on a terminal and only once
    the run has taken a second of wall time (short runs stay quiet)."""

    def __init__(self, stream: TextIO, duration_s: float, after_s: float = 1.0) -> None:
        self._stream = stream
        self._duration_s = duration_s
        self._start: float | None = None  # the first report, not construction: imports and
        # set-up before the first step do not count towards "long"
        self._after_s = after_s
        self._last_draw = 0.0
        self._drawn = False

    def __call__(self, t: float) -> None:
        now = time.monotonic()
        if self._start is None:
            self._start = now
        if now - self._start < self._after_s or now - self._last_draw < 0.1:
            return
        self._last_draw = now
        self._drawn = True
        pct = 100.0 * t / self._duration_s
        self._stream.write(f"\r{PROG}: simulating t = {t:6.2f} / {self._duration_s:.2f} s ")
        self._stream.write(f"({pct:3.0f} %)")
        self._stream.flush()

    def close(self) -> None:
        if self._drawn:
            self._stream.write("\r\033[K")
            self._stream.flush()


def add_scenario_choice(p: argparse.ArgumentParser, note: str = "") -> None:
    """--scenario, --duration, --seed: what every command that runs a scenario takes."""
    p.add_argument(
        "--scenario",
        default="push",
        metavar="NAME|FILE.toml",
        help=f"a built-in ({', '.join(BUILTIN_NAMES)}) or a scenario file (default: push){note}",
    )
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--seed", type=int, metavar="N", help="noise seed")


def fmt(value: float | None, spec: str, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{unit}"


def load_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario `--scenario` names, with whichever overrides the subcommand has."""
    scenario = load(args.scenario)
    overrides = (
        ("--model", "model", getattr(args, "model", None)),
        ("--controller", "controller_kind", getattr(args, "controller", None)),
        ("--duration", "duration_s", getattr(args, "duration", None)),
        ("--seed", "seed", getattr(args, "seed", None)),
    )
    for flag, key, value in overrides:
        if value is None:
            continue
        try:
            scenario = with_overrides(scenario, **{key: value})
        except ScenarioError as e:
            raise ScenarioError(f"{flag} {value}: {e}") from e
    return scenario


def bus_epilog() -> str:
    from firmware.runtime.bus import ROLES, BusSpec, sniff_hint

    def hints(role: str) -> str:
        channel = ROLES[role].socketcan_channel
        socketcan = sniff_hint(BusSpec("socketcan", channel))
        return f"`{socketcan}`, or on the loopback fallback `{sniff_hint(ROLES[role].fallback)}`"

    return (
        "buses: every node is on both. The vehicle bus (--vehicle, default vcan0 else the "
        "loopback fallback; can_db/escooter.dbc) carries the scooter's own frames between "
        "master, wheels and HMI (torque commands, wheel status, heartbeats); the plant "
        "listens there as a bench does. The io bus (--io, default vcan1 else the fallback; "
        "can_db/plant_io.dbc) is the emulated wiring: plant -> master (IMU, handlebar pot), "
        "plant <-> wheels (encoder counts, motor drive), plant -> HMI (button), and the "
        "lock-step clock (PLANT_TICK). "
        f"Sniff the vehicle bus with {hints('vehicle')}; the io bus with {hints('io')} "
        "(with --vehicle/--io SPECs, use that SPEC's channel and port). "
        "In lock-step start the plant first: it waits up to 30 s for the boot-up heartbeat "
        "of each --expect board, and a board sends that only once."
    )


def add_bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--vehicle",
        metavar="SPEC",
        help="vehicle bus, INTERFACE[:CHANNEL][@BITRATE][,key=value...] "
        "(default: python-can config context 'vehicle', else socketcan:vcan0, "
        "else loopback:239.74.67.1,port=43110)",
    )
    p.add_argument(
        "--io",
        metavar="SPEC",
        help="io bus SPEC (default: config context 'io', else socketcan:vcan1, "
        "else loopback:239.74.67.2,port=43111)",
    )


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="clock: the plant's tick (lockstep, default) or the wall clock (realtime)",
    )
    add_scenario_choice(p, "; every node needs it, for its configuration")


def clock_mode(name: str):  # -> firmware.boards.base.Mode
    from firmware.runtime.clock import Mode

    return Mode.LOCKSTEP if name == "lockstep" else Mode.REALTIME


def check_specs(args: argparse.Namespace) -> None:
    """--vehicle and --io parsed (and the python-can config contexts read) before anything
    starts: a SPEC with a syntax error is bad input, exit 2, in every subcommand alike."""
    from firmware.runtime.bus import SpecError, resolve_spec

    for role in ("vehicle", "io"):
        text = getattr(args, role, None)
        try:
            resolve_spec(role, text)
        except SpecError as e:
            flag = f"--{role} {text}" if text is not None else f"the {role} bus's config"
            raise CliError(f"{flag}: {e}") from e


def writable_dir(path: Path, flag: str) -> Path:
    """`path` made if missing and shown to take a file, before anything starts (a plant
    would find out only when it writes its results, after the whole scenario).

    :raises CliError: (exit 2) naming the flag, the path, why, and what to do.
    """
    fix = f"give {flag} a directory you can write"
    if path.exists() and not path.is_dir():
        raise CliError(f"{flag} {str(path)!r} is not a directory: {fix}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        reason = e.strerror or str(e)
        raise CliError(f"{flag} {str(path)!r}: cannot write there ({reason}): {fix}") from e
    return path


def error(message: str) -> None:
    sys.stderr.write(f"{PROG}: error: {' '.join(str(message).split())}\n")
