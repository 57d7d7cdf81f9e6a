"""The bridge between two buses (escooter/bridge.py, `escooter bridge`).

Buses are python-can `virtual` channels with names of their own, or loopback buses on
random free ports, so nothing leaves this host and parallel runs do not hear each other.
"""

from __future__ import annotations

import copy
import json
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus
from conftest import unique_channel

import can_db
from can_db.codec import Codec
from escooter import cli
from escooter.bridge import (
    Bridge,
    BridgeConfig,
    BridgeError,
    BridgeSide,
    BridgeStats,
    BridgeTiming,
    open_bridge,
    run_bridge,
)
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

ROOT = Path(__file__).resolve().parents[1]
GROUP_A = "239.74.67.250"
GROUP_B = "239.74.67.251"
HEARTBEAT = 0x701
channel = partial(unique_channel, "bridge")


def frame(arbitration_id: int, data: bytes | list[int], **kwargs: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kwargs)


def drain(bus: can.BusABC, quiet_s: float = 0.2, limit: int = 1000) -> list[can.Message]:
    """Every frame until the bus has been quiet for `quiet_s`, at most `limit` of them (a
    bridge that loops never lets it be quiet)."""
    frames = []
    while len(frames) < limit and (msg := bus.recv(quiet_s)) is not None:
        frames.append(msg)
    return frames


class UnmarkedEchoBus(VirtualBus):
    """Hands every sent frame back to its sender as if another node had sent it (is_rx
    True), as python-can's udp_multicast does: only the bridge's echo list can catch it."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        echo = copy.deepcopy(msg)
        echo.is_rx = True
        echo.channel = self.channel_id
        self.queue.put(echo)
        # An adapter may confirm the frame only once it is on the wire: the echo can be
        # read before send() returns.
        time.sleep(0.005)


class FailingSendBus(VirtualBus):
    """Refuses to send frames whose first byte is 0xFF (a full queue, a bus-off)."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if bytes(msg.data[:1]) == b"\xff":
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


class RecordingBus(VirtualBus):
    def __init__(self, **kwargs: object) -> None:
        super().__init__(**kwargs)
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)
        super().send(msg, timeout)


class BrokenRecvBus(VirtualBus):
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("adapter unplugged")


class Setup:
    """A started bridge between buses on channels A and B, and one node on each."""

    def __init__(
        self,
        bus_a: can.BusABC,
        bus_b: can.BusABC,
        marks_a: bool,
        marks_b: bool,
        timing: BridgeTiming | None = None,
    ) -> None:
        self.node_a = can.Bus(interface="virtual", channel=bus_a.channel_id)
        self.node_b = can.Bus(interface="virtual", channel=bus_b.channel_id)
        self.bridge = Bridge(
            BridgeSide("A", bus_a, marks_a), BridgeSide("B", bus_b, marks_b), timing
        )
        self.bridge.start()

    def stop(self) -> BridgeStats:
        self.bridge.request_stop()
        stats = self.bridge.join()
        self.bridge.close()
        self.node_a.shutdown()
        self.node_b.shutdown()
        return stats


@pytest.fixture
def setups() -> Iterator[list[Setup]]:
    made: list[Setup] = []
    yield made
    for setup in made:
        if not setup.bridge.stop_event.is_set():
            setup.stop()


def virtual_setup(
    setups: list[Setup],
    kind_a: type[VirtualBus] = VirtualBus,
    kind_b: type[VirtualBus] = VirtualBus,
    marks_a: bool = True,
    marks_b: bool = True,
    timing: BridgeTiming | None = None,
    **bus_kwargs: object,
) -> Setup:
    setup = Setup(
        kind_a(channel=channel(), **bus_kwargs),
        kind_b(channel=channel(), **bus_kwargs),
        marks_a,
        marks_b,
        timing,
    )
    setups.append(setup)
    return setup


def payloads(frames: list[can.Message]) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in frames]


# --- forwarding -----------------------------------------------------------------------------


def test_frames_cross_both_ways_exactly_once(setups: list[Setup]) -> None:
    s = virtual_setup(setups)
    for i in range(20):
        s.node_a.send(frame(0x110, [i, 1]))
        s.node_b.send(frame(0x120, [i, 2]))
    at_b, at_a = drain(s.node_b), drain(s.node_a)
    assert payloads(at_b) == [(0x110, bytes([i, 1])) for i in range(20)]
    assert payloads(at_a) == [(0x120, bytes([i, 2])) for i in range(20)]
    stats = s.stop()
    assert (stats.a.forwarded, stats.b.forwarded) == (20, 20)
    assert stats.a.echoes == stats.b.echoes == 0


