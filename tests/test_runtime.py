"""The emulated dsPIC runtime (`firmware.runtime.node`) and the lock-step scheduler.

Tiny test boards only, so that these tests say what the runtime does whatever the real
boards do. Every bus is python-can's in-process ``virtual`` interface on a channel of its
own, or the loopback-pinned multicast bus on a random free port: nothing leaves the host.
Real-time behaviour is tested with a fake clock where the exact instant matters and with
the wall clock (with stated tolerances) only where the timing itself is the subject.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import random
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

import can_db
from can_db.codec import Codec
from firmware.boards.base import IO, VEHICLE, Board, Frame, NmtState, Received
from firmware.runtime.clock import Mode
from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports
from firmware.runtime.node import BACKGROUND_BATCH_S, Node
from firmware.runtime.scheduler import LockstepScheduler, SchedulerError, virtual_buses
from firmware.runtime.supervision import BUS_OFF_GRACE_S

VEH = Codec(can_db.load_vehicle())
IOC = Codec(can_db.load_io())

Call = tuple[str, str, float]  # (handler, subject, now)


def frame(bus: str, name: str, **values: float) -> Frame:
    """A complete frame: the DBC defaults overridden by `values` (counter left out)."""
    codec = VEH if bus == VEHICLE else IOC
    signals = {**codec.defaults(name), **values}
    counter = codec.counter_signal(name)
    if counter is not None and counter not in values:
        del signals[counter]  # the runtime fills it
    return Frame(bus, name, signals)


def torque_cmd(left: float = 0.0, right: float = 0.0, mode: int = 1) -> Frame:
    return frame(VEHICLE, "TORQUE_CMD", TORQUE_L=left, TORQUE_R=right, MODE=mode)


def tick(k: int, period_us: int = 5000) -> Frame:
    return frame(IO, "PLANT_TICK", TICK=k, TICK_PERIOD_US=period_us, PLANT_MODE=0)


Handler = Callable[[float], list[Frame]]


@dataclass
class Probe(Board):
    """Records every call; answers with what the test configures."""

    node: str = "WHEEL_L"
    task_periods: dict[str, float] = field(default_factory=dict)
    watch_timeouts: dict[str, float] = field(default_factory=dict)
    heartbeat_timeouts: dict[str, float] = field(default_factory=dict)
    start_frames: list[Frame] = field(default_factory=list)
    stop_frames: list[Frame] = field(default_factory=list)
    bus_lost_frames: list[Frame] = field(default_factory=list)
    task_handlers: dict[str, Handler] = field(default_factory=dict)
    frame_handler: Callable[[Received, float], list[Frame]] | None = None
    calls: list[Call] = field(default_factory=list)
    received: list[Received] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__init__()

    def tasks(self) -> Mapping[str, float]:
        return self.task_periods

    def watches(self) -> Mapping[str, float]:
        return self.watch_timeouts

    def heartbeats(self) -> Mapping[str, float]:
        return self.heartbeat_timeouts

    def start(self, now: float) -> list[Frame]:
        self.calls.append(("start", "", now))
        self.nmt = NmtState.OPERATIONAL
        return list(self.start_frames)

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        self.calls.append(("frame", rx.frame.name, now))
        self.received.append(rx)
        return self.frame_handler(rx, now) if self.frame_handler else []

    def on_task(self, task: str, now: float) -> list[Frame]:
        self.calls.append(("task", task, now))
        handler = self.task_handlers.get(task)
        return handler(now) if handler else []

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        self.calls.append(("timeout", watched, now))
        return []

    def on_node_lost(self, node: str, now: float) -> list[Frame]:
        self.calls.append(("lost", node, now))
        return []

    def on_node_back(self, node: str, now: float) -> list[Frame]:
        self.calls.append(("back", node, now))
        return []

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        self.calls.append(("bus_lost", bus, now))
        return list(self.bus_lost_frames)

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        self.calls.append(("bus_back", bus, now))
        return []

    def stop(self, now: float) -> list[Frame]:
        self.calls.append(("stop", "", now))
        super().stop(now)
        return list(self.stop_frames)

    def of(self, kind: str) -> list[Call]:
        return [c for c in self.calls if c[0] == kind]


class FakeClock:
    """A monotonic clock the test sets by hand."""

    def __init__(self) -> None:
        self.t = 1000.0  # arbitrary: the node's time is relative to start()

    def __call__(self) -> float:
        return self.t

    def at(self, seconds_since_start: float) -> None:
        self.t = 1000.0 + seconds_since_start


@pytest.fixture
def raw(channel: str) -> Iterator[VirtualBus]:
    """A bare bus on the test's vehicle channel, for injecting and sniffing frames."""
    bus = VirtualBus(channel=channel)
    yield bus
    bus.shutdown()


def inject(bus: can.BusABC, codec: Codec, name: str, **values: float) -> can.Message:
    msg = codec.encode(name, {**codec.defaults(name), **values})
    bus.send(msg)
    return msg


def sniff(bus: can.BusABC, codec: Codec) -> list[tuple[str, dict[str, float | int]]]:
    out = []
    while (msg := bus.recv(0)) is not None:
        decoded = codec.decode(msg)
        assert decoded is not None
        out.append(decoded)
    return out


def vehicle_node(board: Board, channel: str, clock: FakeClock | None = None, **kw) -> Node:
    buses = {VEHICLE: VirtualBus(channel=channel)}
    kw.setdefault("heartbeat_period_s", None)
    if clock is not None:
        kw["clock"] = clock
    return Node(board, buses, Mode.REALTIME, **kw)


# -- receive and send paths -------------------------------------------------------------


def test_round_trip_through_two_nodes(channel: str) -> None:
    sent = [torque_cmd(1.5, -2.25), torque_cmd(0.01, 100.0, mode=2), torque_cmd(-100.0, 0)]
    # A board may set the counter itself; the runtime then leaves it alone.
    sent.append(frame(VEHICLE, "TORQUE_CMD", TORQUE_CMD_COUNTER=3, TORQUE_L=7.0))
    master = vehicle_node(Probe(node="MASTER", start_frames=sent), channel)
    wheel_board = Probe(node="WHEEL_L")
    wheel = vehicle_node(wheel_board, channel)
    wheel.start()
    master.start()
    assert wheel.drain() == 4
    got = [rx.frame for rx in wheel_board.received]
    assert [f.bus for f in got] == [VEHICLE] * 4
    assert [f.signals["TORQUE_CMD_COUNTER"] for f in got] == [0, 1, 2, 3]
    for tx, rx in zip(sent, got, strict=True):
        for key, value in tx.signals.items():
            assert rx.signals[key] == pytest.approx(value, abs=0.005), key
    assert all(rx.fault is None and rx.lost == 0 for rx in wheel_board.received)
    assert master.stats.frames_tx["TORQUE_CMD"] == 4
    assert wheel.stats.frames_rx["TORQUE_CMD"] == 4
    assert not wheel.stats.bad and not wheel.stats.lost
    master.stop_node()
    wheel.stop_node()


def test_own_and_foreign_frames_are_ignored(channel: str, raw: VirtualBus) -> None:
    board = Probe(node="MASTER", start_frames=[torque_cmd(1.0)])
    # receive_own_messages=True stands for the multicast echo or a looped-back bus.
    bus = VirtualBus(channel=channel, receive_own_messages=True)
    node = Node(board, {VEHICLE: bus}, Mode.REALTIME, heartbeat_period_s=None)
    node.start()
    raw.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
    raw.send(can.Message(arbitration_id=0x110, data=bytes(6), is_extended_id=True))
    assert node.drain() == 3
    assert board.received == []
    assert node.stats.ignored_own == 1
    assert node.stats.ignored_foreign == 2
    node.stop_node()


def test_crc_and_length_faults_are_reported_and_counted(channel: str, raw: VirtualBus) -> None:
    board = Probe(node="WHEEL_L")
    node = vehicle_node(board, channel)
    node.start()
    good = VEH.encode("TORQUE_CMD", {**VEH.defaults("TORQUE_CMD"), "TORQUE_L": 3.0})
    corrupt = bytearray(good.data)
    corrupt[-1] ^= 0x5A  # the CRC byte
    raw.send(can.Message(arbitration_id=good.arbitration_id, data=corrupt, is_extended_id=False))
    raw.send(
        can.Message(arbitration_id=good.arbitration_id, data=good.data[:4], is_extended_id=False)
    )
    raw.send(good)
    assert node.drain() == 3
    faults = [(rx.fault, dict(rx.frame.signals)) for rx in board.received]
    assert faults[0] == ("crc", {})  # a bad frame brings no values to misuse
    assert faults[1] == ("length", {})
    assert faults[2][0] is None and faults[2][1]["TORQUE_L"] == pytest.approx(3.0)
    assert node.stats.bad["TORQUE_CMD"] == {"crc": 1, "length": 1}
    assert node.stats.bad_by_reason() == {"crc": 1, "length": 1}
    assert node.stats.frames_rx["TORQUE_CMD"] == 3
    node.stop_node()


