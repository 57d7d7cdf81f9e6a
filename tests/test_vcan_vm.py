"""Proof on a real kernel (issue 4 §2): scripts/vcan_vm.sh boots Debian's kernel under QEMU
(TCG), brings up real SocketCAN vcan0/vcan1 there and runs the boards in lock-step on them
with candump recording both buses. Here, on the host, the capture is decoded with the DBC,
checked against the launcher's own recording, and the plant's trajectory is compared with
the same scenario run on the loopback fallback bus on the host: lock-step makes it exact.

Minutes long (the guest is ~18x slower than the host); needs root and the Debian packages
qemu-system-x86 busybox-static cpio can-utils (the kernel is fetched by the script).
"""

from __future__ import annotations

import csv
import json
import os
import random
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

import can_db
from can_db.codec import Codec

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "vcan_vm.sh"
DURATION_S = 1.0
CALIBRATION_S = 1.0
RATE_HZ = 200
VEHICLE_CODEC = Codec(can_db.load_vehicle())
TICKS = round((DURATION_S + CALIBRATION_S) * RATE_HZ)
PLANT_COLUMNS = ("x", "v", "theta", "theta_dot", "delta", "delta_dot", "C_L", "C_R")
LINE = re.compile(r"\((\d+\.\d+)\) (\w+) ([0-9A-Fa-f]+)#([0-9A-Fa-f]*)$")

pytestmark = [pytest.mark.vm, pytest.mark.timeout(1500)]


def _frames(path: Path) -> list[tuple[int, bytes]]:
    """(id, data) of every frame of a candump -L file, timestamps and channel dropped."""
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line.strip())
        assert m, f"{path.name}: not a candump -L line: {line!r}"
        out.append((int(m[3], 16), bytes.fromhex(m[4])))
    return out


def _authentic(fid: int, data: bytes) -> bytes:
    """The frame without its MAC field, where it has one: the MAC covers a freshness value
    from the sender's clock, so two runs (and a resend more than a few ms later) differ
    there and only there (docs/security.md)."""
    name = VEHICLE_CODEC.name_of(can.Message(arbitration_id=fid, is_extended_id=False))
    layout = VEHICLE_CODEC.secured(name) if name is not None else None
    return data if layout is None or len(data) != layout.length else layout.authentic(data)