def test_forwarded_frames_do_not_carry_the_source_channel(setups: list[Setup]) -> None:
    """SocketCAN bound to all links (channel '') sends a frame to the link its channel
    names: a frame from another bus must arrive without one."""
    s = virtual_setup(setups, kind_b=RecordingBus)
    s.node_a.send(frame(0x110, [1]))
    assert len(drain(s.node_b)) == 1
    (sent,) = s.bridge.b.bus.sent
    assert sent.channel is None and sent.is_rx


def test_remote_frames_are_forwarded(setups: list[Setup]) -> None:
    s = virtual_setup(setups)
    s.node_a.send(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4))
    (got,) = drain(s.node_b)
    assert got.is_remote_frame and got.dlc == 4 and got.arbitration_id == 0x123


def test_error_frames_are_counted_not_forwarded(setups: list[Setup]) -> None:
    s = virtual_setup(setups)
    s.node_a.send(can.Message(is_error_frame=True, arbitration_id=0x4, data=[0, 4]))
    s.node_a.send(frame(0x110, [7]))
    assert payloads(drain(s.node_b)) == [(0x110, b"\x07")]
    stats = s.stop()
    assert (stats.a.received, stats.a.error_frames, stats.a.forwarded) == (2, 1, 1)


# --- echoes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("marked", [True, False], ids=["marked-echo", "unmarked-echo"])
def test_an_echo_on_both_sides_does_not_loop(setups: list[Setup], marked: bool) -> None:
    """Both ends hand the bridge its own frames back: a naive bridge (python-can's
    can.bridge) turns one frame into thousands per second here."""
    if marked:
        s = virtual_setup(setups, receive_own_messages=True)
    else:
        s = virtual_setup(setups, UnmarkedEchoBus, UnmarkedEchoBus, False, False)
    s.node_a.send(frame(HEARTBEAT, [5]))
    s.node_b.send(frame(0x120, [1, 2]))
    assert payloads(drain(s.node_b)) == [(HEARTBEAT, b"\x05")]
    assert payloads(drain(s.node_a)) == [(0x120, b"\x01\x02")]
    stats = s.stop()
    # The echoes did come back, and were dropped.
    assert (stats.a.echoes, stats.b.echoes) == (1, 1)
    assert (stats.a.forwarded, stats.b.forwarded) == (1, 1)


def test_a_genuine_duplicate_from_the_other_side_is_forwarded(setups: list[Setup]) -> None:
    """A heartbeat with the same ID and data from nodes on both sides, on buses whose
    echoes look like any node's frame: each side still gets every one of the other's."""
    s = virtual_setup(setups, UnmarkedEchoBus, UnmarkedEchoBus, False, False)
    for _ in range(5):
        s.node_a.send(frame(HEARTBEAT, [5]))
        s.node_b.send(frame(HEARTBEAT, [5]))
        time.sleep(0.01)
    assert payloads(drain(s.node_b)) == [(HEARTBEAT, b"\x05")] * 5
    assert payloads(drain(s.node_a)) == [(HEARTBEAT, b"\x05")] * 5
    stats = s.stop()
    assert (stats.a.echoes, stats.b.echoes) == (5, 5)


def test_a_side_that_marks_its_echo_stops_keeping_the_echo_list(setups: list[Setup]) -> None:
    """Declared unmarked, B shows with its first echo that it marks its own frames: a
    node's identical frame right after is then not mistaken for that echo."""
    s = Setup(
        VirtualBus(channel=channel()),
        VirtualBus(channel=channel(), receive_own_messages=True),
        True,
        False,
    )
    setups.append(s)
    s.node_a.send(frame(HEARTBEAT, [5]))
    assert payloads(drain(s.node_b)) == [(HEARTBEAT, b"\x05")]
    s.node_b.send(frame(HEARTBEAT, [5]))  # well within the 0.5 s echo window
    assert payloads(drain(s.node_a)) == [(HEARTBEAT, b"\x05")]
    assert s.stop().b.echoes == 1


def test_an_echo_that_never_comes_expires(setups: list[Setup]) -> None:
    """B is kept on the echo list but never echoes: within the window a node's identical
    frame is taken for the echo (the documented cost); after it, it is forwarded."""
    s = virtual_setup(setups, marks_b=False, timing=BridgeTiming(echo_window_s=0.25))
    s.node_a.send(frame(HEARTBEAT, [5]))
    drain(s.node_b, 0.02)
    s.node_b.send(frame(HEARTBEAT, [5]))
    assert drain(s.node_a, 0.1) == []
    s.node_a.send(frame(HEARTBEAT, [5]))
    time.sleep(0.35)
    s.node_b.send(frame(HEARTBEAT, [5]))
    assert payloads(drain(s.node_a)) == [(HEARTBEAT, b"\x05")]
    stats = s.stop()
    assert (stats.b.echoes, stats.b.echoes_missed, stats.b.forwarded) == (1, 1, 1)