def test_counter_gap_is_lost_and_repeat_is_a_fault(channel: str, raw: VirtualBus) -> None:
    board = Probe(node="WHEEL_L")
    node = vehicle_node(board, channel)
    node.start()
    for counter in (0, 1, 4, 4, 5):
        inject(raw, VEH, "TORQUE_CMD", TORQUE_CMD_COUNTER=counter)
    node.drain()
    assert [(rx.fault, rx.lost) for rx in board.received] == [
        (None, 0),
        (None, 0),
        (None, 2),
        ("repeated", 0),
        (None, 0),
    ]
    assert node.stats.lost["TORQUE_CMD"] == 2
    assert node.stats.bad["TORQUE_CMD"] == {"repeated": 1}
    # A repeat is intact, only stale: it keeps its values (lock-step re-sends rely on it).
    assert board.received[3].frame.signals["TORQUE_CMD_COUNTER"] == 4
    node.stop_node()


def test_one_bus_carrying_both_databases(channel: str, raw: VirtualBus) -> None:
    board = Probe(node="MASTER")
    bus = VirtualBus(channel=channel)
    node = Node(board, {VEHICLE: bus, IO: bus}, Mode.REALTIME, heartbeat_period_s=None)
    node.start()
    inject(raw, IOC, "IMU_GYRO", GYRO_Y=-12)
    inject(raw, VEH, "WHEEL_POS_L", WHEEL_ANGLE=1.25)
    node.drain()
    got = [(rx.frame.bus, rx.frame.name) for rx in board.received]
    assert got == [(IO, "IMU_GYRO"), (VEHICLE, "WHEEL_POS_L")]
    assert board.received[0].frame.signals["GYRO_Y"] == -12
    node.stop_node()


class FailingBus(VirtualBus):
    failing = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failing:
            raise can.CanOperationError("Transmit buffer full")
        super().send(msg, timeout)


def test_frames_for_other_boards_are_foreign_and_never_decoded(
    channel: str, raw: VirtualBus
) -> None:
    board = Probe(node="WHEEL_L")
    node = vehicle_node(board, channel)
    node.start()
    # WHEEL_STATUS_R and WHEEL_POS_R are for the master (and HMI), not for a wheel.
    inject(raw, VEH, "WHEEL_STATUS_R", WHEEL_SPEED=1.0)
    inject(raw, VEH, "WHEEL_POS_R", WHEEL_ANGLE=2.0)
    bad = bytearray(VEH.encode("HMI_STATUS", VEH.defaults("HMI_STATUS")).data[:2])
    raw.send(can.Message(arbitration_id=0x300, data=bad, is_extended_id=False))  # short
    inject(raw, VEH, "TORQUE_CMD", TORQUE_L=1.5)
    inject(raw, VEH, "HEARTBEAT_MASTER", NMT_STATE=5)  # DBC receivers: wheels and HMI
    assert node.drain() == 5
    assert [rx.frame.name for rx in board.received] == ["TORQUE_CMD", "HEARTBEAT_MASTER"]
    assert node.stats.ignored_foreign == 3
    assert node.stats.frames_rx == {"TORQUE_CMD": 1, "HEARTBEAT_MASTER": 1}
    assert not node.stats.bad  # the short HMI_STATUS was never decoded, so never "bad"
    node.stop_node()


@dataclass
class Listener(Probe):
    extra: frozenset[str] = frozenset()

    def listens(self) -> frozenset[str]:
        return self.extra


def test_listens_heartbeats_and_watches_widen_what_a_board_receives(
    channel: str, raw: VirtualBus
) -> None:
    assert Board().listens() == frozenset()  # the contract's default: the DBC only
    clock = FakeClock()
    board = Listener(
        node="WHEEL_L",
        extra=frozenset({"MASTER_STATUS"}),
        heartbeat_timeouts={"WHEEL_R": 0.05},  # DBC receivers: MASTER, HMI
        watch_timeouts={"WHEEL_STATUS_R": 0.05},  # DBC receivers: MASTER, HMI
    )
    node = vehicle_node(board, channel, clock)
    node.start()
    clock.at(0.01)
    inject(raw, VEH, "MASTER_STATUS", PITCH=0.1)
    inject(raw, VEH, "HEARTBEAT_WHEEL_R", NMT_STATE=5)
    inject(raw, VEH, "WHEEL_STATUS_R", WHEEL_SPEED=3.0)
    inject(raw, VEH, "MASTER_ADAPT", GHAT=1.0)  # still not for this board
    node.poll(0)
    assert [rx.frame.name for rx in board.received] == [
        "MASTER_STATUS",
        "HEARTBEAT_WHEEL_R",
        "WHEEL_STATUS_R",
    ]
    assert board.received[0].frame.signals["PITCH"] == pytest.approx(0.1)
    assert node.stats.ignored_foreign == 1
    clock.at(0.055)  # the heartbeat and the watched frame came at 0.01: nothing lapsed
    node.poll(0)
    assert board.of("lost") == [] and board.of("timeout") == []
    clock.at(0.061)
    node.poll(0)
    assert board.of("lost") == [("lost", "WHEEL_R", pytest.approx(0.061))]
    assert board.of("timeout") == [("timeout", "WHEEL_STATUS_R", pytest.approx(0.061))]
    node.stop_node()


def test_listens_names_must_be_on_the_nodes_buses(channel: str) -> None:
    with pytest.raises(ValueError, match=r"listens to \['MASTER_STATUSX'\]"):
        vehicle_node(Listener(extra=frozenset({"MASTER_STATUSX"})), channel)
    with pytest.raises(ValueError, match="PLANT_TICK"):  # an io message, no io bus
        vehicle_node(Listener(extra=frozenset({"PLANT_TICK"})), channel)
    with pytest.raises(TypeError, match="set of message names"):
        vehicle_node(Listener(extra="MASTER_STATUS"), channel)  # type: ignore[arg-type]


def test_plant_board_listens_to_what_it_records() -> None:
    from escooter.bench import make_boards
    from plant.scenario import builtin

    plant = make_boards(builtin("push"), Mode.LOCKSTEP).plant
    assert {"MASTER_STATUS", "MASTER_ADAPT", "TORQUE_CMD"} <= plant.listens()
    buses = virtual_buses()()
    node = Node(plant, buses, Mode.LOCKSTEP)
    try:
        # The PLANT is no receiver in escooter.dbc: only listens() brings these in.
        received = {e.name for r in node._routing.live for e in r.rx.values() if not e.own}
        assert {"MASTER_STATUS", "MASTER_ADAPT", "TORQUE_CMD"} <= received
        assert received >= {"MOTOR_DRIVE_L", "MOTOR_DRIVE_R"}
        assert "HMI_STATUS" not in received and "PLANT_TICK" not in received
    finally:
        node.stop_node()


def test_virtual_bus_fast_receive_takes_what_recv_would(channel: str, raw: VirtualBus) -> None:
    from firmware.runtime.node import nonblocking_receiver

    plain = VirtualBus(channel=channel)
    fast = nonblocking_receiver(plain)
    filtered = VirtualBus(channel=channel, can_filters=[{"can_id": 0x110, "can_mask": 0x7FF}])
    slow = nonblocking_receiver(filtered)  # a filter: python-can's recv applies it
    subclass = FailingBus(channel=channel)
    by_recv = nonblocking_receiver(subclass)
    try:
        assert fast() is None and slow() is None and by_recv() is None
        sent = [
            inject(raw, VEH, "TORQUE_CMD", TORQUE_L=float(k), TORQUE_CMD_COUNTER=k)
            for k in range(3)
        ]
        inject(raw, VEH, "HEARTBEAT_MASTER", NMT_STATE=5)
        got = [fast() for _ in range(5)]
        assert got[-1] is None
        assert [bytes(m.data) for m in got[:3]] == [bytes(m.data) for m in sent]
        assert got[3].arbitration_id == 0x701
        assert all(m.is_rx and m.channel == channel for m in got[:4])
        assert [slow() for _ in range(4)][-1] is None  # the heartbeat is filtered out
        assert len([m for m in iter(by_recv, None)]) == 4
    finally:
        for bus in (plain, filtered, subclass):
            bus.shutdown()


def test_send_errors_are_counted_and_logged_once_per_burst(
    channel: str, raw: VirtualBus, caplog: pytest.LogCaptureFixture
) -> None:
    board = Probe(node="MASTER", task_periods={"cmd": 0.01})
    board.task_handlers["cmd"] = lambda now: [torque_cmd(1.0)]
    bus = FailingBus(channel=channel)
    clock = FakeClock()
    node = Node(board, {VEHICLE: bus}, Mode.REALTIME, heartbeat_period_s=None, clock=clock)
    node.start()
    with caplog.at_level(logging.WARNING, logger="firmware.runtime.node"):
        for k in range(1, 4):
            clock.at(0.01 * k)
            node.poll(0)
        bus.failing = False
        clock.at(0.04)
        node.poll(0)
    assert node.stats.send_errors["TORQUE_CMD"] == 3
    assert node.stats.frames_tx["TORQUE_CMD"] == 1
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "TORQUE_CMD" in warnings[0].getMessage()
    # The counter advanced with every encoded frame: receivers see the loss.
    assert sniff(raw, VEH)[0][1]["TORQUE_CMD_COUNTER"] == 3
    node.stop_node()


