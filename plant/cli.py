"""The `escooter` command.

    escooter sim [--scenario NAME|FILE.toml] [--model paper|rigorous]
                 [--controller paper|robust] [--duration S] [--seed N] [--out DIR] [--json]

Each subcommand is an `_add_<name>(subparsers)` that registers its arguments and sets
`func` to the function that runs it, `(args) -> int`. Bad input ends with status 2 and one
line `escooter: error: ...` on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from plant.scenario import (
    BUILTIN_NAMES,
    CONTROLLER_KINDS,
    MODELS,
    Scenario,
    ScenarioError,
    load,
    with_overrides,
)
from plant.trajectory import Trajectory

PROG = "escooter"
EXIT_OK = 0
EXIT_FAILURE = 1  # the tool could not do its job (e.g. the simulator is missing)
EXIT_USAGE = 2  # the input was wrong: same status as argparse's own usage errors

Progress = Callable[[float], None]


class CliError(Exception):
    """A failure to report as one line; `status` is the exit status."""

    def __init__(self, message: str, status: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.status = status


# --- logging: one line per record, each message once ----------------------------------------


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


def _install_logging(verbose: bool) -> Callable[[], None]:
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


# --- progress -------------------------------------------------------------------------------


class _ProgressLine:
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


# --- sim ------------------------------------------------------------------------------------


def _add_scenario_choice(p: argparse.ArgumentParser, note: str = "") -> None:
    """--scenario, --duration, --seed: what every command that runs a scenario takes."""
    p.add_argument(
        "--scenario",
        default="push",
        metavar="NAME|FILE.toml",
        help=f"a built-in ({', '.join(BUILTIN_NAMES)}) or a scenario file (default: push){note}",
    )
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--seed", type=int, metavar="N", help="noise seed")


def _add_sim(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run a scenario in-process and write its trajectory, metrics and figures",
        description=(
            "Run a scenario (a built-in or a TOML file) with the plant and the four boards "
            "in one process, exchanging their DBC frames on python-can's virtual bus under a "
            "deterministic scheduler (the same as a lock-step `escooter run`, float for "
            "float), print a summary, and write trajectory.csv, metrics.json and PNG figures."
        ),
    )
    _add_scenario_choice(p)
    p.add_argument("--model", choices=MODELS, help="plant model (default: the scenario's)")
    p.add_argument(
        "--controller", choices=CONTROLLER_KINDS, help="balance law (default: the scenario's)"
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output directory (default: out/<scenario>)"
    )
    p.add_argument("--json", action="store_true", help="print only the metrics, as JSON, on stdout")
    p.set_defaults(func=_cmd_sim)


def _safe_dir_name(name: str) -> str:
    # Scenario names come from files too: keep the default output path one plain directory.
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "scenario"


def _run_scenario(scenario: Scenario, progress: Progress | None) -> Trajectory:
    """The simulator, imported only when a run is asked for (tests replace plant.sim)."""
    try:
        from plant.sim import run_scenario
    except ModuleNotFoundError as e:
        if e.name != "plant.sim":
            raise
        raise CliError(
            "the simulator (plant/sim.py) is not installed in this checkout", EXIT_FAILURE
        ) from e
    return run_scenario(scenario, progress=progress)


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{unit}"


def _summary(m: dict[str, Any], files: list[Path], out_dir: Path) -> str:
    if m["fell"]:
        verdict = "FELL" + (" (the run ended early)" if m["ended_early"] else "")
    elif m["settle_time_s"] is not None:
        verdict = f"balanced; settled {m['settle_time_s']:.2f} s after the push"
    elif m["settled"]:
        verdict = "balanced; tilt ends within the band"
    else:
        verdict = "balanced but NOT settled (tilt still outside the band at the end)"
    sat = m["saturated_fraction"]
    sat_pct = None if sat is None else 100.0 * sat
    lines = [
        f"scenario     {m['scenario']}: model {m['model']}, controller {m['controller']} "
        f"@ {m['rate_hz']:g} Hz, delay {m['delay_periods']} period(s), seed {m['seed']}",
        f"simulated    {_fmt(m['duration_s'], '.3f', ' s')} "
        f"of {m['requested_duration_s']:g} s ({m['rows']} control periods)",
        f"result       {verdict}",
        f"tilt         max {_fmt(m['max_tilt_deg'], '.2f', ' deg')}, "
        f"rms after 2 s {_fmt(m['rms_tilt_deg'], '.3f', ' deg')}",
        f"wheels       peak {_fmt(m['peak_wheel_torque_nm'], '.1f', ' N*m')} "
        f"(limit {_fmt(m['torque_limit_nm'], 'g', ' N*m')}), "
        f"saturated {_fmt(sat_pct, '.1f', ' %')} of periods",
        f"tracking     speed rms error {_fmt(m['speed_rms_error_mps'], '.3f', ' m/s')}, "
        f"yaw-rate rms error {_fmt(m['yaw_rate_rms_error_dps'], '.2f', ' deg/s')}",
        f"adaptation   ghat {_fmt(m['ghat_final'], '.4g')}, "
        f"tauhat {_fmt(m['tauhat_final'], '.4g')}, "
        f"hhat {_fmt(m['hhat_final'], '.4g', ' N*m')} (final values)",
        f"files        {out_dir}/: {', '.join(f.name for f in files)}",
    ]
    return "\n".join(lines)


def _load_scenario(args: argparse.Namespace) -> Scenario:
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


def _cmd_sim(args: argparse.Namespace) -> int:
    # Imported here so `escooter --help` stays quick (matplotlib is slow to import).
    from plant.figures import write_figures
    from plant.metrics import compute_metrics

    scenario = _load_scenario(args)
    out_dir: Path = (
        args.out if args.out is not None else Path("out") / _safe_dir_name(scenario.name)
    )

    progress = _ProgressLine(sys.stderr, scenario.duration_s) if sys.stderr.isatty() else None
    try:
        traj = _run_scenario(scenario, progress)
    finally:
        if progress is not None:
            progress.close()
    metrics = compute_metrics(traj, scenario)

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        files = [out_dir / "trajectory.csv", out_dir / "metrics.json"]
        traj.write_csv(files[0])
        files[1].write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
        files += write_figures(traj, scenario, out_dir)
    except OSError as e:
        raise CliError(f"cannot write the results to {str(out_dir)!r}: {e.strerror or e}") from e

    if args.json:
        print(json.dumps(metrics, indent=2, allow_nan=False))
    else:
        print(_summary(metrics, files, out_dir))
    return EXIT_OK


# --- node -----------------------------------------------------------------------------------


def _bus_epilog() -> str:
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


def _add_bus_args(p: argparse.ArgumentParser) -> None:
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


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="clock: the plant's tick (lockstep, default) or the wall clock (realtime)",
    )
    _add_scenario_choice(p, "; every node needs it, for its configuration")


def _add_node(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "node",
        help="run one board (or the plant) in this process, on CAN buses",
        description=(
            "Run one emulated board (master, wheel, hmi) or the plant as its own process on "
            "the vehicle and io buses. Boards run until SIGINT/SIGTERM, then send zero torque "
            "and a STOPPED heartbeat; the plant runs the scenario and writes trajectory.csv, "
            "metrics.json and plant.json into --log-dir."
        ),
        epilog=_bus_epilog(),
    )
    p.add_argument("kind", choices=("master", "wheel", "hmi", "plant"), help="which node")
    p.add_argument("--side", choices=("left", "right"), help="the wheel's side (wheel only)")
    _add_bus_args(p)
    _add_scenario_args(p)
    p.add_argument("--log-dir", type=Path, metavar="DIR", help="where to write <node>.json")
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
    p.add_argument("--ready-file", type=Path, metavar="FILE", help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_node)


def _mode(name: str):  # -> firmware.boards.base.Mode
    from firmware.boards.base import Mode

    return Mode.LOCKSTEP if name == "lockstep" else Mode.REALTIME


def _cmd_node(args: argparse.Namespace) -> int:
    from plant.launch import die_with_launcher
    from plant.runner import NodeError, run_node

    die_with_launcher()

    if args.kind == "wheel" and args.side is None:
        raise CliError("escooter node wheel needs --side left|right")
    if args.kind != "wheel" and args.side is not None:
        raise CliError(f"--side is for wheel nodes, not {args.kind}")
    if args.bus_grace is not None and not 0 < args.bus_grace < float("inf"):
        raise CliError(f"--bus-grace {args.bus_grace}: give a positive number of seconds")
    scenario = _load_scenario(args)
    try:
        return run_node(
            args.kind,
            args.side,
            args.vehicle,
            args.io,
            _mode(args.mode),
            scenario,
            args.log_dir,
            args.expect,
            ready_file=args.ready_file,
            **({} if args.bus_grace is None else {"bus_grace_s": args.bus_grace}),
        )
    except NodeError as e:
        sys.stderr.write(f"{PROG} node {args.kind}: {' '.join(str(e).split())}\n")
        return e.status


# --- run ------------------------------------------------------------------------------------


def _add_run(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="run the plant and the boards as processes on CAN buses, and record both buses",
        description=(
            "Start the plant and the boards (--nodes) as `escooter node` processes, record "
            "the vehicle and io buses into vehicle.log and io.log (candump -L format, channels "
            "vcan0 and vcan1: `cantools decode`, `python -m can.player`, canplayer read them), "
            "stop every node when the plant has run the scenario, and print a summary."
        ),
        epilog=(
            "Boards left out of --nodes may be real hardware on the vehicle bus: the plant "
            "waits only for the boot-up of the boards launched here. --json prints the "
            "scenario metrics plus frames (per message, from the recorder), recorder_dropped "
            "(frames the kernel dropped before the recorder read them), lost_frames, "
            "bad_frames (CRC/range/length/choice faults; 'repeated' counters, the echo of a "
            "lock-step resend, are in repeated_frames), deadline_misses, latency_ms (lock-step: "
            "publication of a tick to both drives in), period_jitter_ms (real time: p99 of "
            "|TORQUE_CMD interval - control period|), bus_load_percent (vehicle bus, worst-case "
            "bit stuffing, at the SPEC's bitrate or 1 Mbit/s), realtime_factor and nodes."
        ),
    )
    _add_bus_args(p)
    _add_scenario_args(p)
    p.add_argument(
        "--nodes",
        metavar="LIST",
        help="boards to launch, comma-separated: master,wheel_left,wheel_right,hmi (default all)",
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=Path("out") / "bus",
        metavar="DIR",
        help="where the logs, trajectory and metrics go (default: out/bus)",
    )
    p.add_argument(
        "--hmi-terminal",
        action="store_true",
        help="let the HMI draw its LCD on this terminal (else into DIR/hmi.out)",
    )
    p.add_argument("--json", action="store_true", help="print only the metrics, as JSON, on stdout")
    p.set_defaults(func=_cmd_run)


def _run_summary(m: dict[str, Any], log_dir: Path) -> str:
    lat = m.get("latency_ms") or {}
    rtf = m.get("realtime_factor")
    frames = m.get("frames") or {}
    verdict = "n/a"
    if "fell" in m:
        verdict = "FELL" if m["fell"] else "balanced"
    nodes = ", ".join(f"{n} pid {v['pid']} exit {v['exit_code']}" for n, v in m["nodes"].items())
    return "\n".join(
        [
            f"run          {m['mode']}, scenario {m.get('scenario', '?')}: {verdict}, "
            f"max tilt {_fmt(m.get('max_tilt_deg'), '.2f', ' deg')}",
            f"speed        realtime factor {_fmt(rtf, '.2f')}, tick latency p50 "
            f"{_fmt(lat.get('p50'), '.2f', ' ms')} p99 {_fmt(lat.get('p99'), '.2f', ' ms')} "
            f"max {_fmt(lat.get('max'), '.2f', ' ms')}, resends {m.get('resends')}, "
            f"drive misses {m.get('drive_misses')}",
            f"bus          {sum(frames.values())} frames, vehicle load "
            f"{_fmt(m.get('bus_load_percent'), '.1f', ' %')} @ {m['bus_bitrate']} bit/s, "
            f"TORQUE_CMD jitter p99 {_fmt(m.get('period_jitter_ms'), '.3f', ' ms')}",
            f"faults       lost {m['lost_frames']}, bad {m['bad_frames']}, repeated "
            f"{m['repeated_frames']}, deadline misses {m['deadline_misses']}, not recorded "
            f"{m.get('recorder_dropped', 0)}",
            f"nodes        {nodes}",
            f"files        {log_dir}/: vehicle.log, io.log, trajectory.csv, metrics.json, "
            "plant.json, <node>.json, <node>.out",
        ]
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from firmware.runtime.bus import sniff_hint
    from plant.launch import LaunchConfig, LaunchError, launch, parse_nodes

    scenario = _load_scenario(args)  # fails here, once, rather than in every node
    try:
        config = LaunchConfig(
            log_dir=args.log_dir,
            mode=args.mode,
            scenario=args.scenario,
            duration=args.duration,
            seed=args.seed,
            vehicle=args.vehicle,
            io=args.io,
            nodes=parse_nodes(args.nodes),
            hmi_on_terminal=args.hmi_terminal,
        )
        result = launch(config)
    except LaunchError as e:
        raise CliError(f"run: {e}", EXIT_FAILURE) from e
    if args.json:
        print(json.dumps(result.metrics, indent=2, allow_nan=False))
    else:
        print(_run_summary({"scenario": scenario.name, **result.metrics}, args.log_dir))
        for role, spec in result.specs.items():
            print(f"sniff {role:7s}  {sniff_hint(spec)}")
    if result.error is not None:
        _error(f"run: {result.error}")
    return result.status


# --- bridge ---------------------------------------------------------------------------------


def _add_bridge(subparsers: argparse._SubParsersAction) -> None:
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
    p.set_defaults(func=_cmd_bridge)


def _cmd_bridge(args: argparse.Namespace) -> int:
    from firmware.runtime.bridge import BridgeConfig, BridgeError, run_bridge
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


# --- entry point ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Emulator of Son & Anh's self-balancing two-wheel e-scooter.",
    )
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="also log informational messages"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_sim(subparsers)
    _add_node(subparsers)
    _add_run(subparsers)
    _add_bridge(subparsers)
    return parser


def _error(message: str) -> None:
    sys.stderr.write(f"{PROG}: error: {' '.join(str(message).split())}\n")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed its usage message (or --help)
        if e.code is None:
            return EXIT_OK
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    remove_logging = _install_logging(args.verbose)
    try:
        return args.func(args)
    except ScenarioError as e:
        _error(str(e))
        return EXIT_USAGE
    except CliError as e:
        _error(str(e))
        return e.status
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    finally:
        remove_logging()


if __name__ == "__main__":
    raise SystemExit(main())