def test_a_failed_send_is_counted_and_expects_no_echo(setups: list[Setup]) -> None:
    s = virtual_setup(setups, kind_b=FailingSendBus, marks_b=False)
    s.node_a.send(frame(0x110, [0xFF]))
    s.node_a.send(frame(0x110, [1]))
    assert payloads(drain(s.node_b)) == [(0x110, b"\x01")]
    s.node_b.send(frame(0x110, [0xFF]))  # identical to the frame that was never sent
    assert payloads(drain(s.node_a)) == [(0x110, b"\xff")]
    stats = s.stop()
    assert (stats.a.send_errors, stats.a.forwarded, stats.b.echoes) == (1, 1, 0)


def loopback_spec(group: str, port: int, **options: object) -> str:
    return f"loopback:{group},port={port}" + "".join(f",{k}={v}" for k, v in options.items())


@pytest.mark.parametrize("own", [False, True], ids=["drops-own", "receive-own"])
def test_loopback_pair_does_not_loop(own: bool) -> None:
    """The loopback bus drops the multicast echo of its own sends itself (by sender id);
    with receive_own_messages it hands them back marked, and the bridge drops them."""
    ports = free_ports(2)
    config = BridgeConfig(
        loopback_spec(GROUP_A, ports[0], receive_own_messages=own),
        loopback_spec(GROUP_B, ports[1], receive_own_messages=own),
    )
    bridge = open_bridge(config)
    node_a = LoopbackMulticastBus(GROUP_A, port=ports[0])
    node_b = LoopbackMulticastBus(GROUP_B, port=ports[1])
    try:
        bridge.start()
        node_a.send(frame(HEARTBEAT, [5]))
        assert payloads(drain(node_b)) == [(HEARTBEAT, b"\x05")]
        node_b.send(frame(HEARTBEAT, [5]))
        assert payloads(drain(node_a)) == [(HEARTBEAT, b"\x05")]
        bridge.request_stop()
        stats = bridge.join()
    finally:
        bridge.close()
        node_a.shutdown()
        node_b.shutdown()
    assert (stats.a.forwarded, stats.b.forwarded) == (1, 1)
    # Without receive_own_messages the bus itself drops the echo: the bridge never sees it.
    assert (stats.a.received, stats.b.received) == ((2, 2) if own else (1, 1))
    assert (stats.a.echoes, stats.b.echoes) == ((1, 1) if own else (0, 0))


# --- opening, failing, stopping -------------------------------------------------------------


def test_a_bridge_onto_the_same_bus_is_refused() -> None:
    port = free_ports()[0]
    with pytest.raises(BridgeError, match="same bus"):
        open_bridge(BridgeConfig(loopback_spec(GROUP_A, port), loopback_spec(GROUP_A, port)))
    name = channel()
    with pytest.raises(BridgeError, match="same bus"):
        open_bridge(BridgeConfig(f"virtual:{name}", f"virtual:{name}"))


def test_a_bus_that_fails_to_receive_stops_the_bridge() -> None:
    bridge = Bridge(
        BridgeSide("virtual:ok", VirtualBus(channel=channel()), True),
        BridgeSide("slcan:/dev/ttyACM0", BrokenRecvBus(channel=channel()), True),
    )
    bridge.start()
    assert bridge.stop_event.wait(2.0)
    with pytest.raises(BridgeError, match=r"slcan:/dev/ttyACM0 failed to receive: adapter"):
        bridge.join()
    bridge.close()


def test_run_bridge_stops_after_its_duration_and_closes_the_buses() -> None:
    opened: list[Bridge] = []
    start = time.monotonic()
    stats = run_bridge(
        BridgeConfig(f"virtual:{channel()}", f"virtual:{channel()}"), 0.2, opened.append
    )
    took = time.monotonic() - start
    assert stats.elapsed_s >= 0.2 and took < 0.7  # the duration, the poll period, slack
    (bridge,) = opened
    assert not [t for t in threading.enumerate() if t.name.startswith("bridge ")]
    with pytest.raises(can.CanOperationError):  # shut down
        bridge.a.bus.send(frame(1, [1]))


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, list[str]]:
    status = cli.main(["bridge", *args])
    out, err = capsys.readouterr()
    return status, out, err.strip().splitlines()


