#!/usr/bin/env python3
"""The floor under the real-time latency target: a tick's chain with no boards on it.

Issue 10 asks of a real-time `ride` a latency p99 of 1.5 ms (a tick's samples leaving the
plant → both drives of that tick back, as `escooter run` measures it). The chain of a tick
is plant → master → both wheels → plant, three wake-ups of processes that share the
machine's cores with the HMI and with each other. This measures that chain bare, on the
same loopback transport and at the same 200 Hz, with the same frames in the same bursts
(`scripts/bench_bus.py`'s ring: the plant's tick and samples in one burst, each wheel
answering its encoder sample with its status and position, the master answering the
samples with TORQUE_CMD, each wheel answering TORQUE_CMD with its drive at once, as the
real-time wheel board does), in three variants run one after the other:

- **bare**: no work at all, only the transport and the wake-ups;
- **floor spun**: on the chain, each process spins (CPU time) for as long as the floor of
  its board's part of it takes in a warm loop: the master decodes its three samples, runs
  filterpy's three filters and encodes TORQUE_CMD; a wheel decodes TORQUE_CMD and encodes
  its drive (compiled codecs, no E2E supervision, no MAC, no routing, no control law);
- **floor run**: that same code run in the chain's processes, where it pays for the cold
  caches of five processes taking turns on the cores;
- **measured**: spun for each board's CPU per tick as `escooter run --mode lockstep`
  measured it (--master-ms, --wheel-ms; bench_bus.py prints them), all of which a
  real-time board does in the period but not all on the chain; an upper reference.

The latency's p50 and p99 of each against the 1.5 ms target, and TORQUE_CMD's period jitter
p99 (its intervals on the wire, as `escooter run` measures it) against 0.5 ms. No design of
the boards brings the real system's figures below the floor run's, on this transport and
host.

    .venv/bin/python scripts/bench_chain.py [--duration 20] [--master-ms 0.72] [--wheel-ms 0.42]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from itertools import pairwise

from bench_bus import GROUP, PLANT_FRAMES, WHEEL_FRAMES, _frames, ring
from bench_floor import compiled_calls, cpu_per_call, filters_period

import can_db
from can_db.codec import Codec
from escooter.process_priority import prioritise
from firmware.runtime.clock import Mode
from firmware.runtime.loopback import LoopbackMulticastBus
from firmware.runtime.stats import percentile, percentiles_ms

PERIOD_S = 0.005  # 200 Hz, the boards' control and sample rate
LATENCY_TARGET_MS = 1.5
JITTER_TARGET_MS = 0.5
ROLES = ("master", *WHEEL_FRAMES, "hmi")
MASTER_SAMPLES = ("IMU_ACCEL", "IMU_GYRO", "POT_SAMPLE")


def spin(cpu_s: float) -> None:
    """Burn `cpu_s` of this process's CPU time: a board's work, without the board."""
    end = time.process_time() + cpu_s
    while time.process_time() < end:
        pass


def chain_node(role: str, port: int, work_s: float, run_floor: bool) -> None:
    """One process of the chain: answers as the real-time board of `role` does, after
    `work_s` of CPU spun, or the floor's own code run (`run_floor`)."""
    frames = _frames()
    floor = floor_work(role) if run_floor else None

    def work() -> None:
        if floor is not None:
            floor()
        else:
            spin(work_s)

    bus = LoopbackMulticastBus(channel=GROUP, port=port)
    # As `escooter run` runs the board of `role`, from the normal class (not the plant's).
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    prioritise(role, Mode.REALTIME)
    bus.send(frames["HEARTBEAT_HMI"])  # ready
    stop_id = frames["EMCY_MASTER"].arbitration_id
    last_sample = frames["POT_SAMPLE"].arbitration_id  # the tick's last: the period runs
    command = frames["TORQUE_CMD"]
    wheel = WHEEL_FRAMES.get(role)
    if wheel is not None:
        encoder_id = frames[wheel[0]].arbitration_id
        status = [frames[n] for n in wheel[1]]
        drive = frames[wheel[2]]
    while True:
        msg = bus.recv(1.0)
        if msg is None:
            continue
        if msg.arbitration_id == stop_id:
            break
        if role == "master" and msg.arbitration_id == last_sample:
            work()
            bus.send(command)
        elif wheel is not None and msg.arbitration_id == encoder_id:
            bus.send_burst(status)
        elif wheel is not None and msg.arbitration_id == command.arbitration_id:
            work()
            bus.send(drive)
    bus.shutdown()


