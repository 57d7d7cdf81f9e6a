"""`escooter run`: the plant and the boards as processes, both buses recorded."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from escooter.cli.common import (
    PROG,
    CliError,
    add_bus_args,
    add_scenario_args,
    check_specs,
    error,
    fmt,
    load_scenario,
    writable_dir,
)
from escooter.cli.node import add_auth_args, security_of
from escooter.exit_codes import EXIT_FAILURE, epilog, ride_status
from escooter.host_steal import stalls_past_watchdog
from firmware.boards.wheel import COMMAND_TIMEOUT_S

if TYPE_CHECKING:
    from firmware.runtime.bus import BusSpec


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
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
            "bit stuffing, at the SPEC's bitrate or 1 Mbit/s), realtime_factor, cpu_ms_per_tick "
            "(each node's user + system CPU per tick over the plant's run, start-up excluded, "
            "and their total; /proc/<pid>/stat), nodes, and "
            "emergencies (every EMCY frame a board sent: its MAC verifies with the run's key), "
            "latched_faults (the boards whose last such EMCY is a fault never cleared: a safety "
            "stop), unauthenticated_emergencies (frames on EMCY IDs whose MAC does not verify: "
            "forged, replayed or fuzzed; recorded, never a verdict), emergencies_authenticated "
            "(false with --no-auth: a CRC is all there is to check, and anyone can forge a "
            "safety stop), host_steal_ms and host_stalls (CPU time the "
            "hypervisor took, /proc/stat: [time stamp, CPU, ms] of each stall of 20 ms or "
            "more). " + epilog()
        ),
    )
    add_bus_args(p)
    add_scenario_args(p)
    p.add_argument(
        "--nodes",
        metavar="LIST",
        help=(
            "boards to launch, comma-separated: master,wheel_left,wheel_right,hmi (the "
            "default), and master_standby, a hot-standby master (real time only)"
        ),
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
    p.add_argument(
        "--keep-going",
        action="store_true",
        help="when a board dies, let the ride go on to the scenario's end (what the rider lives "
        "through: the fault campaign); the run still exits non-zero, naming the board",
    )
    p.add_argument("--json", action="store_true", help="print only the metrics, as JSON, on stdout")
    add_auth_args(p)
    p.set_defaults(func=run)


def _summary(m: dict[str, Any], log_dir: Path) -> str:
    lat = m.get("latency_ms") or {}
    rtf = m.get("realtime_factor")
    frames = m.get("frames") or {}
    verdict = "n/a"
    if "fell" in m:
        verdict = "FELL" if m["fell"] else "ENDED EARLY" if m.get("ended_early") else "balanced"
    nodes = ", ".join(f"{n} pid {v['pid']} exit {v['exit_code']}" for n, v in m["nodes"].items())
    return "\n".join(
        [
            f"run          {m['mode']}, scenario {m.get('scenario', '?')}: {verdict}, "
            f"max tilt {fmt(m.get('max_tilt_deg'), '.2f', ' deg')}",
            f"speed        realtime factor {fmt(rtf, '.2f')}, tick latency p50 "
            f"{fmt(lat.get('p50'), '.2f', ' ms')} p99 {fmt(lat.get('p99'), '.2f', ' ms')} "
            f"max {fmt(lat.get('max'), '.2f', ' ms')}, resends {m.get('resends')}, "
            f"drive misses {m.get('drive_misses')}",
            f"bus          {sum(frames.values())} frames, vehicle load "
            f"{fmt(m.get('bus_load_percent'), '.1f', ' %')} @ {m['bus_bitrate']} bit/s, "
            f"TORQUE_CMD jitter p99 {fmt(m.get('period_jitter_ms'), '.3f', ' ms')}",
            f"faults       lost {m['lost_frames']}, bad {m['bad_frames']}, repeated "
            f"{m['repeated_frames']}, deadline misses {m['deadline_misses']}, not recorded "
            f"{m.get('recorder_dropped', 0)}, unauthenticated EMCY "
            f"{len(m.get('unauthenticated_emergencies') or [])}",
            f"nodes        {nodes}",
            f"files        {log_dir}/: vehicle.log, io.log, trajectory.csv, metrics.json, "
            "plant.json, <node>.json, <node>.out",
        ]
    )


def _announce_buses(specs: Mapping[str, BusSpec]) -> None:
    """Where the run's buses are, before it starts: a private fallback's ports are new."""
    from firmware.runtime.bus import sniff_hint

    for role, spec in specs.items():
        sys.stderr.write(f"{PROG} run: {role} bus {spec}; sniff it with: {sniff_hint(spec)}\n")


def run(args: argparse.Namespace) -> int:
    from escooter.launch import LaunchConfig, LaunchError, launch, parse_nodes
    from firmware.runtime.bus import sniff_hint

    scenario = load_scenario(args)  # fails here, once, rather than in every node
    if args.keep_going and args.mode != "realtime":
        # In lock-step the plant waits for every board's answer: without one, time stops.
        raise CliError("run: --keep-going needs --mode realtime (lock-step stops with a board)")
    check_specs(args)  # a SPEC's syntax too: bad input, before anything starts
    writable_dir(args.log_dir, "--log-dir")
    try:
        nodes = parse_nodes(args.nodes, args.mode)
    except LaunchError as e:
        raise CliError(f"run: {e}") from e  # bad input: exit 2
    security = security_of(args)  # the key read (or made) once, before any node starts
    if security.key is None:
        sys.stderr.write(
            f"{PROG} run: warning: authentication OFF (--no-auth): any sender on the bus "
            "can command torque\n"
        )
    try:
        config = LaunchConfig(
            log_dir=args.log_dir,
            mode=args.mode,
            scenario=args.scenario,
            duration=args.duration,
            seed=args.seed,
            vehicle=args.vehicle,
            io=args.io,
            nodes=nodes,
            hmi_on_terminal=args.hmi_terminal,
            announce=_announce_buses,
            secoc_key=None if security.key is None else Path(security.source),
            no_auth=security.key is None,
            keep_going=args.keep_going,
        )
        result = launch(config)
    except LaunchError as e:
        raise CliError(f"run: {e}", EXIT_FAILURE) from e
    if args.json:
        print(json.dumps(result.metrics, indent=2, allow_nan=False))
    else:
        print(_summary({"scenario": scenario.name, **result.metrics}, args.log_dir))
        for role, spec in result.specs.items():
            print(f"sniff {role:7s}  {sniff_hint(spec)}")
    if result.error is not None:
        error(f"run: {result.error}")
    m = result.metrics
    suspicious = _suspicious(m)
    if suspicious is not None:
        sys.stderr.write(f"{PROG} run: warning: {suspicious}\n")
    status = ride_status(
        result.status,
        fell=bool(m.get("fell")),
        safety_stop=bool(m.get("latched_faults")),
        ended_early=bool(m.get("ended_early", not m.get("plant_finished"))),
    )
    if status != result.status:
        error(f"run: {_verdict(m)} (exit {status}){_host_stalls(m)}")
    return status


def _host_stalls(m: Mapping[str, Any]) -> str:
    """Why a sound ride may have failed on a virtual machine: the host stopped a CPU for
    longer than the wheels wait for a command (escooter/host_steal.py)."""
    long = stalls_past_watchdog(m)
    if not long:
        return ""
    worst = max(long, key=lambda s: s[2])
    return (
        f"; the host stopped this machine's CPU {worst[1]} for {worst[2]:.0f} ms during the run "
        f"({len(long)} stall(s) past the wheels' {1e3 * COMMAND_TIMEOUT_S:.0f} ms command "
        "timeout, steal time in /proc/stat): no real-time run holds its deadlines through "
        "that, run it again on a quieter machine"
    )


def _verdict(m: Mapping[str, Any]) -> str:
    if m.get("fell"):
        return f"the rider fell (max tilt {fmt(m.get('max_tilt_deg'), '.1f', ' deg')})"
    latched = m.get("latched_faults") or {}
    if latched:
        faults = ", ".join(f"{sender} {code}" for sender, code in latched.items())
        if m.get("emergencies_authenticated", True):
            return f"safety stop: {faults} (never cleared)"
        return f"safety stop: {faults} (never cleared; --no-auth: unauthenticated, forgeable)"
    return f"the run ended early, at {fmt(m.get('duration_s'), '.3f', ' s')}"


def _suspicious(m: Mapping[str, Any]) -> str | None:
    """The line on frames on EMCY IDs that no board sent (escooter/emergencies.py)."""
    from escooter.emergencies import describe

    return describe(m.get("unauthenticated_emergencies") or [])