def test_cli_bad_spec_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_cli(["socketcan:can0@fast", f"virtual:{channel()}"], capsys)
    assert status == 2 and out == ""
    assert len(err) == 1 and err[0].startswith("escooter: error: bridge: bad bus SPEC")


def test_cli_unopenable_bus_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_cli(["socketcan:nosuchcan9@1000000", f"virtual:{channel()}"], capsys)
    assert status == 1 and out == ""
    assert len(err) == 1 and "cannot open vehicle bus socketcan:nosuchcan9@1000000" in err[0]


def test_cli_duration_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    a, b = f"virtual:{channel()}", f"virtual:{channel()}"
    status, out, err = run_cli([a, b, "--duration", "0.1", "--json"], capsys)
    assert status == 0 and err == [f"escooter bridge: forwarding {a} <-> {b}"]
    counters = json.loads(out)
    assert counters["a"]["spec"] == a and counters["b"]["forwarded"] == 0


# --- end to end: a bridge process between two loopback buses --------------------------------


def start_bridge_process(a: str, b: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "escooter", "bridge", a, b, "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    ready, _, _ = select.select([proc.stderr], [], [], 30)
    line = proc.stderr.readline() if ready else ""
    if not line.startswith("escooter bridge: forwarding"):
        proc.kill()
        pytest.fail(f"the bridge did not start: {line!r} {proc.communicate()}")
    return proc


def test_bridge_process_stops_on_sigterm() -> None:
    proc = start_bridge_process(
        *(loopback_spec(g, p) for g, p in zip((GROUP_A, GROUP_B), free_ports(2), strict=True))
    )
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert json.loads(out)["a"]["received"] == 0 and err == ""


def test_end_to_end_between_two_loopback_buses() -> None:
    """A master on bus A and a wheel on bus B, a bridge process between them: every frame
    arrives once, in order, and decodes with the DBC to what was sent."""
    n = 300
    ports = free_ports(2)
    proc = start_bridge_process(loopback_spec(GROUP_A, ports[0]), loopback_spec(GROUP_B, ports[1]))
    codec = Codec(can_db.load_vehicle())
    master = LoopbackMulticastBus(GROUP_A, port=ports[0])
    wheel = LoopbackMulticastBus(GROUP_B, port=ports[1])
    try:
        torque = [round(0.37 * i - 50.0, 2) for i in range(n)]
        speed = [round(0.01 * i, 2) for i in range(n)]
        heartbeat = codec.encode("HEARTBEAT_MASTER", {"NMT_STATE": 5})
        for i in range(n):
            cmd = {
                **codec.defaults("TORQUE_CMD"),
                "TORQUE_L": torque[i],
                "TORQUE_CMD_COUNTER": i % 16,
            }
            master.send(codec.encode("TORQUE_CMD", cmd))
            status = {
                **codec.defaults("WHEEL_STATUS_L"),
                "WHEEL_SPEED": speed[i],
                "WHEEL_STATUS_COUNTER": i % 16,
            }
            wheel.send(codec.encode("WHEEL_STATUS_L", status))
            if i % 60 == 0:
                master.send(heartbeat)  # identical every time, like a real heartbeat
            time.sleep(0.0005)  # about 4000 frames/s on the bridge, half a 1 Mbit/s bus
        at_wheel, at_master = drain(wheel, 0.5), drain(master, 0.1)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        master.shutdown()
        wheel.shutdown()
    assert proc.returncode == 0 and err == "", err

    decoded = [codec.decode_checked(m) for m in at_wheel]
    names = [d[0] for d in decoded]
    assert names.count("HEARTBEAT_MASTER") == 5 and names.count("TORQUE_CMD") == n
    commands = [
        (d[1]["TORQUE_L"], d[1]["TORQUE_CMD_COUNTER"], d[2])
        for d in decoded
        if d[0] == "TORQUE_CMD"
    ]
    assert commands == [(pytest.approx(torque[i]), i % 16, None) for i in range(n)]
    decoded = [codec.decode_checked(m) for m in at_master]
    assert [(d[0], d[1]["WHEEL_SPEED"], d[2]) for d in decoded] == [
        ("WHEEL_STATUS_L", pytest.approx(speed[i]), None) for i in range(n)
    ]
    counters = json.loads(out)
    assert (counters["a"]["forwarded"], counters["b"]["forwarded"]) == (n + 5, n)
    assert counters["a"]["echoes"] == counters["b"]["echoes"] == 0
    assert counters["a"]["send_errors"] == counters["b"]["send_errors"] == 0
