"""Whole runs of `escooter run` on the loopback fallback: five processes, real frames.

Each test takes its own ports, so runs never hear each other; nothing leaves the host.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

import can_db
from firmware.runtime.loopback import MAX_BURST_FRAMES, free_ports

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def run(tmp_path: Path, *args: str, vehicle_opts: str = "", io_opts: str = "") -> dict:
    port = free_ports()[0]
    cmd = [
        sys.executable, "-m", "escooter", "run", "--log-dir", str(tmp_path), "--json",
        "--vehicle", f"loopback:239.74.67.21,port={port}{vehicle_opts}",
        "--io", f"loopback:239.74.67.22,port={port + 1}{io_opts}", *args,
    ]  # fmt: skip
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def read_log(path: Path) -> list[tuple[float, int, bytes]]:
    """The raw frames of a candump -L log: (time stamp, ID, data)."""
    return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.CanutilsLogReader(path)]


def test_real_time_periods_match_the_dbc_cycle_times(tmp_path):
    """Tolerance: the median period within 3 % of GenMsgCycleTime. (Five processes on two
    cores jitter single periods by a few ms, and the start and the clean stop add a gap or
    an extra frame; the median says whether the sender keeps its cycle.)"""
    m = run(tmp_path, "--mode", "realtime", "--scenario", "push", "--duration", "3")
    assert m["plant_finished"]
    db = cantools.database.load_file(str(can_db.VEHICLE_DBC), strict=True)
    stamps: dict[str, list[float]] = defaultdict(list)
    for t, can_id, data in read_log(tmp_path / "vehicle.log"):
        message = db.get_message_by_frame_id(can_id)
        message.decode(data)  # every frame seen decodes with the DBC
        stamps[message.name].append(t)
    checked = 0
    for message in db.messages:
        if message.cycle_time is None or len(stamps[message.name]) < 10:
            continue
        period = np.median(np.diff(stamps[message.name]))
        assert period == pytest.approx(message.cycle_time / 1000.0, rel=0.03), message.name
        checked += 1
    assert checked >= 8  # TORQUE_CMD, WHEEL_STATUS/POS ×2, MASTER_*, HMI_STATUS, heartbeats
    assert m["period_jitter_ms"] is not None and m["bus_load_percent"] < 25.0


def test_a_lost_frame_does_not_hang_lock_step(tmp_path):
    """The fallback loses frames (injected here: every 97th/101st received); the plant
    re-sends the tick after its timeout, the boards answer from their caches."""
    m = run(
        tmp_path,
        "--mode", "lockstep", "--scenario", "push", "--duration", "1",
        vehicle_opts=",drop_every=101", io_opts=",drop_every=97",
    )  # fmt: skip
    assert m["plant_finished"] and m["rows"] == 200 and not m["fell"]
    assert m["resends"] > 0
    assert m["lost_frames"] > 0  # counted by the rolling counters
    assert m["bad_frames"] == 0


def _tx_packets() -> dict[str, int]:
    counters = {}
    for line in Path("/proc/net/dev").read_text().splitlines()[2:]:
        name, fields = line.split(":", 1)
        counters[name.strip()] = int(fields.split()[9])  # transmit packets
    return counters


def test_a_ride_on_the_fallback_stays_on_loopback(tmp_path):
    before = _tx_packets()
    m = run(tmp_path, "--mode", "lockstep", "--scenario", "ride", "--duration", "1")
    after = _tx_packets()
    frames = sum(m["frames"].values())
    assert frames > 3000
    datagrams = after["lo"] - before["lo"]  # a frame each, or a burst of frames
    assert datagrams >= frames / MAX_BURST_FRAMES
    for name in after:
        if name != "lo":
            # Other programs on the machine may send a little; the run's frames must not.
            assert after[name] - before.get(name, 0) < 0.05 * datagrams, name


@pytest.mark.parametrize(
    ("node", "command", "stop_frame"),
    [
        (["master"], "TORQUE_CMD", {"TORQUE_L": 0.0, "TORQUE_R": 0.0, "MODE": 0}),
        (["wheel", "--side", "left"], "MOTOR_DRIVE_L", {"DRIVE_TORQUE": 0.0}),
    ],
)
def test_sigint_commands_zero_torque_and_says_stopped(node, command, stop_frame):
    import signal
    import time

    from can_db.codec import Codec
    from firmware.runtime.loopback import LoopbackMulticastBus

    port = free_ports()[0]
    groups = {"vehicle": ("239.74.67.23", port), "io": ("239.74.67.24", port + 1)}
    sniffers = {role: LoopbackMulticastBus(channel=g, port=p) for role, (g, p) in groups.items()}
    codecs = {"vehicle": Codec(can_db.load_vehicle()), "io": Codec(can_db.load_io())}
    cmd = [
        sys.executable, "-m", "escooter", "node", *node, "--mode", "realtime",
        "--vehicle", f"loopback:{groups['vehicle'][0]},port={port}",
        "--io", f"loopback:{groups['io'][0]},port={port + 1}",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen: list[tuple[str, dict]] = []

    def drain(until: float) -> None:
        while time.monotonic() < until:
            for role, bus in sniffers.items():
                msg = bus.recv(0.01)
                decoded = msg is not None and codecs[role].decode(msg)
                if decoded:
                    seen.append(decoded)

    try:
        heartbeat = can_db.heartbeat_name("MASTER" if node[0] == "master" else "WHEEL_L")
        end = time.monotonic() + 60.0
        while not any(n == heartbeat for n, _ in seen) and time.monotonic() < end:
            drain(time.monotonic() + 0.1)
        assert any(n == heartbeat for n, _ in seen), "the node never booted"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        drain(time.monotonic() + 0.3)
    finally:
        if proc.poll() is None:
            proc.kill()
        for bus in sniffers.values():
            bus.shutdown()
    assert proc.returncode == 0, proc.stderr.read().decode()
    names = [n for n, _ in seen]
    last_heartbeat = max(i for i, n in enumerate(names) if n == heartbeat)
    assert seen[last_heartbeat][1]["NMT_STATE"] == 4  # STOPPED is its last word
    # Nothing else drives a motor here (no plant): this zero torque is the stop's.
    assert any(n == command and all(s[k] == v for k, v in stop_frame.items()) for n, s in seen), (
        names
    )