class FailingBurstBus(LoopbackMulticastBus):
    def send_burst(self, msgs: list[can.Message]) -> None:
        raise can.CanOperationError("no buffer space")


def test_a_handlers_frames_leave_in_one_burst_per_bus(caplog: pytest.LogCaptureFixture) -> None:
    """On the loopback fallback, what one handler returns goes out as one datagram per bus,
    each frame in order; a burst that fails counts every one of its frames."""
    group, port = f"239.74.67.{random.randint(100, 249)}", free_ports()[0]
    vehicle_frames = [torque_cmd(1.0), frame(VEHICLE, "WHEEL_POS_L"), torque_cmd(2.0)]
    board = Probe(node="MASTER", task_periods={"out": 0.01})
    board.task_handlers["out"] = lambda now: [*vehicle_frames[:2], tick(1), vehicle_frames[2]]
    clock = FakeClock()
    buses = {
        VEHICLE: LoopbackMulticastBus(group, port=port),
        IO: LoopbackMulticastBus(group, port=port + 1),
    }
    node = Node(board, buses, Mode.REALTIME, heartbeat_period_s=None, clock=clock)
    vehicle_sniffer = LoopbackMulticastBus(group, port=port)
    io_sniffer = LoopbackMulticastBus(group, port=port + 1)
    sent_before = buses[VEHICLE].stats.sent
    try:
        node.start()
        clock.at(0.01)
        node.poll(0)
        first = vehicle_sniffer.recv(1.0)
        assert len(vehicle_sniffer._burst) == 2, "the three frames came in one datagram"
        rest = list(iter(lambda: vehicle_sniffer.recv(0.2), None))
        names = [VEH.decode(m)[0] for m in [first, *rest]]
        assert names == ["TORQUE_CMD", "WHEEL_POS_L", "TORQUE_CMD"]
        assert [IOC.decode(m)[0] for m in iter(lambda: io_sniffer.recv(0.2), None)] == [
            "PLANT_TICK"
        ]
        assert node.stats.frames_tx["TORQUE_CMD"] == 2
        assert buses[VEHICLE].stats.sent - sent_before == 3
    finally:
        node.stop_node()
        vehicle_sniffer.shutdown()
        io_sniffer.shutdown()

    failing = {VEHICLE: FailingBurstBus(group, port=port)}
    node = Node(Probe(node="MASTER"), failing, Mode.REALTIME, heartbeat_period_s=None)
    node.start()
    with caplog.at_level(logging.WARNING, logger="firmware.runtime.node"):
        node.send(vehicle_frames)
    assert node.stats.send_errors == {"TORQUE_CMD": 2, "WHEEL_POS_L": 1}
    assert "TORQUE_CMD+WHEEL_POS_L+TORQUE_CMD" in caplog.text
    assert not node.stats.frames_tx
    node.stop_node()


def test_a_bad_frame_from_the_board_is_refused_not_fatal(
    channel: str, raw: VirtualBus, caplog: pytest.LogCaptureFixture
) -> None:
    bad = [
        Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 1.0}),  # incomplete
        frame(VEHICLE, "TORQUE_CMD", TORQUE_L=500.0),  # out of range
        Frame(IO, "MOTOR_DRIVE_L", {"DRIVE_TORQUE": 0.0, "TICK_LOW": 0}),  # no io bus
        Frame(VEHICLE, "TORQUE_CMD", {**torque_cmd().signals, "TORQUE_X": 0.0}),  # typo
        torque_cmd(2.0),
    ]
    node = vehicle_node(Probe(node="MASTER", start_frames=bad), channel)
    with caplog.at_level(logging.DEBUG, logger="firmware.runtime.node"):
        node.start()
    assert node.stats.encode_errors == {"TORQUE_CMD": 3, "MOTOR_DRIVE_L": 1}
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    # Once per message and kind of problem: the typo is the second "signals" problem.
    assert len(errors) == 3
    assert "missing signal(s)" in errors[0] and "outside its DBC range" in errors[1]
    assert "only ['vehicle']" in errors[2]
    assert "TORQUE_X" in " ".join(r.getMessage() for r in caplog.records)
    sent = sniff(raw, VEH)
    assert len(sent) == 1 and sent[0][1]["TORQUE_L"] == pytest.approx(2.0)
    assert sent[0][1]["TORQUE_CMD_COUNTER"] == 0  # refused frames took no counter value
    node.stop_node()


def test_configuration_errors_say_what_to_fix(channel: str) -> None:
    with pytest.raises(ValueError, match="no clock"):
        Node(Probe(), {VEHICLE: VirtualBus(channel=channel)}, Mode.LOCKSTEP)
    with pytest.raises(ValueError, match="TORQUE_CMDX"):
        vehicle_node(Probe(watch_timeouts={"TORQUE_CMDX": 0.1}), channel)
    with pytest.raises(ValueError, match="period must be > 0"):
        vehicle_node(Probe(task_periods={"t": 0.0}), channel)
    with pytest.raises(KeyError, match="unknown node"):
        vehicle_node(Probe(heartbeat_timeouts={"WHEEL_X": 0.1}), channel)
    with pytest.raises(ValueError, match="node is empty"):
        vehicle_node(Probe(node=""), channel)


# -- heartbeats, watchdogs, tasks in real time --------------------------------------------


def run_in_thread(node: Node) -> tuple[threading.Thread, threading.Event]:
    stop = threading.Event()
    thread = threading.Thread(target=node.run, args=(stop,), daemon=True)
    thread.start()
    return thread, stop


def test_heartbeat_producer_period_real_time(channel: str, raw: VirtualBus) -> None:
    period = 0.02
    node = vehicle_node(Probe(node="MASTER"), channel, heartbeat_period_s=period)
    thread, stop = run_in_thread(node)
    stamps: list[float] = []
    states: list[int] = []
    deadline = time.monotonic() + 2.0
    while len(stamps) < 11 and time.monotonic() < deadline:
        msg = raw.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x701:
            stamps.append(msg.timestamp)  # time.time() in the sender's send()
            states.append(VEH.decode(msg)[1]["NMT_STATE"])  # type: ignore[index]
    stop.set()
    thread.join(2.0)
    assert not thread.is_alive()
    assert len(stamps) == 11, "fewer than 11 heartbeats in 2 s"
    intervals = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    mean = (stamps[-1] - stamps[0]) / 10
    # Deadlines are start + n·T, so lateness does not accumulate: the mean is tight even on
    # a loaded machine; a single interval may stretch by a scheduling hiccup.
    assert mean == pytest.approx(period, abs=0.001), intervals
    assert all(abs(i - period) < 0.010 for i in intervals), intervals
    assert states == [NmtState.OPERATIONAL] * 11


def test_heartbeat_loss_and_return(channel: str, raw: VirtualBus) -> None:
    clock = FakeClock()
    board = Probe(node="MASTER", heartbeat_timeouts={"WHEEL_L": 0.05, "HMI": 0.1})
    node = vehicle_node(board, channel, clock)
    node.start()

    def at(t: float, heartbeat: bool = False) -> None:
        clock.at(t)
        if heartbeat:
            inject(raw, VEH, "HEARTBEAT_WHEEL_L", NMT_STATE=5)
        node.poll(0)

    at(0.01, heartbeat=True)
    at(0.059)
    assert board.of("lost") == []
    at(0.061)
    assert board.of("lost") == [("lost", "WHEEL_L", pytest.approx(0.061))]
    at(0.1)  # HMI never heard from: lost `timeout` after start
    at(0.2)
    assert [c[1] for c in board.of("lost")] == ["WHEEL_L", "HMI"]  # each once
    at(0.21, heartbeat=True)
    assert board.of("back") == [("back", "WHEEL_L", pytest.approx(0.21))]
    # The back call comes before the heartbeat frame itself reaches the board.
    assert board.calls[-2:] == [
        ("back", "WHEEL_L", pytest.approx(0.21)),
        ("frame", "HEARTBEAT_WHEEL_L", pytest.approx(0.21)),
    ]
    at(0.255)
    at(0.262)
    assert [c[1] for c in board.of("lost")] == ["WHEEL_L", "HMI", "WHEEL_L"]
    node.stop_node()


