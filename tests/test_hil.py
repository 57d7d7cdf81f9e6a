"""Hardware in the loop: the right wheel driver behind an emulated SLCAN adapter.

The wheel runs as `escooter node wheel --vehicle slcan:<pty>` and talks to the vehicle bus
through python-can's own ``slcan`` interface and an `SlcanPty` in this process, whose
backend is the loopback fallback's vehicle bus; the plant, the master, the left wheel and
the HMI run under `escooter run` on the fallback. Every bus is on its own random ports,
pinned to this host. The realtime runs are compared by statistics, not floats.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

import can_db
from can_db.codec import Codec
from escooter.exit_codes import EXIT_FELL, EXIT_SAFETY_STOP
from escooter.host_steal import stalls_past_watchdog
from escooter.recorder import read_log
from escooter.slcan_pty import SlcanPty
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        importlib.util.find_spec("serial") is None,
        reason="python-can's slcan interface needs pyserial (python-can[serial])",
    ),
]
DURATION_S = 5.0  # of the ride: the hold, the start and the climb to 2 m/s
HOLD_TICKS = 200  # the plant's 1 s of holding still before scenario time 0, at 200 Hz
VEH = Codec(can_db.load_vehicle())
IOC = Codec(can_db.load_io())
FAULT, MODE_FAULT_STOP = 3, 2  # MASTER_STATUS.STATE, TORQUE_CMD.MODE


@dataclass
class Buses:
    vehicle_group: str
    vehicle_port: int
    io_group: str
    io_port: int

    @property
    def vehicle(self) -> str:
        return f"loopback:{self.vehicle_group},port={self.vehicle_port}"

    @property
    def io(self) -> str:
        return f"loopback:{self.io_group},port={self.io_port}"


@pytest.fixture
def buses() -> Buses:
    vehicle_port, io_port = free_ports(2)
    return Buses("239.74.67.41", vehicle_port, "239.74.67.42", io_port)


@dataclass
class Adapter:
    """The emulated SLCAN adapter on the vehicle bus, reached through a stable link."""

    pty: SlcanPty
    link: Path

    @property
    def spec(self) -> str:
        return f"slcan:{self.link}@1000000,sleep_after_open=0"


@pytest.fixture
def adapter(buses: Buses, tmp_path: Path) -> Iterator[Adapter]:
    backend = LoopbackMulticastBus(buses.vehicle_group, port=buses.vehicle_port)
    holder = Adapter(SlcanPty(backend, link=tmp_path / "ttyCAN0"), tmp_path / "ttyCAN0")
    try:
        yield holder
    finally:
        holder.pty.close()
        backend.shutdown()


def start_wheel(adapter: Adapter, buses: Buses, log_dir: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "escooter", "node", "wheel", "--side", "right",
         "--vehicle", adapter.spec, "--io", buses.io, "--mode", "realtime",
         "--scenario", "ride", "--duration", str(DURATION_S), "--log-dir", str(log_dir)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def escooter_run(buses: Buses, log_dir: Path, nodes: str | None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(DURATION_S), "--vehicle", buses.vehicle, "--io", buses.io,
         "--log-dir", str(log_dir), "--json", *(["--nodes", nodes] if nodes else [])],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def wait_for_frame(bus: can.BusABC, codec: Codec, name: str, timeout: float = 60.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = bus.recv(0.1)
        decoded = msg is not None and codec.decode(msg)
        if decoded and decoded[0] == name:
            return decoded[1]
    raise AssertionError(f"no {name} within {timeout} s")


def wait_for_boot(buses: Buses, wheel: subprocess.Popen[str]) -> None:
    with LoopbackMulticastBus(buses.vehicle_group, port=buses.vehicle_port) as sniffer:
        try:
            wait_for_frame(sniffer, VEH, "HEARTBEAT_WHEEL_R")
        except AssertionError:
            wheel.kill()
            raise AssertionError(f"the wheel never booted: {wheel.communicate()[1]}") from None


def finish(run: subprocess.Popen[str], *codes: int) -> dict:
    """The run's metrics, once it exited with one of `codes` (0 when none is given). A run
    that ended otherwise while the host stopped a CPU of this VM past the wheels' command
    timeout (its metrics' host_stalls, escooter/host_steal.py) is skipped: the wheels went
    safe then, as they must, whatever the adapter did (docs/performance.md#host-stalls)."""
    out, err = run.communicate(timeout=120)
    if run.returncode not in (codes or (0,)):
        try:
            stalls = stalls_past_watchdog(json.loads(out))
        except json.JSONDecodeError:
            stalls = []
        if stalls:
            pytest.skip(
                f"the host stopped a CPU of this machine for {max(s[2] for s in stalls):.0f} ms "
                f"during the ride ({len(stalls)} stall(s) past the wheels' command timeout): "
                f"exit {run.returncode}; run it again on a quieter machine"
            )
    assert run.returncode in (codes or (0,)), err
    return json.loads(out)


def stop(wheel: subprocess.Popen[str]) -> tuple[int, str]:
    if wheel.poll() is None:
        wheel.send_signal(signal.SIGTERM)
    try:
        _, err = wheel.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        wheel.kill()
        _, err = wheel.communicate()
    return wheel.returncode, err


# The comparison assumes a machine that holds real time: the reference's tick latency p50
# was 1.0-1.35 ms on the machines this test was set on. Above this, the comparison measures
# the CPU, not the adapter path: on a machine at a p50 of 2.2 ms the wheel behind the
# adapter ran at a p50 of 4.1 ms and missed 151 of 1000 drives (2026-12-24), and the master,
# which times the statuses out at 3 periods (issue 12 §3), let the rider fall now and then.
SLOW_MACHINE_P50_MS = 1.8


def test_a_ride_with_a_wheel_behind_the_slcan_adapter_matches_the_fallback(
    buses: Buses, adapter: Adapter, tmp_path: Path
) -> None:
    """Tolerances (two real-time runs of the same 5 s differ by a few ms of scheduling): both
    balance; max tilt within 0.2°, speed rms error within 0.02 m/s; the right wheel's status
    frames and the master's commands within 5 % of the fallback's counts; drive misses
    under 5 % of the ticks (one stall of this shared machine, 50 ms, is 2 %: 10 ticks, two
    drives each); at most 3 of the wheel's commands lost."""
    reference_dir, hil_dir = tmp_path / "fallback", tmp_path / "hil"
    ports = free_ports(2)
    reference = finish(
        escooter_run(Buses("239.74.67.43", ports[0], "239.74.67.44", ports[1]), reference_dir, None)
    )
    speed = reference["latency_ms"]["p50"]
    if speed is None or speed > SLOW_MACHINE_P50_MS:
        pytest.skip(
            f"this machine runs the all-fallback chain at a tick latency p50 of {speed} ms "
            f"(above {SLOW_MACHINE_P50_MS} ms; 1.0-1.35 ms where this test was set): python-can's "
            "slcan reads one byte per read(), and that cannot keep real time on a CPU this slow"
        )
    wheel = start_wheel(adapter, buses, hil_dir)
    try:
        wait_for_boot(buses, wheel)
        hil = finish(escooter_run(buses, hil_dir, "master,wheel_left,hmi"))
    finally:
        code, err = stop(wheel)
    assert code == 0, err

    summary = {
        name: {k: m[k] for k in ("fell", "max_tilt_deg", "drive_misses", "latency_ms")}
        for name, m in (("fallback", reference), ("hil", hil))
    }
    for m in (reference, hil):
        assert m["plant_finished"] and not m["fell"], summary
    assert hil["max_tilt_deg"] == pytest.approx(reference["max_tilt_deg"], abs=0.2)
    assert hil["speed_rms_error_mps"] == pytest.approx(reference["speed_rms_error_mps"], abs=0.02)
    for name in ("WHEEL_STATUS_R", "WHEEL_POS_R", "TORQUE_CMD", "WHEEL_STATUS_L"):
        assert hil["frames"][name] == pytest.approx(reference["frames"][name], rel=0.05), name
    ticks = DURATION_S * 200
    assert hil["drive_misses"] < 0.05 * ticks and reference["drive_misses"] < 0.05 * ticks

    stats = json.loads((hil_dir / "wheel_right.json").read_text())["stats"]
    # A real adapter does not echo: the host's frames never came back through the pty.
    assert stats["ignored_own"] == 0
    vehicle_tx = sum(n for name, n in stats["frames_tx"].items() if "MOTOR_DRIVE" not in name)
    end = time.monotonic() + 2.0  # the adapter forwards the last lines after the host left
    while adapter.pty.stats.to_backend < vehicle_tx and time.monotonic() < end:
        time.sleep(0.01)
    assert adapter.pty.stats.to_backend == vehicle_tx
    assert hil["frames"]["WHEEL_STATUS_R"] <= stats["frames_tx"]["WHEEL_STATUS_R"]
    assert sum(stats["lost"].values()) <= 3 and not stats["bad"]
    assert stats["frames_rx"]["TORQUE_CMD"] >= 0.95 * reference["frames"]["TORQUE_CMD"]
    assert adapter.pty.stats.dropped_overrun == 0


def test_unplugging_the_adapter_mid_ride_stops_the_wheel_and_faults_the_master(
    buses: Buses, adapter: Adapter, tmp_path: Path
) -> None:
    wheel = start_wheel(adapter, buses, tmp_path)
    run = None
    try:
        wait_for_boot(buses, wheel)
        run = escooter_run(buses, tmp_path, "master,wheel_left,hmi")
        with LoopbackMulticastBus(
            buses.io_group, port=buses.io_port, can_filters=[{"can_id": 0x010, "can_mask": 0x7FF}]
        ) as ticks:
            while wait_for_frame(ticks, IOC, "PLANT_TICK")["TICK"] < HOLD_TICKS + 300:
                pass  # 1.5 s into the ride: balancing, accelerating
        unplugged_at = time.time()  # the recorder's clock
        adapter.pty.unplug()
        assert wheel.wait(timeout=10) == 1
        gone_at = time.time()
        # Zero torque with a wheel gone: a self-balancing scooter drops its rider (exit 3),
        # unless the scenario ends first (the master's FAULT never cleared: exit 4).
        metrics = finish(run, EXIT_FELL, EXIT_SAFETY_STOP)
    finally:
        code, err = stop(wheel)
        if run is not None and run.poll() is None:
            run.kill()
            run.wait()
    assert code == 1
    lines = err.strip().splitlines()
    assert any("lost the vehicle bus (receive failed" in line for line in lines), err
    assert lines[-1].startswith(
        f"escooter node wheel: wheel_right stopped with zero torque: lost the vehicle bus "
        f"{adapter.spec} (receive failed"
    ), err
    assert "not back within 2.0 s" in lines[-1]
    # The grace, plus the reopen attempts and the stop, then the process is gone.
    assert 2.0 <= gone_at - unplugged_at < 4.0

    # The wheel drives zero at once: no torque after the unplug but zero.
    drives = [(t, s["DRIVE_TORQUE"]) for t, n, s in read_log(tmp_path / "io.log", IOC)
              if n == "MOTOR_DRIVE_R"]  # fmt: skip
    after = [(t, torque) for t, torque in drives if t > unplugged_at + 0.02]
    assert after and all(torque == 0.0 for _, torque in after)
    assert after[0][0] - unplugged_at < 0.1
    assert any(torque != 0.0 for t, torque in drives if t < unplugged_at)  # it was driving
    # The master misses the wheel's statuses (3 periods, issue 12 §3) and goes to FAULT with
    # zero torque, long before its heartbeat (300 ms) would have said so.
    vehicle = read_log(tmp_path / "vehicle.log", VEH)
    fault = next(
        t for t, n, s in vehicle
        if n == "MASTER_STATUS" and s["STATE"] == FAULT and s["FAULT_WHEEL_R"] == 1
    )  # fmt: skip
    assert 0.0 < fault - unplugged_at < 0.1
    commands = [s for t, n, s in vehicle if n == "TORQUE_CMD" and t > fault]
    # FAULT_STOP until the run's end stops the master (its last word is MODE OFF).
    assert commands and all(s["TORQUE_L"] == s["TORQUE_R"] == 0 for s in commands)
    assert {s["MODE"] for s in commands[:-1]} == {MODE_FAULT_STOP}
    stats = json.loads((tmp_path / "wheel_right.json").read_text())["stats"]
    assert stats["bus_losses"] == {"vehicle": 1} and stats["reopen_attempts"]["vehicle"] >= 10
    assert metrics["plant_finished"]


def test_a_replugged_adapter_is_found_again_and_the_wheel_recovers(
    buses: Buses, adapter: Adapter, tmp_path: Path
) -> None:
    """The wheel alone: unplugged, then plugged in again (a new pty behind the same link)
    within the grace, it comes back on the bus; SIGTERM then stops it with status 0."""
    wheel = start_wheel(adapter, buses, tmp_path)
    with (
        LoopbackMulticastBus(buses.vehicle_group, port=buses.vehicle_port) as vehicle,
        LoopbackMulticastBus(buses.io_group, port=buses.io_port) as io,
    ):
        try:
            wait_for_boot(buses, wheel)
            adapter.pty.unplug()
            assert wait_for_frame(io, IOC, "MOTOR_DRIVE_R", timeout=1.0)["DRIVE_TORQUE"] == 0.0
            time.sleep(0.5)
            while vehicle.recv(0) is not None:
                pass  # what was sent before the unplug
            adapter.pty = adapter.pty.replug()
            assert os.readlink(adapter.link) == adapter.pty.device
            emergency = wait_for_frame(vehicle, VEH, "EMCY_WHEEL_R", timeout=2.0)
            assert emergency["ERROR_CODE"] == 0x8140  # BUS_OFF_RECOVERED
            assert wait_for_frame(vehicle, VEH, "HEARTBEAT_WHEEL_R", timeout=1.0)["NMT_STATE"] == 5
            time.sleep(2.0)  # past the grace: it must not give up now
            assert wheel.poll() is None
        finally:
            code, err = stop(wheel)
    assert code == 0, err
    assert "the vehicle bus is back after" in err
    stats = json.loads((tmp_path / "wheel_right.json").read_text())["stats"]
    assert stats["bus_losses"] == {"vehicle": 1}
    assert stats["dropped_bus_lost"]["HEARTBEAT_WHEEL_R"] >= 4  # 0.5 s without a bus
    assert adapter.pty.stats.to_backend > 0  # the replugged adapter carried the wheel's frames