def chain_latencies(
    seconds: float, master_s: float, wheel_s: float, run_floor: bool
) -> tuple[list[float], int, list[float]]:
    """Latencies [s] of `seconds` of ticks at 200 Hz, the ticks whose drives were not
    both back by the next tick (a deadline miss), and TORQUE_CMD's wire times [s]."""
    work = {"master": master_s, "wheel_left": wheel_s, "wheel_right": wheel_s, "hmi": 0.0}

    def node_args(role: str) -> list[str]:
        return ["--node", role, "--work", repr(work[role]), *(["--run-floor"] * run_floor)]

    latencies: list[float] = []
    commands: list[float] = []
    misses = 0
    with ring(__file__, ROLES, node_args) as (bus, frames):
        drives = {frames["MOTOR_DRIVE_L"].arbitration_id, frames["MOTOR_DRIVE_R"].arbitration_id}
        burst = [frames[name] for name in PLANT_FRAMES]
        command_id = frames["TORQUE_CMD"].arbitration_id
        ticks = round(seconds / PERIOD_S)
        next_tick = time.perf_counter() + PERIOD_S
        for _ in range(ticks):
            time.sleep(max(0.0, next_tick - time.perf_counter()))
            sent = time.perf_counter()
            bus.send_burst(burst)
            next_tick += PERIOD_S
            got: set[int] = set()
            while got != drives:
                msg = bus.recv(max(0.0, next_tick - time.perf_counter()))
                if msg is None:
                    break
                if msg.arbitration_id in drives:
                    got.add(msg.arbitration_id)
                elif msg.arbitration_id == command_id:
                    commands.append(msg.timestamp)
            if got == drives:
                latencies.append(time.perf_counter() - sent)
            else:
                misses += 1
                while bus.recv(0.0) is not None:  # the late drives: not the next tick's
                    pass
    return latencies, misses, commands


def _compiled(codec: Codec, name: str) -> tuple[Callable[[], object], Callable[[], object]]:
    """(decode, encode) of one frame of `name` at its DBC defaults, on its compiled codec."""
    return compiled_calls(codec, name, bytes(codec.encode(name, codec.defaults(name)).data))


def floor_work(role: str) -> Callable[[], None]:
    """The floor of `role`'s part of the chain as code: the master decodes its three samples,
    runs filterpy's three filters (`bench_floor.filters_period`) and encodes TORQUE_CMD; a
    wheel decodes TORQUE_CMD and encodes its drive; the HMI does nothing."""
    vehicle, io = Codec(can_db.load_vehicle()), Codec(can_db.load_io())
    if role == "master":
        decodes = [_compiled(io, name)[0] for name in MASTER_SAMPLES]
        period, encode = filters_period(), _compiled(vehicle, "TORQUE_CMD")[1]

        def master() -> None:
            for decode in decodes:
                decode()
            period()
            encode()

        return master
    if role in WHEEL_FRAMES:
        decode = _compiled(vehicle, "TORQUE_CMD")[0]
        encode = _compiled(io, WHEEL_FRAMES[role][2])[1]

        def wheel() -> None:
            decode()
            encode()

        return wheel
    return lambda: None


def report(
    name: str, master_s: float, wheel_s: float, seconds: float, run_floor: bool = False
) -> None:
    latencies, misses, commands = chain_latencies(seconds, master_s, wheel_s, run_floor)
    # As `escooter run` measures it: TORQUE_CMD's intervals on the wire against the period.
    jitter = percentile([abs(b - a - PERIOD_S) for a, b in pairwise(commands)], 0.99)
    if len(latencies) < 100:
        raise SystemExit(f"bench_chain: only {len(latencies)} ticks came back; run it again")
    work = (
        "the floor's code"
        if run_floor
        else f"master {1e3 * master_s:.3f} ms, wheel {1e3 * wheel_s:.3f} ms"
    )
    latency = percentiles_ms(latencies)  # as `escooter run` reports its ticks' latency
    print(
        f"  {name:11s} {work} on the chain: "
        f"latency p50 {latency['p50']:.2f} ms, p99 {latency['p99']:.2f} ms, "
        f"max {latency['max']:.2f} ms; TORQUE_CMD jitter p99 {1e3 * (jitter or 0.0):.2f} ms; "
        f"{misses} of {len(latencies) + misses} ticks late",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of ticks per variant")
    ap.add_argument("--master-ms", type=float, default=0.72, help="master's CPU per tick [ms]")
    ap.add_argument("--wheel-ms", type=float, default=0.42, help="a wheel's CPU per tick [ms]")
    ap.add_argument("--repeat", type=int, default=3, help="timings of each floor part (best of)")
    ap.add_argument("--node", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--work", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--run-floor", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.node:
        chain_node(args.node, args.port, args.work, args.run_floor)
        return
    if args.duration < 1.0 or args.repeat < 1:
        ap.error("--duration takes 1 s or more, --repeat a count of 1 or more")
    if args.master_ms < 0 or args.wheel_ms < 0:
        ap.error("--master-ms and --wheel-ms take a CPU time of 0 ms or more")
    master_s = cpu_per_call(floor_work("master"), 2000, args.repeat)
    wheel_s = cpu_per_call(floor_work("wheel_left"), 2000, args.repeat)
    prioritise("plant", Mode.REALTIME)  # this process is the plant
    print(
        f"machine: {os.cpu_count()} cores; loopback fallback bus; 200 Hz; {args.duration:g} s "
        f"of ticks per variant; the chain plant → master → both wheels → plant; targets: "
        f"latency p99 {LATENCY_TARGET_MS:g} ms, TORQUE_CMD jitter p99 {JITTER_TARGET_MS:g} ms"
    )
    report("bare", 0.0, 0.0, args.duration)
    report("floor spun", master_s, wheel_s, args.duration)
    report("floor run", master_s, wheel_s, args.duration, run_floor=True)
    report("measured", 1e-3 * args.master_ms, 1e-3 * args.wheel_ms, args.duration)


if __name__ == "__main__":
    main()
