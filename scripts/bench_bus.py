#!/usr/bin/env python3
"""Benchmark of the whole system on the bus, with the figures the issue asks for.

1. Lock-step, five processes (plant, master, two wheels, HMI) on the loopback fallback,
   `push`: the real-time factor, next to a **bare ring** measured in the same run — five
   processes passing the same frames (same IDs and lengths, in the same order, with the
   same dependencies: encoder → wheel status, position and motor drive, the drive held
   until the torque command of the tick before is in; samples → torque command; both
   drives → next tick) through the same transport, in the same bursts (the plant's tick
   and samples in one, a wheel's status and position in one), with no decoding and no
   work; the median of --lockstep-runs runs (10 by default), each one's CPU per tick
   summed over the five processes (/proc, start-up excluded); and the floor of the work:
   the same five boards in one process on the same transport, visited in turn, so that no
   frame waits for a process to wake up (CPU per tick).
2. Real time, `ride` for --realtime-duration seconds (60 by default), --realtime-runs
   times (1 by default): deadline misses,
   latency p50/p99 (a tick's samples leaving the plant → both drives of that tick back),
   TORQUE_CMD period jitter p99, vehicle-bus load.
3. Vehicle-bus load from the DBC's cycle times at 125/250/500/1000 kbit/s.

    .venv/bin/python scripts/bench_bus.py [--duration 5] [--lockstep-runs 10]
        [--realtime-duration 60] [--realtime-runs 1]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import can

import can_db
from can_db.bus_load import STANDARD_BITRATES, bus_load_percent
from can_db.codec import Codec
from escooter.bench import make_boards
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.clock import Mode
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports
from firmware.runtime.node import Node
from plant.scenario import load

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.67.9"


def escooter_run(mode: str, scenario: str, duration: float) -> dict:
    port = free_ports()[0]
    with tempfile.TemporaryDirectory() as logs:
        cmd = [
            str(Path(sys.executable).parent / "escooter"), "run", "--mode", mode,
            "--scenario", scenario, "--duration", str(duration), "--log-dir", logs, "--json",
            "--vehicle", f"loopback:239.74.67.11,port={port}",
            "--io", f"loopback:239.74.67.12,port={port + 1}",
        ]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT)
    if out.returncode != 0:
        raise SystemExit(f"bench_bus: escooter run failed:\n{out.stderr}")
    return json.loads(out.stdout)


# --- the bare ring -------------------------------------------------------------------------


def _frames() -> dict[str, can.Message]:
    vehicle, io = Codec(can_db.load_vehicle()), Codec(can_db.load_io())
    out = {}
    for codec in (vehicle, io):
        for name in codec.names:
            message = codec.message(name)
            out[name] = can.Message(
                arbitration_id=message.frame_id, data=bytes(message.length), is_extended_id=False
            )
    return out


# Who answers what, with what: the same frames as the boards. A wheel answers its encoder
# sample with its status, position and drive, the drive only once the torque command of
# the tick before has come (as a lock-step wheel board with one period of delay does).
WHEEL_FRAMES = {
    "wheel_left": ("ENCODER_L", ["WHEEL_STATUS_L", "WHEEL_POS_L"], "MOTOR_DRIVE_L"),
    "wheel_right": ("ENCODER_R", ["WHEEL_STATUS_R", "WHEEL_POS_R"], "MOTOR_DRIVE_R"),
}
MASTER_ANSWERS = {"POT_SAMPLE": ["TORQUE_CMD"]}
RING_ROLES = ("master", *WHEEL_FRAMES, "hmi")
PLANT_FRAMES = ["PLANT_TICK", "ENCODER_L", "ENCODER_R", "IMU_ACCEL", "IMU_GYRO", "POT_SAMPLE"]


def ring_node(role: str, port: int) -> None:
    frames = _frames()
    bus = LoopbackMulticastBus(channel=GROUP, port=port)
    bus.send(frames["HEARTBEAT_HMI"])  # ready
    stop_id = frames["EMCY_MASTER"].arbitration_id
    answers = {}
    if role == "master":
        answers = {
            frames[k].arbitration_id: [frames[n] for n in v] for k, v in MASTER_ANSWERS.items()
        }
    wheel = WHEEL_FRAMES.get(role)
    if wheel is not None:
        encoder_id = frames[wheel[0]].arbitration_id
        status = [frames[n] for n in wheel[1]]
        drive = frames[wheel[2]]
    command_id = frames["TORQUE_CMD"].arbitration_id
    commanded = True  # the drive of the first tick needs no command
    pending = False
    while True:
        msg = bus.recv(1.0)
        if msg is None:
            continue
        if msg.arbitration_id == stop_id:
            break
        for reply in answers.get(msg.arbitration_id, ()):
            bus.send(reply)
        if wheel is None:
            continue
        if msg.arbitration_id == encoder_id:
            bus.send_burst(status)  # as the wheel board's two vehicle-bus frames go
            pending = True
        elif msg.arbitration_id == command_id:
            commanded = True
        if pending and commanded:
            bus.send(drive)
            pending = commanded = False
    bus.shutdown()


@contextlib.contextmanager
def ring(
    script: str, roles: Sequence[str], node_args: Callable[[str], list[str]]
) -> Iterator[tuple[LoopbackMulticastBus, dict[str, can.Message]]]:
    """The ring's processes, one per role (`script` with `node_args(role)` and the port),
    up and ready; the plant's bus and the frames by name. Stopped on the way out."""
    port = free_ports()[0]
    frames = _frames()
    bus = LoopbackMulticastBus(channel=GROUP, port=port)
    procs = [
        subprocess.Popen([sys.executable, script, *node_args(role), "--port", str(port)])
        for role in roles
    ]
    try:
        ready_id = frames["HEARTBEAT_HMI"].arbitration_id
        seen = 0
        deadline = time.monotonic() + 30.0
        while seen < len(roles) and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            seen += msg is not None and msg.arbitration_id == ready_id
        if seen < len(roles):
            raise SystemExit(f"{Path(script).name}: the ring's processes did not come up in 30 s")
        yield bus, frames
        bus.send(frames["EMCY_MASTER"])
    finally:
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        bus.shutdown()


