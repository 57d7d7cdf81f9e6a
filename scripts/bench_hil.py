#!/usr/bin/env python3
"""Hardware in the loop through an emulated SLCAN adapter, next to the same run without it.

Both rows are the same real-time `ride`, measured the same way: `escooter run --nodes
master,wheel_left,hmi` (plant, master, left wheel, HMI) on the loopback fallback, and the
right wheel as its own `escooter node wheel --side right` started first. The only
difference is the right wheel's vehicle bus:

- fallback: ``loopback:`` straight onto the vehicle bus;
- slcan: ``slcan:<pty>`` through python-can's own slcan interface, into an `SlcanPty` in
  this process whose backend is the vehicle bus.

Per row: fell, max tilt, speed rms error, real-time factor, latency p50/p99/max (a tick's
samples leaving the plant → both drives of that tick back), TORQUE_CMD jitter p99, drive and
deadline misses, lost and bad frames (every board, the right wheel included), the right
wheel's CPU (user + system, /proc, during the run only) and this process's (the adapter's
threads). Then the transport alone: one frame's one-way latency over each path, idle.

    .venv/bin/python scripts/bench_hil.py [--duration 35] [--runs 1] [--hops 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

import can_db
from can_db.codec import Codec
from escooter.slcan_pty import SlcanPty
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

ROOT = Path(__file__).resolve().parent.parent
VEHICLE_GROUP, IO_GROUP = "239.74.67.51", "239.74.67.52"
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def wait_for_heartbeat(bus: can.BusABC, name: str, timeout: float = 60.0) -> None:
    codec = Codec(can_db.load_vehicle())
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = bus.recv(0.1)
        decoded = msg is not None and codec.decode(msg)
        if decoded and decoded[0] == name:
            return
    raise SystemExit(f"bench_hil: no {name} within {timeout:g} s: the right wheel never booted")


def ride(setup: str, duration: float) -> dict[str, Any]:
    """One real-time ride with the right wheel on `setup` ("fallback" or "slcan")."""
    vehicle_port, io_port = free_ports(2)
    vehicle = f"loopback:{VEHICLE_GROUP},port={vehicle_port}"
    io = f"loopback:{IO_GROUP},port={io_port}"
    backend = LoopbackMulticastBus(VEHICLE_GROUP, port=vehicle_port)
    adapter = SlcanPty(backend) if setup == "slcan" else None
    wheel_vehicle = f"slcan:{adapter.device}@1000000,sleep_after_open=0" if adapter else vehicle
    common = ["--mode", "realtime", "--scenario", "ride", "--duration", str(duration)]
    with tempfile.TemporaryDirectory() as logs:
        wheel = subprocess.Popen(
            [sys.executable, "-m", "escooter", "node", "wheel", "--side", "right",
             "--vehicle", wheel_vehicle, "--io", io, *common, "--log-dir", logs],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            # Not on `backend`: the adapter's own sends never come back to it.
            with LoopbackMulticastBus(VEHICLE_GROUP, port=vehicle_port) as sniffer:
                wait_for_heartbeat(sniffer, "HEARTBEAT_WHEEL_R")
            wheel_cpu, own_cpu = cpu_seconds(wheel.pid), resource.getrusage(resource.RUSAGE_SELF)
            before = dict(vars(adapter.stats)) if adapter else {}
            start = time.monotonic()
            run = subprocess.run(
                [sys.executable, "-m", "escooter", "run", "--nodes", "master,wheel_left,hmi",
                 "--vehicle", vehicle, "--io", io, *common, "--log-dir", logs, "--json"],
                cwd=ROOT, capture_output=True, text=True, check=False,
            )  # fmt: skip
            wall = time.monotonic() - start
            wheel_cpu = cpu_seconds(wheel.pid) - wheel_cpu
            after = resource.getrusage(resource.RUSAGE_SELF)
            own = (after.ru_utime - own_cpu.ru_utime) + (after.ru_stime - own_cpu.ru_stime)
        finally:
            wheel.send_signal(signal.SIGTERM)
            _, err = wheel.communicate(timeout=10)
            if adapter is not None:
                adapter.close()
            backend.shutdown()
        if run.returncode != 0 or wheel.returncode != 0:
            raise SystemExit(f"bench_hil: the {setup} ride failed:\n{run.stderr}\n{err}")
        metrics = json.loads(run.stdout)
        stats = json.loads((Path(logs) / "wheel_right.json").read_text())["stats"]
    metrics["lost_frames"] += sum(stats["lost"].values())
    metrics["bad_frames"] += sum(sum(r.values()) for r in stats["bad"].values())
    metrics["deadline_misses"] += sum(stats["deadline_misses"].values())
    metrics["wheel_cpu_percent"] = 100.0 * wheel_cpu / wall
    metrics["adapter_cpu_percent"] = 100.0 * own / wall if adapter else None
    metrics["adapter"] = (
        None
        if adapter is None
        else {key: value - before[key] for key, value in vars(adapter.stats).items()}
    )
    metrics["wall_s"] = wall
    return metrics


def one_way_ms(send: Callable[[can.Message], None], recv: Callable[[], can.Message | None],
               count: int) -> tuple[float, float]:  # fmt: skip
    """p50 and p99 of send → recv, one frame in flight at a time [ms]."""
    samples = []
    msg = can.Message(arbitration_id=0x120, is_extended_id=False, data=bytes(8))
    for _ in range(count):
        start = time.perf_counter()
        send(msg)
        got = recv()
        while got is not None and got.arbitration_id != 0x120:
            got = recv()
        if got is None:
            raise SystemExit("bench_hil: a frame was lost on an idle path; run it again")
        samples.append(1e3 * (time.perf_counter() - start))
    samples.sort()
    return statistics.median(samples), samples[int(0.99 * (len(samples) - 1))]


def hops(count: int) -> dict[str, tuple[float, float]]:
    """One-way latency of one frame over each path, in this process, machine idle."""
    port = free_ports()[0]
    a, b, backend = (LoopbackMulticastBus(VEHICLE_GROUP, port=port) for _ in range(3))
    adapter = SlcanPty(backend)
    try:
        # Before the host opens the adapter's channel, which drops the frames meanwhile:
        # they must not wait in the pty for the next measurement.
        out = {"loopback -> loopback": one_way_ms(a.send, lambda: b.recv(1.0), count)}
        host = can.Bus(
            interface="slcan", channel=adapter.device, bitrate=1_000_000, sleep_after_open=0
        )
        try:
            # python-can does not wait for the answers to its opening commands; the adapter
            # answers in order, so once V is answered the channel is open.
            host.get_version(1.0)
            out["loopback -> adapter -> slcan host"] = one_way_ms(
                a.send, lambda: host.recv(1.0), count
            )
            out["slcan host -> adapter -> loopback"] = one_way_ms(
                host.send, lambda: a.recv(1.0), count
            )
        finally:
            host.shutdown()
        return out
    finally:
        adapter.close()
        for bus in (a, b, backend):
            bus.shutdown()


ROWS: list[tuple[str, Callable[[dict[str, Any]], str]]] = [
    ("fell / max tilt", lambda m: f"{m['fell']} / {m['max_tilt_deg']:.2f} deg"),
    ("speed rms error", lambda m: f"{m['speed_rms_error_mps']:.3f} m/s"),
    ("real-time factor", lambda m: f"{m['realtime_factor']:.4f}"),
    (
        "latency p50 / p99 / max",
        lambda m: "{p50:.2f} / {p99:.2f} / {max:.2f} ms".format(**m["latency_ms"]),
    ),
    ("TORQUE_CMD jitter p99", lambda m: f"{m['period_jitter_ms']:.2f} ms"),
    ("drive / deadline misses", lambda m: f"{m['drive_misses']} / {m['deadline_misses']}"),
    ("lost / bad frames", lambda m: f"{m['lost_frames']} / {m['bad_frames']}"),
    ("right wheel CPU", lambda m: f"{m['wheel_cpu_percent']:.1f} % of a core"),
    (
        "adapter threads CPU",
        lambda m: "-" if m["adapter_cpu_percent"] is None else f"{m['adapter_cpu_percent']:.1f} %",
    ),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=35.0, help="ride [s] (35: all of it)")
    ap.add_argument("--runs", type=int, default=1, help="rides per setup, alternating")
    ap.add_argument("--hops", type=int, default=2000, help="frames per one-way measurement")
    args = ap.parse_args()

    # The table is this tool's output (as bench_bus.py's), hence print, not logging.
    print(
        f"machine: {os.cpu_count()} cores; ride {args.duration:g} s in real time, 200 Hz",
        flush=True,
    )
    results: dict[str, list[dict[str, Any]]] = {"fallback": [], "slcan": []}
    for _ in range(args.runs):
        for setup in results:
            results[setup].append(ride(setup, args.duration))
    width = 26
    print(f"{'':{width}}{'fallback':>30}{'right wheel via SLCAN':>30}")
    for run in range(args.runs):
        for label, cell in ROWS:
            row = [cell(results[setup][run]) for setup in results]
            print(f"{label:{width}}{row[0]:>30}{row[1]:>30}")
        adapter = results["slcan"][run]["adapter"]
        wall = results["slcan"][run]["wall_s"]
        rates = f"{adapter['to_host'] / wall:.0f}/s in, {adapter['to_backend'] / wall:.0f}/s out"
        print(f"{'adapter frames (run wall)':{width}}{'-':>30}{rates:>30}")
        print(f"{'adapter overruns':{width}}{'-':>30}{adapter['dropped_overrun']:>30}")
        if run + 1 < args.runs:
            print()

    print("\none frame, one way, idle (p50 / p99):")
    paths = hops(args.hops)
    for path, (p50, p99) in paths.items():
        print(f"  {path:36} {p50:.3f} / {p99:.3f} ms")

    fallback, slcan = results["fallback"][-1], results["slcan"][-1]
    extra = slcan["latency_ms"]["p50"] - fallback["latency_ms"]["p50"]
    to_host = paths["loopback -> adapter -> slcan host"][0]
    print(
        "\nwhat limits each (last run):\n"
        "  fallback: the chain plant -> master -> wheels -> plant is four process wake-ups "
        "in a row, each with its Python decode and encode, on "
        f"{os.cpu_count()} cores shared by six processes; the tail is the machine's stalls.\n"
        f"  slcan: the chain's p50 is {extra:+.2f} ms longer. Idle, one frame into the host "
        f"takes {to_host:.3f} ms: the adapter's thread wakes and writes a line, and "
        "python-can's slcan reads it one byte per read() (pyserial: a select and a read "
        "each, ~20 per frame), which also puts the right wheel at "
        f"{slcan['wheel_cpu_percent']:.1f} % of a core against "
        f"{fallback['wheel_cpu_percent']:.1f} % on the fallback; the adapter's threads add "
        f"{slcan['adapter_cpu_percent']:.1f} %. Under load those wake-ups queue behind the "
        "other processes', which is the rest of the difference."
    )


if __name__ == "__main__":
    main()