def test_watchdog_fires_once_per_lapse(channel: str, raw: VirtualBus) -> None:
    clock = FakeClock()
    board = Probe(node="WHEEL_L", watch_timeouts={"TORQUE_CMD": 0.05})
    node = vehicle_node(board, channel, clock)
    node.start()

    def at(t: float, counter: int | None = None, corrupt: bool = False) -> None:
        clock.at(t)
        if counter is not None:
            msg = VEH.encode(
                "TORQUE_CMD", {**VEH.defaults("TORQUE_CMD"), "TORQUE_CMD_COUNTER": counter}
            )
            if corrupt:
                msg.data[-1] ^= 0xFF
            raw.send(msg)
        node.poll(0)

    at(0.01, counter=0)
    at(0.059)
    assert board.of("timeout") == []
    at(0.061)
    at(0.1, counter=1, corrupt=True)  # a bad frame does not re-arm the watchdog
    at(0.3)
    assert board.of("timeout") == [("timeout", "TORQUE_CMD", pytest.approx(0.061))]
    at(0.31, counter=9)  # after a lapse the counter starts a new sequence: nothing lost
    assert board.received[-1].lost == 0 and board.received[-1].fault is None
    at(0.35)
    at(0.361)
    at(0.5)
    assert [c[2] for c in board.of("timeout")] == [pytest.approx(0.061), pytest.approx(0.361)]
    node.stop_node()


def test_task_deadline_misses_are_skipped_and_counted(channel: str) -> None:
    clock = FakeClock()
    board = Probe(task_periods={"fast": 0.01, "slow": 0.03})
    node = vehicle_node(board, channel, clock)
    node.start()
    for t in (0.005, 0.01, 0.02, 0.045, 0.05, 0.061):
        clock.at(t)
        node.poll(0)
    fast = [round(c[2], 6) for c in board.calls if c[:2] == ("task", "fast")]
    slow = [round(c[2], 6) for c in board.calls if c[:2] == ("task", "slow")]
    # At 0.045 the deadlines 0.03 and 0.04 of "fast" have passed: one late call, one miss,
    # and the next deadline is 0.05 (not 0.04: no burst of catch-up calls).
    assert fast == [0.01, 0.02, 0.045, 0.05, 0.061]
    assert slow == [0.045, 0.061]
    assert node.stats.deadline_misses == {"fast": 1}
    assert node.stats.task_runs == {"fast": 5, "slow": 2}
    jitter = list(node.stats.period_jitter["fast"])
    assert jitter == pytest.approx([0.0, 0.0, 0.015, -0.005, 0.001])
    node.stop_node()


