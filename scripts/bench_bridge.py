#!/usr/bin/env python3
"""Throughput and added latency of `escooter bridge` between two loopback buses.

The bridge runs as its own process (`escooter bridge A B --json`) between bus A
(239.74.67.20) and bus B (239.74.67.21), each on a free port; this process is a node on
both. Every figure is measured next to the same measurement on one bus without the
bridge (node to node directly), the harness's own ceiling:

1. Throughput one way: 8-byte frames A -> B with at most --window frames in flight (so
   that no receive buffer overflows and a lost frame shows as a loss, not as a stall).
2. Throughput both ways at once: the same from A and from B together (frames/s each way).
3. Latency: one frame at a time A -> B, the next once it arrived; p50/p99 of send -> receive,
   and the difference to the direct path: what the bridge adds.

    .venv/bin/python scripts/bench_bridge.py [--frames 20000] [--pings 2000] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can

from firmware.runtime.loopback import LoopbackMulticastBus, free_ports
from firmware.runtime.stats import percentile

ROOT = Path(__file__).resolve().parent.parent
GROUP_A, GROUP_B = "239.74.67.20", "239.74.67.21"
RECV_TIMEOUT_S = 2.0  # a frame this late is lost


@dataclass
class Flow:
    frames: int
    received: int
    seconds: float

    @property
    def rate(self) -> float:
        return self.received / self.seconds


def flow(sender: can.BusABC, receiver: can.BusABC, frames: int, window: int, tag: int) -> Flow:
    """`frames` frames sender -> receiver, at most `window` unanswered; counts arrivals.
    `tag` is the first data byte, so that two flows on one bus tell their frames apart."""
    received = 0
    done = threading.Event()
    lock = threading.Condition()

    def receive() -> None:
        nonlocal received
        while received < frames:
            msg = receiver.recv(RECV_TIMEOUT_S)
            if msg is None:
                break
            if msg.data[0] == tag:
                with lock:
                    received += 1
                    lock.notify()
        done.set()

    reader = threading.Thread(target=receive, daemon=True)
    reader.start()
    start = time.perf_counter()
    for sent in range(frames):
        with lock:
            while sent - received >= window and not done.is_set():
                lock.wait(RECV_TIMEOUT_S)
        if done.is_set():
            break
        data = bytes([tag]) + sent.to_bytes(7, "little")
        sender.send(can.Message(arbitration_id=0x120, data=data, is_extended_id=False))
    reader.join()
    return Flow(frames, received, time.perf_counter() - start)


def latencies_ms(sender: can.BusABC, receiver: can.BusABC, pings: int) -> list[float]:
    result = []
    for i in range(pings):
        data = i.to_bytes(8, "little")
        start = time.perf_counter()
        sender.send(can.Message(arbitration_id=0x110, data=data, is_extended_id=False))
        while (msg := receiver.recv(RECV_TIMEOUT_S)) is not None and bytes(msg.data) != data:
            pass
        if msg is not None:
            result.append(1000.0 * (time.perf_counter() - start))
    return result


Nodes = tuple[LoopbackMulticastBus, LoopbackMulticastBus]  # a sender and a receiver


def both_ways(a: Nodes, b: Nodes, frames: int, window: int) -> tuple[Flow, Flow]:
    results: dict[str, Flow] = {}
    t = threading.Thread(target=lambda: results.update(ab=flow(a[0], b[1], frames, window, 1)))
    t.start()
    results["ba"] = flow(b[0], a[1], frames, window, 2)
    t.join()
    return results["ab"], results["ba"]


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far (Linux /proc; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_bridge(a: str, b: str) -> subprocess.Popen[str]:
    escooter = Path(sys.executable).parent / "escooter"
    command = [str(escooter)] if escooter.exists() else [sys.executable, "-m", "escooter"]
    proc = subprocess.Popen(
        [*command, "bridge", a, b, "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    ready, _, _ = select.select([proc.stderr], [], [], 30)
    line = proc.stderr.readline() if ready else ""
    if not line.startswith("escooter bridge: forwarding"):
        proc.kill()
        raise SystemExit(f"bench_bridge: the bridge did not start: {line}{proc.communicate()[1]}")
    return proc


@contextlib.contextmanager
def nodes(group: str, port: int) -> Iterator[Nodes]:
    """A sender and a receiver, fresh for each measurement: a node left idle on a bus
    fills its receive buffer and would lose the next measurement's first frames."""
    pair = LoopbackMulticastBus(group, port=port), LoopbackMulticastBus(group, port=port)
    try:
        yield pair
    finally:
        for bus in pair:
            bus.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20000, help="frames per flow")
    parser.add_argument("--window", type=int, default=200, help="frames in flight at most")
    parser.add_argument("--pings", type=int, default=2000, help="frames for the latency")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args()

    port_a, port_b = free_ports(2)
    a, b = (GROUP_A, port_a), (GROUP_B, port_b)

    with nodes(*a) as na:
        direct = flow(na[0], na[1], args.frames, args.window, 1)
    with nodes(*a) as na:
        direct_ms = latencies_ms(na[0], na[1], args.pings)
    proc = start_bridge(f"loopback:{GROUP_A},port={port_a}", f"loopback:{GROUP_B},port={port_b}")
    cpu_start = cpu_seconds(proc.pid)  # after start-up: imports are not forwarding
    try:
        with nodes(*a) as na, nodes(*b) as nb:
            one_way = flow(na[0], nb[1], args.frames, args.window, 1)
        with nodes(*a) as na, nodes(*b) as nb:
            ab, ba = both_ways(na, nb, args.frames, args.window)
        with nodes(*a) as na, nodes(*b) as nb:
            bridged_ms = latencies_ms(na[0], nb[1], args.pings)
        cpu_end = cpu_seconds(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    if proc.returncode != 0:
        raise SystemExit(f"bench_bridge: the bridge failed: {err}")
    counters = json.loads(out)
    forwarded = counters["a"]["forwarded"] + counters["b"]["forwarded"]
    cpu_us = None
    if cpu_start is not None and cpu_end is not None:
        cpu_us = 1e6 * (cpu_end - cpu_start) / forwarded

    def lat(values: list[float]) -> dict[str, float]:
        return {"p50": percentile(values, 0.50), "p99": percentile(values, 0.99), "n": len(values)}

    figures = {
        "direct_frames_per_s": direct.rate,
        "bridged_one_way_frames_per_s": one_way.rate,
        "bridged_both_ways_frames_per_s": [ab.rate, ba.rate],
        "lost": {
            "direct": direct.frames - direct.received,
            "one_way": one_way.frames - one_way.received,
            "both_ways": [ab.frames - ab.received, ba.frames - ba.received],
        },
        "latency_ms": {"direct": lat(direct_ms), "bridged": lat(bridged_ms)},
        "bridge_cpu_us_per_frame": cpu_us,
        "bridge_counters": counters,
        "settings": {"frames": args.frames, "window": args.window, "pings": args.pings},
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    added = {q: lat(bridged_ms)[q] - lat(direct_ms)[q] for q in ("p50", "p99")}
    print(f"frames per flow {args.frames}, window {args.window}, pings {args.pings}")
    print(f"throughput direct (one bus, no bridge)   {direct.rate:8.0f} frames/s")
    print(f"throughput through the bridge, one way    {one_way.rate:8.0f} frames/s")
    print(f"throughput through the bridge, both ways  {ab.rate:8.0f} + {ba.rate:.0f} frames/s")
    print(f"lost                                      {figures['lost']}")
    print(
        f"latency direct   p50 {lat(direct_ms)['p50']:.3f} ms  p99 {lat(direct_ms)['p99']:.3f} ms"
    )
    print(
        f"latency bridged  p50 {lat(bridged_ms)['p50']:.3f} ms  "
        f"p99 {lat(bridged_ms)['p99']:.3f} ms  (added p50 {added['p50']:.3f}, "
        f"p99 {added['p99']:.3f} ms)"
    )
    cpu = "n/a" if cpu_us is None else f"{cpu_us:.1f} us"
    print(f"bridge CPU per forwarded frame            {cpu} (both threads, all phases)")
    side_a, side_b = counters["a"], counters["b"]
    print(
        f"bridge counters  A forwarded {side_a['forwarded']}, B forwarded {side_b['forwarded']}, "
        f"echoes {side_a['echoes'] + side_b['echoes']}, "
        f"send errors {side_a['send_errors'] + side_b['send_errors']}"
    )


if __name__ == "__main__":
    main()