def _distinct(frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
    """The frames without the lock-step resends' echoes, each as its authentic part: a frame
    equal to the previous one with its id (a board answering a re-sent tick repeats its
    frame, counter included; its MAC may be new)."""
    last: dict[int, bytes] = {}
    out = []
    for fid, data in frames:
        data = _authentic(fid, data)
        if last.get(fid) != data:
            out.append((fid, data))
        last[fid] = data
    return out


def _plant_columns(path: Path) -> list[list[str]]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert rows, f"{path} is empty"
    keys = [k for k in rows[0] if k.split("[")[0] in PLANT_COLUMNS]
    assert sorted(k.split("[")[0] for k in keys) == sorted(PLANT_COLUMNS), keys
    return [[row[k] for k in keys] for row in rows]


@pytest.fixture(scope="module")
def vm_run() -> Path:
    if shutil.which("qemu-system-x86_64") is None:
        pytest.skip("qemu-system-x86_64 missing (apt-get install -y qemu-system-x86)")
    out = REPO / "out" / "vm"
    proc = subprocess.run(
        [str(SCRIPT), "--out", str(out), "--duration", str(DURATION_S), "--scenario", "push"],
        capture_output=True,
        text=True,
        timeout=1400,
    )
    sys.stderr.write(proc.stderr)
    assert proc.returncode == 0, (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return out


@pytest.fixture(scope="module")
def host_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("host_loopback")
    port = random.randrange(40000, 60000, 2)
    proc = subprocess.run(
        [
            str(REPO / ".venv" / "bin" / "escooter"),
            "run",
            "--mode",
            "lockstep",
            "--scenario",
            "push",
            "--duration",
            str(DURATION_S),
            "--vehicle",
            f"loopback:239.74.67.1,port={port}",
            "--io",
            f"loopback:239.74.67.2,port={port + 1}",
            "--log-dir",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )
    assert proc.returncode == 0, proc.stderr
    (out / "run.json").write_text(proc.stdout)
    return out


def test_candump_decodes_with_one_frame_per_tick(vm_run: Path) -> None:
    db = cantools.database.load_file(str(REPO / "can_db" / "escooter.dbc"))
    frames = _frames(vm_run / "candump_vcan0.log")
    assert frames, "candump saw nothing on vcan0"
    senders: dict[str, set[str]] = {}
    for fid, data in frames:
        msg = db.get_message_by_frame_id(fid)
        db.decode_message(fid, data)  # raises on a frame the DBC cannot decode
        senders.setdefault(msg.name, set()).update(msg.senders)
    assert senders["TORQUE_CMD"] == {"MASTER"}
    assert senders["WHEEL_STATUS_L"] == {"WHEEL_L"}
    assert senders["WHEEL_STATUS_R"] == {"WHEEL_R"}

    # One frame per tick; a wheel stopped in order adds its last status, twice, saying so.
    def stopped(fid: int, data: bytes) -> bool:
        """A status saying DRIVE_MODE STOPPED (read from the bytes: `data` may be the
        authentic part only, without its MAC)."""
        message = db.get_message_by_frame_id(fid)
        if "DRIVE_MODE" not in [s.name for s in message.signals]:
            return False
        signal = message.get_signal_by_name("DRIVE_MODE")
        raw = int.from_bytes(data, "little") >> signal.start & ((1 << signal.length) - 1)
        return signal.choices is not None and str(signal.choices.get(raw)) == "STOPPED"

    def per_tick(of: list[tuple[int, bytes]]) -> Counter[str]:
        return Counter(
            db.get_message_by_frame_id(fid).name for fid, data in of if not stopped(fid, data)
        )

    distinct = per_tick(_distinct(frames))
    for name in ("TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_STATUS_R"):
        assert abs(distinct[name] - TICKS) <= 1, (name, distinct[name], TICKS)
    # lock-step resends (a tick not answered within RESEND_TIMEOUT_S is sent again) only
    # add echoes of frames already sent; without resends the raw counts are the distinct ones
    raw = per_tick(frames)
    resends = json.loads((vm_run / "run.json").read_text())["resends"]
    for name in ("TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_STATUS_R"):
        assert raw[name] >= distinct[name]
        if resends == 0:
            assert raw[name] == distinct[name], name


def _by_id(frames: list[tuple[int, bytes]]) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {}
    for fid, data in frames:
        out.setdefault(fid, []).append(data)
    return out


def test_candump_matches_the_launchers_recording(vm_run: Path) -> None:
    """Same frames, and per id the same sequence. Not always the same interleaving: on a
    2-CPU guest two sockets may see two frames that different nodes sent at the same instant
    in opposite orders (each CPU's softirq delivers its own frame to every socket), so a few
    adjacent frames of different ids can swap between candump and the launcher's recorder."""
    for candump, recorder in (
        ("candump_vcan0.log", "vehicle.log"),
        ("candump_vcan1.log", "io.log"),
    ):
        a, b = _frames(vm_run / candump), _frames(vm_run / recorder)
        assert len(a) == len(b), (candump, len(a), recorder, len(b))
        assert _by_id(a) == _by_id(b), (candump, recorder)
        swapped = sum(1 for p, q in zip(a, b, strict=True) if p != q)
        assert swapped <= len(a) // 100, (candump, recorder, swapped)


def test_same_result_as_the_loopback_bus_on_the_host(vm_run: Path, host_run: Path) -> None:
    guest = json.loads((vm_run / "run.json").read_text())
    host = json.loads((host_run / "run.json").read_text())
    assert guest["plant_finished"] is True
    assert guest["lost_frames"] == 0 and guest["bad_frames"] == 0
    assert _plant_columns(vm_run / "trajectory.csv") == _plant_columns(host_run / "trajectory.csv")
    # every metric of the scenario and of the bus's health is the same; only the timing, the
    # host's steal time and the resends (and the frame counts they inflate) may differ
    timing = {
        "frames",
        "repeated_frames",
        "resends",
        "latency_ms",
        "bus_load_percent",
        "realtime_factor",
        "nodes",
        "logs",
        "host_steal_ms",  # what each machine's hypervisor took (escooter/host_steal.py)
        "host_stalls",
        "cpu_ms_per_tick",  # each machine's CPU (escooter/process_cpu.py)
    }
    differ = {k for k in host if k not in timing and guest.get(k) != host[k]}
    assert not differ, {k: (guest.get(k), host[k]) for k in differ}
    # the vehicle bus carries the same frames, once the resends' echoes are dropped
    for fid in (0x110, 0x120, 0x121):
        g = [d for i, d in _distinct(_frames(vm_run / "candump_vcan0.log")) if i == fid]
        h = [d for i, d in _distinct(_frames(host_run / "vehicle.log")) if i == fid]
        assert g == h, hex(fid)
    sys.stderr.write(
        f"vm: realtime_factor={guest['realtime_factor']} latency_ms={guest['latency_ms']} "
        f"resends={guest['resends']} timing={(vm_run / 'timing.json').read_text().strip()}\n"
    )