def test_task_cadence_real_time(channel: str) -> None:
    period, run_s = 0.01, 0.3

    def fast(now: float) -> list[Frame]:
        if len(board.of("task")) == 10:
            time.sleep(0.035)  # one overrun: 3 deadlines pass during it
        return []

    board = Probe(task_periods={"fast": period}, task_handlers={"fast": fast})
    node = vehicle_node(board, channel)
    thread, stop = run_in_thread(node)
    time.sleep(run_s)
    stop.set()
    thread.join(2.0)
    assert not thread.is_alive()
    runs = node.stats.task_runs["fast"]
    misses = node.stats.deadline_misses["fast"]
    # 30 deadlines in 0.3 s, three of them inside the stall; allow a few for a loaded host.
    assert 24 <= runs + misses <= 31 and misses >= 2, (runs, misses)
    late = sorted(abs(j) for j in node.stats.period_jitter["fast"])
    assert late[len(late) // 2] < 0.003, late  # the median call is on time


# -- lock-step ------------------------------------------------------------------------------


def lockstep_calls(ticks: list[int]) -> tuple[list[Call], list[tuple[str, dict]], Node]:
    """A MASTER node in lock-step fed the given PLANT_TICKs through raw buses."""
    factory = virtual_buses()
    raw_io, raw_vehicle = (
        VirtualBus(channel=factory.channel(IO)),
        VirtualBus(channel=factory.channel(VEHICLE)),
    )
    board = Probe(
        node="MASTER",
        task_periods={"b_slow": 0.01, "a_fast": 0.005},
        watch_timeouts={"IMU_ACCEL": 0.012},
        heartbeat_timeouts={"WHEEL_L": 0.02},
    )
    node = Node(board, factory(), Mode.LOCKSTEP, heartbeat_period_s=0.01)
    node.start()
    for k in ticks:
        raw_io.send(IOC.encode("PLANT_TICK", tick(k).signals))
        if k == 0:
            inject(raw_io, IOC, "IMU_ACCEL", TICK_LOW=0)
        assert node.poll(0) >= 1
        assert node.poll(0.002) == 0  # real time passes, nothing happens
    sent = [(name, values) for name, values in sniff(raw_vehicle, VEH)]
    node.stop_node()
    raw_io.shutdown()
    raw_vehicle.shutdown()
    return board.calls, sent, node


def test_lockstep_fires_on_tick_time_in_fixed_order() -> None:
    calls, sent, node = lockstep_calls([0, 1, 2, 3, 4, 5, 10])
    by_time: dict[float, list[tuple[str, str]]] = {}
    for kind, subject, now in calls:
        by_time.setdefault(round(now, 9), []).append((kind, subject))
    assert set(by_time) == {0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.05}  # tick times only
    assert by_time[0.0] == [
        ("start", ""),
        ("frame", "PLANT_TICK"),
        ("frame", "IMU_ACCEL"),
    ]
    assert by_time[0.005] == [("task", "a_fast"), ("frame", "PLANT_TICK")]
    assert by_time[0.01] == [("task", "a_fast"), ("task", "b_slow"), ("frame", "PLANT_TICK")]
    assert by_time[0.015] == [("timeout", "IMU_ACCEL"), ("task", "a_fast"), ("frame", "PLANT_TICK")]
    # Consumer checks, watchdogs, tasks by name, then the heartbeat producer; then the tick.
    assert by_time[0.02] == [
        ("lost", "WHEEL_L"),
        ("task", "a_fast"),
        ("task", "b_slow"),
        ("frame", "PLANT_TICK"),
    ]
    # The jump from tick 5 to tick 10 runs each task once and counts the skipped deadlines
    # (a_fast: 0.03 … 0.045; b_slow and the heartbeat: 0.03, 0.04).
    assert by_time[0.05] == [
        ("task", "a_fast"),
        ("task", "b_slow"),
        ("frame", "PLANT_TICK"),
        ("stop", ""),
    ]
    assert node.stats.deadline_misses == {"a_fast": 4, "b_slow": 2, "HEARTBEAT_MASTER": 2}
    # The heartbeat producer: boot-up at start, then 0.01, 0.02 and 0.05 (tick time).
    heartbeats = [v["NMT_STATE"] for name, v in sent if name == "HEARTBEAT_MASTER"]
    assert heartbeats == [NmtState.OPERATIONAL] * 4


def test_lockstep_is_repeatable() -> None:
    first = lockstep_calls([0, 1, 2, 3, 7, 8, 8, 9])
    second = lockstep_calls([0, 1, 2, 3, 7, 8, 8, 9])
    assert first[0] == second[0]
    assert first[1] == second[1]


def test_lockstep_late_join_anchors_at_the_first_tick() -> None:
    calls, _, node = lockstep_calls([1000, 1001, 1002])
    assert [c for c in calls if c[0] in ("lost", "timeout")] == []
    assert [round(c[2], 6) for c in calls if c[:2] == ("task", "a_fast")] == [5.005, 5.01]
    assert not node.stats.deadline_misses


class WatchingBus(VirtualBus):
    """Records, at every send, the board's calls up to then."""

    def __init__(self, board: Probe, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.board = board
        self.seen: list[tuple[int, list[Call]]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.seen.append((msg.arbitration_id, list(self.board.calls)))
        super().send(msg, timeout)


def test_nothing_is_sent_from_inside_a_receive() -> None:
    """A tick's step sends only once the board has seen the tick: the frames of the task it
    made due, then on_frame's, in the order the handlers were called."""
    factory = virtual_buses()
    raw_io = VirtualBus(channel=factory.channel(IO))
    board = Probe(node="MASTER", task_periods={"a": 0.005})
    board.task_handlers["a"] = lambda now: [torque_cmd(1.0)]
    board.frame_handler = lambda rx, now: [frame(VEHICLE, "MASTER_STATUS")]
    vehicle = WatchingBus(board, channel=factory.channel(VEHICLE), receive_own_messages=False)
    node = Node(board, {**factory([IO]), VEHICLE: vehicle}, Mode.LOCKSTEP, heartbeat_period_s=None)
    try:
        node.start()
        for k in (0, 1):
            raw_io.send(IOC.encode("PLANT_TICK", tick(k).signals))
            assert node.drain() == 1
        after_tick_1 = [(frame_id, calls[-1]) for frame_id, calls in vehicle.seen[1:]]
        assert after_tick_1 == [
            (VEH.message("TORQUE_CMD").frame_id, ("frame", "PLANT_TICK", 0.005)),
            (VEH.message("MASTER_STATUS").frame_id, ("frame", "PLANT_TICK", 0.005)),
        ]
    finally:
        node.stop_node()
        raw_io.shutdown()


# -- stop -------------------------------------------------------------------------------------


@dataclass
class ForgetfulProbe(Probe):
    """A board whose stop() does not set nmt: the STOPPED heartbeat must not depend on it."""

    def stop(self, now: float) -> list[Frame]:
        self.calls.append(("stop", "", now))
        return list(self.stop_frames)


def test_stop_node_sends_final_frames_then_stopped_heartbeat(channel: str, raw: VirtualBus) -> None:
    board = ForgetfulProbe(node="MASTER", stop_frames=[torque_cmd(0.0, 0.0, mode=0)])
    bus = VirtualBus(channel=channel)
    node = Node(board, {VEHICLE: bus}, Mode.REALTIME, heartbeat_period_s=0.1)
    node.start()
    assert sniff(raw, VEH) == [("HEARTBEAT_MASTER", {"NMT_STATE": NmtState.OPERATIONAL})]
    node.send([torque_cmd(4.0)])  # from outside a handler, e.g. a bench
    assert sniff(raw, VEH)[0][1]["TORQUE_L"] == pytest.approx(4.0)
    node.stop_node()
    node.stop_node()  # twice is harmless
    last = sniff(raw, VEH)
    assert [name for name, _ in last] == ["TORQUE_CMD", "HEARTBEAT_MASTER"]
    assert last[0][1]["MODE"] == 0 and last[0][1]["TORQUE_L"] == 0
    assert last[1][1]["NMT_STATE"] == NmtState.STOPPED
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1))  # the node shut its bus
    with pytest.raises(RuntimeError, match="after stop_node"):
        node.poll(0)


def test_signal_requests_a_clean_stop(channel: str, raw: VirtualBus) -> None:
    board = Probe(node="HMI", stop_frames=[frame(VEHICLE, "HMI_STATUS", DISPLAY_STATE=0)])
    node = vehicle_node(board, channel, heartbeat_period_s=0.05)
    before = signal.getsignal(signal.SIGTERM)
    node.install_signal_handlers()
    timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    started = time.monotonic()
    node.run()  # returns once the signal is handled
    assert time.monotonic() - started < 1.0
    timer.join()
    assert signal.getsignal(signal.SIGTERM) is before  # restored by stop_node
    names = [name for name, _ in sniff(raw, VEH)]
    assert names[-2:] == ["HMI_STATUS", "HEARTBEAT_HMI"]
    assert board.of("stop")


# -- the lock-step scheduler -----------------------------------------------------------------


N_TICKS = 20


def plant_board() -> Probe:
    board = Probe(node="PLANT")
    board.start_frames = [tick(0), frame(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=0)]

    def on_frame(rx: Received, now: float) -> list[Frame]:
        if rx.frame.name != "MOTOR_DRIVE_L":
            return []
        k = int(rx.frame.signals["TICK_LOW"]) + 1
        if k > N_TICKS:
            return []
        torque = rx.frame.signals["DRIVE_TORQUE"]
        count = int(1000 * torque) + k
        return [tick(k), frame(IO, "ENCODER_L", ENCODER_COUNT=count, TICK_LOW=k)]

    board.frame_handler = on_frame
    return board


def wheel_board() -> Probe:
    board = Probe(node="WHEEL_L", watch_timeouts={"TORQUE_CMD": 0.012})
    torque = {"value": 0.0}

    def on_frame(rx: Received, now: float) -> list[Frame]:
        if rx.frame.name == "TORQUE_CMD" and rx.fault is None:
            torque["value"] = rx.frame.signals["TORQUE_L"]
        if rx.frame.name != "ENCODER_L":
            return []
        low = rx.frame.signals["TICK_LOW"]
        speed = rx.frame.signals["ENCODER_COUNT"] * 1e-3
        return [
            frame(IO, "MOTOR_DRIVE_L", DRIVE_TORQUE=torque["value"], TICK_LOW=low),
            frame(VEHICLE, "WHEEL_STATUS_L", WHEEL_SPEED=speed, WHEEL_TORQUE=torque["value"]),
        ]

    board.frame_handler = on_frame
    return board


def master_board() -> Probe:
    board = Probe(node="MASTER", heartbeat_timeouts={"WHEEL_L": 0.05}, task_periods={"ctl": 0.005})
    speed = {"value": 0.0}

    def on_frame(rx: Received, now: float) -> list[Frame]:
        if rx.frame.name == "WHEEL_STATUS_L" and rx.fault is None:
            speed["value"] = rx.frame.signals["WHEEL_SPEED"]
        return []

    board.frame_handler = on_frame
    board.task_handlers["ctl"] = lambda now: [torque_cmd(round(0.5 - 0.1 * speed["value"], 2))]
    return board


def scheduled_run() -> tuple[list[tuple[int, bytes]], list[tuple[int, bytes]], list[Probe]]:
    factory = virtual_buses()
    watch = {role: VirtualBus(channel=factory.channel(role)) for role in (IO, VEHICLE)}
    boards = [plant_board(), wheel_board(), master_board()]
    nodes = [
        Node(boards[0], factory([IO]), Mode.LOCKSTEP),
        Node(boards[1], factory(), Mode.LOCKSTEP, heartbeat_period_s=0.02),
        Node(boards[2], factory(), Mode.LOCKSTEP, heartbeat_period_s=0.02),
    ]
    with LockstepScheduler(nodes) as scheduler:
        processed = scheduler.run_until_quiet()
        assert processed > 4 * N_TICKS
        assert scheduler.run_until_quiet() == 0  # quiet stays quiet
    assert [n.now for n in nodes] == pytest.approx([N_TICKS * 0.005] * 3)

    def record(bus: VirtualBus) -> list[tuple[int, bytes]]:
        out = []
        while (msg := bus.recv(0)) is not None:
            out.append((msg.arbitration_id, bytes(msg.data)))
        bus.shutdown()
        return out

    return record(watch[IO]), record(watch[VEHICLE]), boards


def test_scheduler_quiesces_and_is_deterministic() -> None:
    io_a, vehicle_a, boards_a = scheduled_run()
    io_b, vehicle_b, boards_b = scheduled_run()
    assert io_a == io_b and vehicle_a == vehicle_b
    assert [b.calls for b in boards_a] == [b.calls for b in boards_b]
    ticks = [data for ident, data in io_a if ident == 0x010]
    assert len(ticks) == N_TICKS + 1
    wheel, master = boards_a[1], boards_a[2]
    wheel_calls, master_calls = wheel.calls, master.calls
    # The master's torque reaches the wheel every tick, so its watchdog never fires; the
    # wheel's heartbeat reaches the master, so the wheel is never lost.
    assert not [c for c in wheel_calls if c[0] == "timeout"]
    assert not [c for c in master_calls if c[0] == "lost"]
    statuses = [d for ident, d in vehicle_a if ident == 0x120]
    counters = [VEH.message("WHEEL_STATUS_L").decode(d)["WHEEL_STATUS_COUNTER"] for d in statuses]
    assert counters == [k % 16 for k in range(len(statuses))]
    # The torque command closes the loop: the wheel drives what the master computed.
    assert [rx.frame.name for rx in wheel.received].count("TORQUE_CMD") == N_TICKS
    # Shutdown in order: the master, still running, heard the wheel's STOPPED heartbeat.
    assert wheel_calls[-1] == ("stop", "", pytest.approx(N_TICKS * 0.005))
    last = master.received[-1].frame
    assert (last.name, last.signals["NMT_STATE"]) == ("HEARTBEAT_WHEEL_L", NmtState.STOPPED)


def test_scheduler_refuses_a_runaway_and_bad_nodes() -> None:
    factory = virtual_buses()
    ping = Probe(node="MASTER", start_frames=[torque_cmd(0.1)])
    pong = Probe(node="WHEEL_L", start_frames=[])
    ping.frame_handler = lambda rx, now: [torque_cmd(0.1)]
    pong.frame_handler = lambda rx, now: [frame(VEHICLE, "WHEEL_POS_L")]
    nodes = [Node(b, factory(), Mode.LOCKSTEP, heartbeat_period_s=None) for b in (ping, pong)]
    scheduler = LockstepScheduler(nodes)
    with pytest.raises(SchedulerError, match="still busy after 10 rounds"):
        scheduler.run_until_quiet(max_rounds=10)
    scheduler.stop(max_rounds=3)
    realtime = vehicle_node(Probe(), f"x-{uuid.uuid4().hex}")
    with pytest.raises(ValueError, match="lock-step nodes only"):
        LockstepScheduler([realtime])
    realtime.stop_node()


@contextlib.contextmanager
def mixed_node(board: Board, channel: str) -> Iterator[tuple[Node, LoopbackMulticastBus]]:
    """A real-time node on a bus with a descriptor (loopback, io) beside one without
    (virtual, vehicle), and a sender on its io bus."""
    group, port = f"239.74.67.{random.randint(100, 249)}", free_ports()[0]
    buses = {VEHICLE: VirtualBus(channel=channel), IO: LoopbackMulticastBus(group, port=port)}
    node = Node(board, buses, Mode.REALTIME, heartbeat_period_s=None)
    node.start()
    io_sender = LoopbackMulticastBus(group, port=port)
    try:
        yield node, io_sender
    finally:
        io_sender.shutdown()
        node.stop_node()


def poll_while_sending(
    node: Node, send: Callable[[], object], timeout: float, after_s: float = 0.02
) -> tuple[int, float]:
    """`node.poll(timeout)` while a timer calls `send` after `after_s`: (frames processed,
    seconds the poll took)."""
    timer = threading.Timer(after_s, send)
    timer.start()
    started = time.monotonic()
    try:
        processed = node.poll(timeout)
        return processed, time.monotonic() - started
    finally:
        timer.join()


def test_poll_wakes_for_a_frame_on_a_mixed_set_of_buses(channel: str, raw: VirtualBus) -> None:
    """Both kinds of bus wake poll."""
    board = Probe(node="MASTER")
    with mixed_node(board, channel) as (node, io_sender):
        senders = [
            lambda: inject(raw, VEH, "WHEEL_POS_L"),
            lambda: inject(io_sender, IOC, "IMU_GYRO"),
        ]
        for send in senders:
            processed, waited = poll_while_sending(node, send, 2.0)
            assert processed == 1
            assert waited < 0.5
        assert [rx.frame.name for rx in board.received] == ["WHEEL_POS_L", "IMU_GYRO"]
        started = time.monotonic()
        assert node.poll(0.03) == 0  # and a quiet poll lasts its timeout, not longer
        assert 0.025 < time.monotonic() - started < 0.5


@dataclass
class Recorder(Probe):
    """A board that only records the vehicle bus, as the plant does."""

    background: frozenset[str] = frozenset({VEHICLE})

    def background_buses(self) -> frozenset[str]:
        return self.background


def test_a_background_bus_never_wakes_poll_and_is_read_first(channel: str, raw: VirtualBus) -> None:
    board = Recorder(node="MASTER")
    with mixed_node(board, channel) as (node, io_sender):
        processed, waited = poll_while_sending(node, lambda: inject(raw, VEH, "WHEEL_POS_L"), 0.5)
        assert processed == 1  # read once the wait was over...
        assert waited >= 0.45  # ...which the frame did not cut short
        # Both queued: the background bus is read before the io bus (drain: the lock-step
        # scheduler's, and a lock-step poll's).
        inject(io_sender, IOC, "IMU_GYRO")
        inject(raw, VEH, "WHEEL_POS_R")
        time.sleep(0.05)
        assert node.drain() == 2
        assert [rx.frame.name for rx in board.received] == [
            "WHEEL_POS_L",
            "WHEEL_POS_R",
            "IMU_GYRO",
        ]


def test_a_real_time_poll_reads_the_background_bus_after_the_others_and_the_deadlines(
    channel: str, raw: VirtualBus
) -> None:
    """What a board only records never delays a frame it acts on or a deadline (the
    plant's tick waited behind the master's reports)."""
    board = Recorder(node="MASTER", task_periods={"TICK": 0.05})
    with mixed_node(board, channel) as (node, io_sender):
        deadline = node.next_deadline()
        assert deadline is not None
        time.sleep(max(0.0, deadline - node.now) + 0.01)  # the tick is due...
        inject(raw, VEH, "WHEEL_POS_R")  # ...and both buses hold a frame
        inject(io_sender, IOC, "IMU_GYRO")
        time.sleep(0.05)
        assert node.poll(0) == 2
        assert [(kind, name) for kind, name, _ in board.calls[1:]] == [
            ("frame", "IMU_GYRO"),
            ("task", "TICK"),
            ("frame", "WHEEL_POS_R"),
        ]
    bad = Recorder(node="MASTER", background=frozenset({"can9"}))
    with pytest.raises(ValueError, match="unknown role"):
        Node(bad, {VEHICLE: VirtualBus(channel=channel)}, Mode.REALTIME)


@dataclass
class Waiter(Recorder):
    """A background bus it must wake for while `waiting` (a lock-step wheel's command)."""

    waiting: bool = False

    def wake_on_background(self) -> bool:
        return self.waiting


def test_a_board_waiting_for_a_background_frame_wakes_for_it(channel: str, raw: VirtualBus) -> None:
    board = Waiter(node="MASTER", waiting=True)
    with mixed_node(board, channel) as (node, _):
        processed, waited = poll_while_sending(node, lambda: inject(raw, VEH, "WHEEL_POS_L"), 2.0)
        assert processed == 1
        assert waited < 0.5  # woken by the frame, not the timeout


def test_a_board_with_every_bus_in_the_background_reads_them_in_batches_in_time_order(
    channel: str, raw: VirtualBus
) -> None:
    board = Recorder(node="MASTER", background=frozenset({VEHICLE, IO}))
    with mixed_node(board, channel) as (node, io_sender):
        # Sent io, vehicle, io: read bus after bus, the vehicle frame would come last.
        inject(io_sender, IOC, "IMU_GYRO")
        time.sleep(0.002)
        inject(raw, VEH, "WHEEL_POS_L")
        time.sleep(0.002)
        inject(io_sender, IOC, "IMU_ACCEL")
        time.sleep(0.05)
        assert node.poll(0) == 3
        assert [rx.frame.name for rx in board.received] == [
            "IMU_GYRO",
            "WHEEL_POS_L",
            "IMU_ACCEL",
        ]
        # Nothing wakes it: a frame waits for the next batch, a poll no longer than that.
        processed, waited = poll_while_sending(
            node, lambda: inject(io_sender, IOC, "IMU_GYRO"), 2.0, after_s=0.002
        )
        assert processed == 1
        assert BACKGROUND_BATCH_S * 0.9 <= waited < 0.5


def test_a_counter_the_board_gives_is_followed_by_the_nodes_own(
    channel: str, raw: VirtualBus
) -> None:
    """A last zero-torque command after the tick-numbered ones comes next in sequence, so
    the wheels count no frame lost."""
    node = vehicle_node(Probe(node="MASTER"), channel)
    node.start()
    numbered = torque_cmd(1.0, 1.0)
    node.send([Frame(VEHICLE, "TORQUE_CMD", {**numbered.signals, "TORQUE_CMD_COUNTER": 9})])
    node.send([torque_cmd()])
    counters = [values["TORQUE_CMD_COUNTER"] for _, values in sniff(raw, VEH)]
    assert counters == [9, 10]
    node.stop_node()


def test_the_plant_tick_reaches_a_board_in_lock_step_only(channel: str, raw: VirtualBus) -> None:
    """In real time the wall clock rules: the tick would only wake the board."""
    for mode, expected in ((Mode.REALTIME, []), (Mode.LOCKSTEP, ["PLANT_TICK"])):
        board = Probe(node="WHEEL_L")
        node = Node(board, {IO: VirtualBus(channel=channel)}, mode, heartbeat_period_s=None)
        node.start()
        inject(raw, IOC, "PLANT_TICK", TICK=1, TICK_PERIOD_US=5000)
        node.drain()
        assert [rx.frame.name for rx in board.received] == expected, mode
        node.stop_node()


# -- over the loopback fallback bus, two nodes in two threads ------------------------------


def test_two_nodes_over_the_loopback_bus_in_threads() -> None:
    group = f"239.74.67.{random.randint(100, 249)}"
    port = free_ports()[0]
    master_board_ = Probe(
        node="MASTER", task_periods={"cmd": 0.005}, heartbeat_timeouts={"WHEEL_L": 0.3}
    )
    master_board_.task_handlers["cmd"] = lambda now: [torque_cmd(1.0, -1.0)]
    wheel_board_ = Probe(
        node="WHEEL_L", watch_timeouts={"TORQUE_CMD": 0.1}, heartbeat_timeouts={"MASTER": 0.3}
    )
    master = Node(
        master_board_,
        {VEHICLE: LoopbackMulticastBus(group, port=port)},
        Mode.REALTIME,
        heartbeat_period_s=0.05,
    )
    wheel = Node(
        wheel_board_,
        {VEHICLE: LoopbackMulticastBus(group, port=port)},
        Mode.REALTIME,
        heartbeat_period_s=0.05,
    )
    wheel_thread, wheel_stop = run_in_thread(wheel)
    master_thread, master_stop = run_in_thread(master)
    time.sleep(0.3)
    master_stop.set()
    master_thread.join(2.0)
    time.sleep(0.02)  # let the wheel hear the master's last frames
    wheel_stop.set()
    wheel_thread.join(2.0)
    assert not master_thread.is_alive() and not wheel_thread.is_alive()

    cmds = [rx for rx in wheel_board_.received if rx.frame.name == "TORQUE_CMD"]
    assert len(cmds) >= 30, len(cmds)  # 60 sent at 5 ms; a loaded host may send fewer
    assert all(rx.fault is None for rx in cmds)
    assert wheel.stats.lost["TORQUE_CMD"] == 0
    assert cmds[-1].frame.signals["TORQUE_R"] == pytest.approx(-1.0)
    assert master.stats.ignored_own == 0  # the loopback bus drops its own echo itself
    beats = [rx for rx in wheel_board_.received if rx.frame.name == "HEARTBEAT_MASTER"]
    assert beats[-1].frame.signals["NMT_STATE"] == NmtState.STOPPED
    assert not wheel_board_.of("lost") and not wheel_board_.of("timeout")
    assert not master_board_.of("lost")


# -- lost buses ------------------------------------------------------------------------------


class BreakableBus(VirtualBus):
    """A virtual bus whose receive fails once `broken`, as python-can's slcan does after
    the adapter is unplugged."""

    broken = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.broken:
            raise can.CanOperationError("Could not read from serial device")
        return super()._recv_internal(timeout)


class Opener:
    """A `reopen` callable: fails `failures` times, then opens a bus on `channel`."""

    def __init__(self, channel: str, failures: int) -> None:
        self.channel, self.failures = channel, failures
        self.calls: list[str] = []

    def __call__(self, role: str) -> can.BusABC:
        self.calls.append(role)
        if len(self.calls) <= self.failures:
            raise can.CanInitializationError(f"no such device (attempt {len(self.calls)})")
        return VirtualBus(channel=self.channel)


def test_a_failed_receive_loses_the_bus_until_it_is_reopened(
    channel: str, raw: VirtualBus, caplog: pytest.LogCaptureFixture
) -> None:
    clock = FakeClock()
    io_channel = f"io-{uuid.uuid4().hex}"
    io_sniffer = VirtualBus(channel=io_channel)
    board = Probe(
        node="WHEEL_L",
        bus_lost_frames=[
            frame(IO, "MOTOR_DRIVE_L", DRIVE_TORQUE=0.0, TICK_LOW=0),
            frame(VEHICLE, "EMCY_WHEEL_L", ERROR_CODE=0x8120),
        ],
    )
    vehicle = BreakableBus(channel=channel)
    opener = Opener(channel, failures=2)
    node = Node(
        board,
        {VEHICLE: vehicle, IO: VirtualBus(channel=io_channel)},
        Mode.REALTIME,
        heartbeat_period_s=0.1,
        clock=clock,
        reopen=opener,
    )
    node.start()
    sniff(raw, VEH)  # the boot-up heartbeat
    inject(raw, VEH, "TORQUE_CMD", TORQUE_CMD_COUNTER=0)
    clock.at(0.01)
    node.poll(0)
    vehicle.broken = True
    clock.at(0.02)
    with caplog.at_level(logging.WARNING, logger="firmware.runtime.node"):
        node.poll(0)
    assert board.of("bus_lost") == [("bus_lost", VEHICLE, pytest.approx(0.02))]
    [line] = [r.getMessage() for r in caplog.records]
    assert "lost the vehicle bus" in line and "Could not read from serial device" in line
    assert list(node.lost_buses) == [VEHICLE] and node.stats.bus_losses == {VEHICLE: 1}
    # The board's safe-state frames: the one for the bus that works goes out.
    assert [name for name, _ in sniff(io_sniffer, IOC)] == ["MOTOR_DRIVE_L"]
    assert node.stats.dropped_bus_lost["EMCY_WHEEL_L"] == 1
    with pytest.raises(can.CanOperationError):
        vehicle.send(can.Message(arbitration_id=1))  # the node shut the failed bus down
    assert opener.calls == [VEHICLE]  # at once, then every REOPEN_INTERVAL_S
    for t in (0.05, 0.11, 0.13):
        clock.at(t)
        node.poll(0)
    assert len(opener.calls) == 2 and not board.of("bus_back")
    assert node.stats.dropped_bus_lost["HEARTBEAT_WHEEL_L"] == 1  # the one due at 0.1 s
    clock.at(0.24)
    node.poll(0)
    assert len(opener.calls) == 3
    assert board.of("bus_back") == [("bus_back", VEHICLE, pytest.approx(0.24))]
    assert node.lost_buses == {} and node.stats.reopen_attempts == {VEHICLE: 2}
    assert node.buses[VEHICLE] is not vehicle
    # The rolling counters start afresh: frames missed while down were never in transit.
    inject(raw, VEH, "TORQUE_CMD", TORQUE_CMD_COUNTER=9)
    clock.at(0.25)
    node.poll(0)
    last = board.received[-1]
    assert (last.frame.name, last.fault, last.lost) == ("TORQUE_CMD", None, 0)
    assert node.stats.lost == {}
    clock.at(0.31)
    node.poll(0)
    assert [name for name, _ in sniff(raw, VEH)] == ["HEARTBEAT_WHEEL_L"]  # on the new bus
    assert node.failure is None
    node.stop_node()
    io_sniffer.shutdown()


def test_a_bus_not_back_within_the_grace_stops_the_node(channel: str, raw: VirtualBus) -> None:
    clock = FakeClock()
    board = Probe(node="MASTER", stop_frames=[torque_cmd(0.0, 0.0, mode=0)])
    io = BreakableBus(channel=f"io-{uuid.uuid4().hex}")
    node = Node(
        board,
        {VEHICLE: VirtualBus(channel=channel), IO: io},
        Mode.REALTIME,
        heartbeat_period_s=0.1,
        clock=clock,
        reopen=Opener(channel, failures=1000),
        bus_grace_s=0.5,
    )
    node.start()
    io.broken = True
    for t in (0.01, 0.2, 0.49):
        clock.at(t)
        node.poll(0)
        assert not node.stop_requested
    clock.at(0.52)
    node.poll(0)
    assert node.stop_requested and node.failure is not None
    failure = node.failure
    assert (failure.roles, failure.kind, failure.attempts) == ((IO,), "failed", 3)
    assert failure.lost_for_s == pytest.approx(0.51)
    assert str(failure) == (
        "the io bus was lost (receive failed: Could not read from serial device) and did not "
        "come back within 0.5 s (3 reopen attempts, the last: no such device (attempt 3))"
    )
    node.run()  # returns at once, through the clean stop
    assert board.of("stop")
    last = sniff(raw, VEH)[-2:]
    assert [name for name, _ in last] == ["TORQUE_CMD", "HEARTBEAT_MASTER"]
    assert last[1][1]["NMT_STATE"] == NmtState.STOPPED  # on the bus that still works


def test_a_failed_bus_without_reopen_stops_the_node_at_once(channel: str) -> None:
    bus = BreakableBus(channel=channel)
    node = Node(Probe(node="HMI"), {VEHICLE: bus}, Mode.REALTIME, heartbeat_period_s=None)
    node.start()
    bus.broken = True
    node.poll(0)
    assert node.stop_requested
    assert str(node.failure).endswith("and nothing could reopen it")
    node.stop_node()


class ControllerBus(VirtualBus):
    """A virtual bus whose error frames are its own controller's, as a real adapter's
    driver makes them (SocketCAN on can0): what `raw` sends as an error frame stands for
    the driver's report (`firmware.runtime.bus.error_frame_is_own` asks this bus)."""

    def own_error_frame(self, msg: can.Message) -> bool:
        return True


def controller_node(board: Board, channel: str, clock: FakeClock, **kw) -> Node:
    kw.setdefault("heartbeat_period_s", None)
    return Node(board, {VEHICLE: ControllerBus(channel=channel)}, Mode.REALTIME, clock=clock, **kw)


def test_error_frames_are_counted_and_logged_at_a_rate_never_handed_over(
    channel: str, raw: VirtualBus, caplog: pytest.LogCaptureFixture
) -> None:
    clock = FakeClock()
    board = Probe(node="WHEEL_L")
    node = controller_node(board, channel, clock)
    node.start()
    error = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x04] + [0] * 6))
    with caplog.at_level(logging.WARNING, logger="firmware.runtime.node"):
        for t in (0.01, 1.0, 4.9, 5.02):
            clock.at(t)
            raw.send(error)
            node.poll(0)
    assert node.stats.error_frames == 4 and board.received == []
    assert node.stats.remote_error_frames == 0  # the controller's own
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert "error frame on the vehicle bus (ID 0x004: controller" in lines[0]
    assert "1 in all" in lines[0]
    assert "3 in all" in lines[1]
    assert node.lost_buses == {}  # error frames alone are no lost bus
    node.stop_node()


