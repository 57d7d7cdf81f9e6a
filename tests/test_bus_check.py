"""Two scooters never share a bus silently: a launch's own fallback buses, and the listen
before a launch on a bus someone named (issue 12 §4)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

import can_db
from escooter.bus_check import check_bus_is_free, foreign_traffic
from escooter.launch import LaunchConfig, _resolve_buses
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import parse_spec
from firmware.runtime.loopback import free_ports

ROOT = Path(__file__).resolve().parents[1]


def frame(db_name: str, message: str) -> can.Message:
    db = can_db.load_vehicle() if db_name == VEHICLE else can_db.load_io()
    m = db.get_message_by_name(message)
    return can.Message(arbitration_id=m.frame_id, data=bytes(m.length), is_extended_id=False)


def test_only_frames_of_the_boards_to_start_or_of_a_plant_clash() -> None:
    channel = f"bus-check-{time.monotonic_ns()}"
    with (
        can.Bus(interface="virtual", channel=channel) as other,
        can.Bus(interface="virtual", channel=channel) as listener,
        can.Bus(interface="virtual", channel=channel + "io") as other_io,
        can.Bus(interface="virtual", channel=channel + "io") as listener_io,
    ):
        other.send(frame(VEHICLE, "HEARTBEAT_HMI"))  # a real HMI in the loop: welcome
        other.send(frame(VEHICLE, "TORQUE_CMD"))  # another master: a clash
        other.send(frame(VEHICLE, "HEARTBEAT_MASTER"))
        other_io.send(frame(IO, "PLANT_TICK"))  # another plant: a clash
        heard = foreign_traffic({VEHICLE: listener, IO: listener_io}, ["MASTER"], 0.2)
    assert heard == {"TORQUE_CMD": 1, "HEARTBEAT_MASTER": 1, "PLANT_TICK": 1}


def test_a_launch_on_the_fallback_gets_ports_of_its_own_unless_they_are_named() -> None:
    first, private = _resolve_buses(
        LaunchConfig(Path("."), vehicle="loopback", io="loopback:239.74.67.2")
    )
    second, _ = _resolve_buses(LaunchConfig(Path("."), vehicle="loopback", io="loopback"))
    assert private == {VEHICLE, IO}
    assert first[VEHICLE].options["port"] != second[VEHICLE].options["port"]
    assert first[IO].channel == "239.74.67.2"
    named, private = _resolve_buses(
        LaunchConfig(Path("."), vehicle="loopback:239.74.67.1,port=45000", io="loopback")
    )
    assert named[VEHICLE].options["port"] == 45000 and private == {IO}


def test_a_quiet_named_bus_is_free() -> None:
    vehicle_port, io_port = free_ports(2)
    specs = {
        VEHICLE: parse_spec(f"loopback:239.74.67.1,port={vehicle_port}"),
        IO: parse_spec(f"loopback:239.74.67.2,port={io_port}"),
    }
    assert check_bus_is_free(specs, ["MASTER", "WHEEL_L", "WHEEL_R", "HMI"], 0.1) is None


@pytest.mark.slow
def test_a_second_run_on_a_named_bus_in_use_is_refused_in_one_line(tmp_path: Path) -> None:
    vehicle_port, io_port = free_ports(2)
    buses = ["--vehicle", f"loopback:239.74.67.1,port={vehicle_port}",
             "--io", f"loopback:239.74.67.2,port={io_port}"]  # fmt: skip
    first = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", "60", "--log-dir", str(tmp_path / "first"), *buses],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        log, end = tmp_path / "first" / "vehicle.log", time.monotonic() + 90
        while not (log.exists() and " 110#" in log.read_text()):  # its master commands
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < end, "the first run did not start"
            time.sleep(0.2)
        second = subprocess.run(
            [sys.executable, "-m", "escooter", "run", "--duration", "1",
             "--log-dir", str(tmp_path / "second"), *buses],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert first.poll() is None  # the first ride went on, undisturbed
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert second.returncode == 1, second.stderr
    errors = [line for line in second.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "another scooter is already on" in errors[0], second.stderr
    assert "heard " in errors[0] and " ×" in errors[0]  # what was heard, counted
    assert not (tmp_path / "second" / "plant.json").exists()  # nothing was started