def bare_ring(ticks: int, period_s: float) -> float:
    """Real-time factor of the bare ring: ticks × period / wall seconds."""
    with ring(__file__, RING_ROLES, lambda role: ["--ring-node", role]) as (bus, frames):
        drives = {frames["MOTOR_DRIVE_L"].arbitration_id, frames["MOTOR_DRIVE_R"].arbitration_id}
        start = time.perf_counter()
        burst = [frames[name] for name in PLANT_FRAMES]
        for _ in range(ticks):
            bus.send_burst(burst)
            got: set[int] = set()
            while got != drives:
                msg = bus.recv(1.0)
                if msg is None:
                    raise SystemExit("bench_bus: the bare ring lost a frame; run it again")
                if msg.arbitration_id in drives:
                    got.add(msg.arbitration_id)
        wall = time.perf_counter() - start
    return ticks * period_s / wall


def work_floor(ticks: int) -> float:
    """CPU seconds per tick of the five boards in one process on loopback buses, each node
    drained in turn until the plant has published `ticks` more ticks."""
    scenario = load("push")
    boards = make_boards(scenario, Mode.LOCKSTEP)
    vehicle_port, io_port = free_ports(2)

    def buses() -> dict[str, can.BusABC]:
        return {
            VEHICLE: LoopbackMulticastBus("239.74.67.13", port=vehicle_port),
            IO: LoopbackMulticastBus("239.74.67.14", port=io_port),
        }

    nodes = [Node(board, buses(), Mode.LOCKSTEP) for board in boards.in_order()]
    plant = boards.plant

    def run_to(tick: int) -> None:
        idle = 0
        while plant.tick < tick and not plant.finished:
            idle = 0 if sum(node.drain() for node in nodes) else idle + 1
            if idle > 100:  # nothing moved for 100 rounds: a frame was lost
                raise SystemExit("bench_bus: the one-process floor stalled; run it again")

    try:
        for node in nodes:
            node.start()
        run_to(200)  # past start-up and the first filter steps
        start_tick, start_cpu = plant.tick, time.process_time()
        run_to(start_tick + ticks)
        return (time.process_time() - start_cpu) / (plant.tick - start_tick)
    finally:
        for node in nodes:
            node.stop_node()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0, help="lock-step push [s]")
    ap.add_argument("--lockstep-runs", type=int, default=10, help="lock-step runs (median)")
    ap.add_argument("--realtime-duration", type=float, default=60.0, help="real-time ride [s]")
    ap.add_argument("--realtime-runs", type=int, default=1, help="real-time rides")
    ap.add_argument("--ring-node", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ring_node:
        ring_node(args.ring_node, args.port)
        return

    if args.lockstep_runs < 1 or args.realtime_runs < 1:
        ap.error("--lockstep-runs and --realtime-runs take a count of 1 or more")
    print(f"machine: {os.cpu_count()} cores; loopback fallback bus; 200 Hz control", flush=True)
    ticks = round((args.duration + 1.0) * 200)  # the run's ticks, with the 1 s calibration
    ring = bare_ring(ticks, 0.005)
    runs = []
    for n in range(args.lockstep_runs):
        lock = escooter_run("lockstep", "push", args.duration)
        runs.append(lock)
        cpu = lock.get("cpu_ms_per_tick") or {}
        nodes = ", ".join(f"{name} {ms:.2f}" for name, ms in cpu.items() if name != "total")
        print(
            f"  run {n + 1}: {lock['realtime_factor']:.2f}x real time; latency p50 "
            f"{lock['latency_ms']['p50']:.2f} ms, p99 {lock['latency_ms']['p99']:.2f} ms; "
            f"resends {lock['resends']}, lost {lock['lost_frames']}, bad {lock['bad_frames']}; "
            + (f"CPU per tick {cpu['total']:.2f} ms ({nodes})" if cpu else "CPU not measured"),
            flush=True,
        )
    factor = statistics.median(r["realtime_factor"] for r in runs)
    totals = [r["cpu_ms_per_tick"]["total"] for r in runs if r.get("cpu_ms_per_tick")]
    print(
        f"lock-step push {args.duration:g} s, 5 processes, median of {len(runs)}: {factor:.2f}x "
        f"real time; bare ring {ring:.2f}x; ratio {factor / ring:.2f}"
    )
    if totals:
        print(
            f"  CPU per tick summed over the processes (/proc, start-up excluded), median: "
            f"{statistics.median(totals):.2f} ms"
        )
    floor = work_floor(800)
    print(
        f"  the boards in one process, same transport, no wake-ups: {1e3 * floor:.2f} ms of CPU "
        f"per tick (the bare ring takes {1e3 * 0.005 / ring:.2f} ms of wall time per tick)"
    )

    clean = 0
    for n in range(args.realtime_runs if args.realtime_duration > 0 else 0):
        rt = escooter_run("realtime", "ride", args.realtime_duration)
        lat = rt["latency_ms"]
        clean += rt["deadline_misses"] == 0
        print(
            f"real-time ride {args.realtime_duration:g} s, run {n + 1}: deadline misses "
            f"{rt['deadline_misses']}, drive misses {rt['drive_misses']}, "
            f"latency p50 {lat['p50']:.2f} ms p99 "
            f"{lat['p99']:.2f} ms max {lat['max']:.2f} ms, TORQUE_CMD jitter p99 "
            f"{rt['period_jitter_ms']:.2f} ms, vehicle bus {rt['bus_load_percent']:.1f} % at "
            f"1 Mbit/s, host stalls {len(rt['host_stalls'])}, fell {rt['fell']}",
            flush=True,
        )
    if args.realtime_duration > 0 and args.realtime_runs > 1:
        print(f"  runs with no deadline miss: {clean} of {args.realtime_runs}")

    vehicle = can_db.load_vehicle()
    loads = {b: bus_load_percent(vehicle, b) for b in STANDARD_BITRATES}
    lowest = min((b for b, load in loads.items() if load < 50.0), default=None)
    print(
        "vehicle-bus load from the DBC: "
        + ", ".join(f"{b // 1000} kbit/s {load:.1f} %" for b, load in loads.items())
    )
    print(f"  lowest standard bitrate under 50 %: {lowest // 1000 if lowest else None} kbit/s")


if __name__ == "__main__":
    main()