def test_another_senders_error_frames_on_a_virtual_bus_are_not_the_controllers(
    channel: str, raw: VirtualBus, caplog: pytest.LogCaptureFixture
) -> None:
    """A virtual bus has no controller: a bus-off error frame on it is another bus
    object's frame. Counted and logged with its classes; the board never hears of it."""
    clock = FakeClock()
    board = Probe(node="MASTER")
    node = vehicle_node(board, channel, clock)
    node.start()
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    with caplog.at_level(logging.WARNING, logger="firmware.runtime.node"):
        for k in range(1, 11):
            clock.at(0.01 * k)
            raw.send(bus_off)
            node.poll(0)
    assert not board.of("bus_lost") and node.lost_buses == {}
    assert (node.stats.error_frames, node.stats.remote_error_frames) == (10, 10)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1, lines
    assert "error frame from another sender on the vehicle bus (ID 0x040: bus-off" in lines[0]
    node.stop_node()


def test_bus_off_loses_the_bus_until_traffic_or_a_restart(channel: str, raw: VirtualBus) -> None:
    clock = FakeClock()
    board = Probe(node="WHEEL_L")
    node = controller_node(board, channel, clock, bus_grace_s=1.0)
    node.start()
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    restarted = can.Message(arbitration_id=0x100, is_error_frame=True, data=bytes(8))

    def at(t: float, *msgs: can.Message) -> None:
        clock.at(t)
        for msg in msgs:
            raw.send(msg)
        node.poll(0)

    at(0.01, bus_off)
    assert not board.of("bus_lost")  # within the grace: not yet
    assert node.lost_buses[VEHICLE].startswith("bus-off")
    at(0.01 + 0.9 * BUS_OFF_GRACE_S)
    assert not board.of("bus_lost")
    at(0.01 + 1.1 * BUS_OFF_GRACE_S)  # past the grace: told at this poll
    assert board.of("bus_lost") == [
        ("bus_lost", VEHICLE, pytest.approx(0.01 + 1.1 * BUS_OFF_GRACE_S))
    ]
    at(0.5, bus_off)  # still off: told once
    assert len(board.of("bus_lost")) == 1
    at(0.6, VEH.encode("TORQUE_CMD", VEH.defaults("TORQUE_CMD")))
    # Back before the frame that shows it reaches the board.
    assert [c[:2] for c in board.calls[-2:]] == [("bus_back", VEHICLE), ("frame", "TORQUE_CMD")]
    at(0.7, bus_off)
    at(0.8, restarted)
    assert len(board.of("bus_back")) == 2 and node.lost_buses == {}
    at(1.0, bus_off)
    at(1.99)
    assert not node.stop_requested
    at(2.01)
    assert node.stop_requested and node.failure is not None
    assert node.failure.kind == "bus-off" and node.stats.bus_losses == {VEHICLE: 3}
    node.stop_node()


def test_a_bus_off_back_within_the_grace_is_never_told_to_the_board(
    channel: str, raw: VirtualBus
) -> None:
    clock = FakeClock()
    board = Probe(node="MASTER")
    node = controller_node(board, channel, clock)
    node.start()
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    restarted = can.Message(arbitration_id=0x100, is_error_frame=True, data=bytes(8))
    clock.at(0.1)
    raw.send(bus_off)
    node.poll(0)
    clock.at(0.1 + 0.9 * BUS_OFF_GRACE_S)
    raw.send(restarted)
    node.poll(0)
    clock.at(0.2)
    node.poll(0)
    assert not board.of("bus_lost") and not board.of("bus_back")
    assert node.lost_buses == {} and node.stats.brief_bus_offs == {VEHICLE: 1}
    assert node.stats.bus_losses == {}
    node.stop_node()


def test_sends_failing_for_a_while_lose_the_bus_but_never_stop_the_node(
    channel: str, raw: VirtualBus
) -> None:
    board = Probe(node="MASTER", task_periods={"cmd": 0.01})
    board.task_handlers["cmd"] = lambda now: [torque_cmd(1.0)]
    bus = FailingBus(channel=channel)
    clock = FakeClock()
    node = Node(board, {VEHICLE: bus}, Mode.REALTIME, heartbeat_period_s=None, clock=clock)
    node.start()
    for k in range(1, 11):  # failing from 0.01 s: 0.09 s of failures, not yet lost
        clock.at(0.01 * k)
        node.poll(0)
    assert not board.of("bus_lost")
    clock.at(0.11)
    node.poll(0)
    assert board.of("bus_lost") == [("bus_lost", VEHICLE, pytest.approx(0.11))]
    assert node.lost_buses[VEHICLE].startswith("no-ack: 11 sends failed in 0.10 s")
    for k in range(12, 500, 7):  # seconds more of it: a board alone waits, it does not stop
        clock.at(0.01 * k)
        node.poll(0)
    assert not node.stop_requested and node.failure is None
    bus.failing = False
    clock.at(5.0)
    node.poll(0)
    assert board.of("bus_back") == [("bus_back", VEHICLE, pytest.approx(5.0))]
    assert node.lost_buses == {} and node.stats.frames_tx["TORQUE_CMD"] == 1
    assert sniff(raw, VEH)[0][0] == "TORQUE_CMD"
    node.stop_node()


# -- the in-process bus ---------------------------------------------------------------------


def test_inproc_bus_hands_one_read_only_frame_to_every_receiver(channel: str) -> None:
    sender, a, b = (InProcBus(channel=channel) for _ in range(3))
    echo = InProcBus(channel=channel, receive_own_messages=True)
    other = InProcBus(channel=f"{channel}-other")
    try:
        sent = VEH.encode("TORQUE_CMD", {**VEH.defaults("TORQUE_CMD"), "TORQUE_L": 2.5})
        sender.send(sent)
        got_a, got_b = a.recv(0), b.recv(0)
        assert got_a is got_b  # one object for every receiver: no copy per receiver
        assert got_a is not None and got_a.is_rx and got_a.channel == channel
        assert bytes(got_a.data) == bytes(sent.data) and isinstance(got_a.data, bytes)
        with pytest.raises(AttributeError, match="read-only"):
            got_a.timestamp = 0.0
        private = copy.copy(got_a)
        private.data[0] ^= 0xFF  # a private copy is writable and changes nobody else's
        assert bytes(got_a.data) == bytes(sent.data)
        assert echo.recv(0) is got_a
        assert sender.recv(0) is None and other.recv(0) is None  # not to itself, nor away
        echo.send(sent)  # its own frame back, as its own copy marked as sent
        own = echo.recv(0)
        assert own is not None and not own.is_rx and own is not sender.recv(0)
    finally:
        for bus in (sender, a, b, echo, other):
            bus.shutdown()
    with pytest.raises(can.CanOperationError, match="shut down"):
        sender.send(sent)


def test_inproc_bus_filters_when_the_frame_is_sent(channel: str) -> None:
    sender = InProcBus(channel=channel)
    exact = InProcBus(
        channel=channel, can_filters=[{"can_id": 0x110, "can_mask": 0x7FF, "extended": False}]
    )
    masked = InProcBus(channel=channel, can_filters=[{"can_id": 0x700, "can_mask": 0x700}])
    try:
        inject(sender, VEH, "TORQUE_CMD")  # 0x110
        inject(sender, VEH, "HEARTBEAT_MASTER", NMT_STATE=5)  # 0x701
        assert [m.arbitration_id for m in iter(exact.receiver(), None)] == [0x110]
        assert [m.arbitration_id for m in iter(masked.receiver(), None)] == [0x701]
        assert len(exact.queue) == len(masked.queue) == 0  # rejected ones were never queued
    finally:
        for bus in (sender, exact, masked):
            bus.shutdown()


def test_inproc_bus_wakes_a_receiver_in_another_thread(channel: str) -> None:
    receiver, sender = InProcBus(channel=channel), InProcBus(channel=channel)
    try:
        assert receiver.recv(0.02) is None  # nothing: the wait times out
        timer = threading.Timer(0.05, inject, (sender, VEH, "HEARTBEAT_MASTER"))
        start = time.monotonic()
        timer.start()
        msg = receiver.recv(5.0)
        assert msg is not None and msg.arbitration_id == 0x701
        assert time.monotonic() - start < 2.0  # woken by the send, not by the timeout
        timer.join()
        stamps = []
        for _ in range(50):  # strictly increasing, so a sort by time stamp is send order
            inject(sender, VEH, "HEARTBEAT_MASTER")
            stamps.append(receiver.recv(0).timestamp)
        assert stamps == sorted(set(stamps))
    finally:
        receiver.shutdown()
        sender.shutdown()


def test_a_node_on_the_inproc_bus_programs_its_acceptance_filters(channel: str) -> None:
    board = Probe(node="WHEEL_L")
    raw = InProcBus(channel=channel)
    node = Node(
        board, {VEHICLE: InProcBus(channel=channel)}, Mode.REALTIME, heartbeat_period_s=None
    )
    try:
        node.start()
        inject(raw, VEH, "TORQUE_CMD")  # the wheel receives it
        inject(raw, VEH, "HMI_STATUS")  # for the master only: never queued at the wheel
        assert node.poll(0) == 1
        assert [rx.frame.name for rx in board.received] == ["TORQUE_CMD"]
        assert node.stats.ignored_foreign == 0
    finally:
        node.stop_node()
        raw.shutdown()
