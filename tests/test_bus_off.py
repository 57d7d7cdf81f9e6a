"""Bus-off is local: a controller's state comes from its own transport, never from another
sender's error frame.

First the attack as a keyless sender on the loopback fallback makes it: one error frame
with the bus-off class (ID 0x040) from a bus object of its own, to the boards as
`escooter node` builds them. It must reach no board's `on_bus_lost`, be counted, logged
with its classes, and keep them in the recorder's candump log. Then the fault injection of
the transport's own bus-off (`LoopbackMulticastBus.set_bus_off`): back within the grace
(the wheels' command timeout) it is never told to the board; past it, it is. Then which
buses' error frames are their own controller's (`error_frame_is_own`), and a lock-step ride
with another sender's bus-off error frames in it that rides exactly as without them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus
from conftest import unique_channel

from escooter.bench import make_boards, run_lockstep
from escooter.recorder import Recorder, candump_line
from firmware.boards.base import IO, VEHICLE, Board, Frame
from firmware.runtime import bus as bus_module
from firmware.runtime.bus import BusSpec, error_frame_is_own, open_bus
from firmware.runtime.can_errors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from firmware.runtime.clock import Mode
from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import IO_GROUP, VEHICLE_GROUP, LoopbackMulticastBus, free_ports
from firmware.runtime.node import Node
from firmware.runtime.scheduler import LockstepScheduler, inproc_buses
from firmware.runtime.supervision import BUS_OFF_GRACE_S
from plant.scenario import builtin, with_overrides

BUS_OFF = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def spy_bus_lost(board: Board) -> list[tuple[str, float]]:
    """The board's `on_bus_lost` calls, recorded; the board still answers them."""
    calls: list[tuple[str, float]] = []
    answer = board.on_bus_lost

    def on_bus_lost(bus: str, now: float) -> list[Frame]:
        calls.append((bus, now))
        return answer(bus, now)

    board.on_bus_lost = on_bus_lost  # type: ignore[method-assign]
    return calls


@pytest.fixture
def ports() -> tuple[int, int]:
    return free_ports(2)


def loopback(port: int, group: str = VEHICLE_GROUP) -> BusSpec:
    return BusSpec("loopback", group, options={"port": port})


# -- the attack: another sender's error frame ------------------------------------------------


@pytest.fixture
def boards_on_loopback(
    ports: tuple[int, int], tmp_path: Path
) -> Iterator[tuple[list[Node], dict[str, list], Recorder]]:
    """Master, standby, both wheels and the HMI as real-time nodes on a private loopback
    bus pair, the recorder of `escooter run` on it."""
    vehicle, io = loopback(ports[0]), loopback(ports[1], IO_GROUP)
    boards = make_boards(builtin("ride"), Mode.REALTIME)
    chosen = [boards.master, boards.master_standby, boards.wheel_left, boards.wheel_right]
    chosen.append(boards.hmi)
    lost = {board.node: spy_bus_lost(board) for board in chosen if board is not None}
    recorder = Recorder({VEHICLE: vehicle, IO: io}, tmp_path)
    recorder.start()
    nodes = [
        Node(board, {VEHICLE: open_bus(vehicle, VEHICLE), IO: open_bus(io, IO)}, Mode.REALTIME)
        for board in chosen
        if board is not None
    ]
    for node in nodes:
        node.start()
    try:
        yield nodes, lost, recorder
    finally:
        for node in nodes:
            node.stop_node()
        recorder.close()


def poll_until(nodes: list[Node], done, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for node in nodes:
            node.poll(0.001)
        if done():
            return True
    return bool(done())


def test_another_processs_bus_off_error_frame_reaches_no_board(
    boards_on_loopback, ports: tuple[int, int], caplog: pytest.LogCaptureFixture
) -> None:
    nodes, lost, recorder = boards_on_loopback
    poll_until(nodes, lambda: False, 0.2)  # boot-ups out, every node settled
    caplog.set_level(logging.WARNING, logger="firmware.runtime.node")
    # The attacker: a bus object of its own on the same group and port, no key, no help.
    with can.Bus(interface="loopback", channel=VEHICLE_GROUP, port=ports[0]) as attacker:
        attacker.send(can.Message(is_error_frame=True, arbitration_id=0x040, data=bytes(8), dlc=8))
        assert poll_until(nodes, lambda: all(n.stats.error_frames == 1 for n in nodes))
        poll_until(nodes, lambda: False, 5 * BUS_OFF_GRACE_S)  # past any grace
    assert lost == {name: [] for name in lost}  # no board was told of a lost bus
    for node in nodes:
        assert node.lost_buses == {} and node.failure is None, node
        assert node.stats.remote_error_frames == 1 and node.stats.bus_losses == {}, node
        assert node.buses[VEHICLE].stats.remote_error_frames == 1
    lines = [r.getMessage() for r in caplog.records if "error frame" in r.getMessage()]
    for node in nodes:
        assert any(
            line.startswith(f"{node}: error frame from another sender on the vehicle bus")
            and "ID 0x040: bus-off" in line
            for line in lines
        ), lines
    recorder.close()  # drains what is queued, then the log is whole
    assert recorder.recording.error_frames == {VEHICLE: 1}
    log_lines = (recorder.paths[VEHICLE]).read_text().splitlines()
    errors = [line for line in log_lines if " 20000" in line]
    assert len(errors) == 1 and errors[0].endswith(" vcan0 20000040#0000000000000000"), errors


def test_a_flood_of_remote_error_frames_is_logged_once_with_its_count(
    ports: tuple[int, int], caplog: pytest.LogCaptureFixture
) -> None:
    from firmware.boards.hmi import HmiBoard

    board = HmiBoard()
    lost = spy_bus_lost(board)
    node = Node(board, {VEHICLE: open_bus(loopback(ports[0]), VEHICLE)}, Mode.REALTIME)
    node.start()
    caplog.set_level(logging.WARNING, logger="firmware.runtime.node")
    try:
        with LoopbackMulticastBus(VEHICLE_GROUP, port=ports[0]) as attacker:
            for _ in range(50):
                attacker.send(BUS_OFF)
            assert poll_until([node], lambda: node.stats.remote_error_frames == 50)
    finally:
        node.stop_node()
    assert lost == []
    lines = [r.getMessage() for r in caplog.records if "another sender" in r.getMessage()]
    assert len(lines) == 1 and "1 such in all" in lines[0], lines


# -- the transport's own bus-off (fault injection) -------------------------------------------


@pytest.fixture
def injected(ports: tuple[int, int]) -> Iterator[tuple[Node, Board, FakeClock, list]]:
    """An HMI node on a loopback bus, its clock the test's."""
    from firmware.boards.hmi import HmiBoard

    clock = FakeClock()
    board = HmiBoard()
    lost = spy_bus_lost(board)
    node = Node(
        board,
        {VEHICLE: open_bus(loopback(ports[0]), VEHICLE)},
        Mode.REALTIME,
        heartbeat_period_s=None,
        clock=clock,
    )
    node.start()
    yield node, board, clock, lost
    node.stop_node()


def step(node: Node, clock: FakeClock, to_s: float) -> None:
    clock.t = 1000.0 + to_s
    node.poll(0)


def test_an_own_bus_off_back_within_the_grace_never_reaches_the_board(injected) -> None:
    node, _, clock, lost = injected
    bus = node.buses[VEHICLE]
    assert isinstance(bus, LoopbackMulticastBus)
    bus.set_bus_off(True)
    step(node, clock, 0.010)
    assert node.lost_buses[VEHICLE].startswith("bus-off") and lost == []
    step(node, clock, 0.010 + 0.9 * BUS_OFF_GRACE_S)
    bus.set_bus_off(False)  # the driver's restart, within the grace
    step(node, clock, 0.010 + 0.95 * BUS_OFF_GRACE_S)
    step(node, clock, 1.0)
    assert lost == [] and node.lost_buses == {}
    assert node.stats.brief_bus_offs == {VEHICLE: 1} and node.stats.bus_losses == {}
    assert node.stats.remote_error_frames == 0 and node.stats.error_frames == 2


def test_an_own_bus_off_past_the_grace_reaches_the_board(injected) -> None:
    node, _, clock, lost = injected
    bus = node.buses[VEHICLE]
    bus.set_bus_off(True)
    step(node, clock, 0.010)
    step(node, clock, 0.010 + 0.9 * BUS_OFF_GRACE_S)
    assert lost == []
    step(node, clock, 0.010 + 1.1 * BUS_OFF_GRACE_S)
    assert lost == [(VEHICLE, pytest.approx(0.010 + 1.1 * BUS_OFF_GRACE_S))]
    bus.set_bus_off(False)
    step(node, clock, 0.1)
    assert node.lost_buses == {} and node.stats.bus_losses == {VEHICLE: 1}


def test_a_bus_off_loopback_controller_neither_sends_nor_receives(ports) -> None:
    with (
        LoopbackMulticastBus(VEHICLE_GROUP, port=ports[0]) as a,
        LoopbackMulticastBus(VEHICLE_GROUP, port=ports[0]) as b,
    ):
        a.set_bus_off(True)
        own = a.recv(1.0)
        assert own is not None and own.is_error_frame and own.arbitration_id == CAN_ERR_BUSOFF
        assert error_frame_is_own(a, own)
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False))
        b.send(can.Message(arbitration_id=0x124, is_extended_id=False))
        assert b.recv(0.2) is None and a.recv(0.2) is None
        assert a.stats.dropped_bus_off == 2
        a.set_bus_off(False)
        restarted = a.recv(1.0)
        assert restarted is not None and restarted.arbitration_id == CAN_ERR_RESTARTED
        assert error_frame_is_own(a, restarted)
        b.send(can.Message(arbitration_id=0x125, is_extended_id=False))
        assert a.recv(1.0).arbitration_id == 0x125


# -- whose error frames: one place -----------------------------------------------------------


def test_only_a_controllers_own_error_frames_are_its_own(ports, tmp_path, monkeypatch) -> None:
    with (
        LoopbackMulticastBus(VEHICLE_GROUP, port=ports[0]) as a,
        LoopbackMulticastBus(VEHICLE_GROUP, port=ports[0]) as b,
    ):
        b.send(BUS_OFF)  # over the wire: b's frame, no state of a's controller
        remote = a.recv(1.0)
        assert remote is not None and remote.is_error_frame
        assert not error_frame_is_own(a, remote)
    channel = unique_channel()
    with VirtualBus(channel=channel) as virtual:
        assert not error_frame_is_own(virtual, BUS_OFF)
    inproc = InProcBus(channel=channel)
    assert not error_frame_is_own(inproc, BUS_OFF)
    inproc.shutdown()

    # SocketCAN: the driver's own when a device is behind the link, not on vcan.
    class FakeSocketcan:
        def __init__(self, channel: str) -> None:
            self.channel = channel

    FakeSocketcan.__module__ = "can.interfaces.socketcan.socketcan"
    (tmp_path / "can0" / "device").mkdir(parents=True)
    (tmp_path / "vcan0").mkdir()
    monkeypatch.setattr(bus_module, "_SYS_NET", str(tmp_path))
    bus_module._socketcan_has_controller.cache_clear()
    try:
        assert error_frame_is_own(FakeSocketcan("can0"), BUS_OFF)  # type: ignore[arg-type]
        assert not error_frame_is_own(FakeSocketcan("vcan0"), BUS_OFF)  # type: ignore[arg-type]
    finally:
        bus_module._socketcan_has_controller.cache_clear()


def test_the_log_keeps_an_error_frames_classes_and_data() -> None:
    msg = can.Message(
        timestamp=1.5, arbitration_id=0x044, is_error_frame=True, data=bytes([0, 0x10] + [0] * 6)
    )
    assert candump_line(msg, "vcan0") == "(1.500000) vcan0 20000044#0010000000000000\n"


# -- a lock-step ride with another sender's bus-off error frames in it ---------------------

RIDE_S = 3.0
ATTACK_TICKS = range(300, 400, 10)  # t = 1.5 s on, balancing, one every 50 ms


def test_a_ride_with_remote_bus_off_error_frames_rides_as_without() -> None:
    scenario = with_overrides(builtin("ride"), duration_s=RIDE_S)
    reference, _, _ = run_lockstep(scenario)
    boards = make_boards(scenario, Mode.LOCKSTEP)
    buses = inproc_buses()
    lost = {board.node: spy_bus_lost(board) for board in boards.in_order()}
    nodes = [Node(board, buses(), Mode.LOCKSTEP) for board in boards.in_order()]
    attacker = buses([VEHICLE])[VEHICLE]
    scheduler = LockstepScheduler(nodes)
    scheduler.start()
    plant = boards.plant
    sent = 0
    while not plant.finished:
        if plant.tick in ATTACK_TICKS and sent < len(ATTACK_TICKS):
            attacker.send(BUS_OFF)
            sent += 1
            target = plant.tick + 1
            while plant.tick < target and not plant.finished:
                assert scheduler.step() > 0, f"stalled at tick {plant.tick}"
            continue
        assert scheduler.step() > 0, f"stalled at tick {plant.tick}"
    scheduler.stop()
    attacker.shutdown()
    assert sent == len(ATTACK_TICKS)
    assert not plant.plant.fell
    assert lost == {name: [] for name in lost}
    for node in nodes:
        if node.board.node != "PLANT":
            assert node.stats.remote_error_frames == sent, node
    # The error frames changed nothing: float for float the ride without them.
    assert len(plant.trajectory) > 0 and plant.trajectory.rows == reference.rows


# -- a real-time ride, every board a process, another process's bus-off error frames ------

REALTIME_RIDE_S = 6.0
REMOTE_BUS_OFFS = 10  # one every 50 ms, from 0.3 s after the ride balances
RUNNERS = ("master", "wheel_left", "wheel_right", "hmi")


@pytest.mark.slow
def test_a_realtime_ride_does_not_fall_for_another_processs_bus_off(tmp_path: Path) -> None:
    """`escooter run` on the loopback fallback, as the issue's probe was made: the boards
    keep balancing, none is told of a lost bus, each counts the frames as another
    sender's, and the vehicle log keeps them as error frames with their classes."""
    import json
    import os
    import subprocess
    import sys

    import can_db
    from can_db.codec import Codec
    from escooter.host_steal import stalls_past_watchdog

    root = Path(__file__).resolve().parents[1]
    log_dir = tmp_path / "run"
    vehicle_port, io_port = free_ports(2)
    group = "239.74.67.93"
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config")}
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(REALTIME_RIDE_S), "--log-dir", str(log_dir), "--json",
         "--vehicle", f"loopback:{group},port={vehicle_port}",
         "--io", f"loopback:239.74.67.94,port={io_port}"],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    attacker = LoopbackMulticastBus(channel=group, port=vehicle_port)
    sent_at: list[float] = []
    try:
        plain = Codec(can_db.load_vehicle())
        end = time.monotonic() + 120  # five processes start slowly on a loaded machine
        balancing = 0
        while balancing < 10 and run.poll() is None:
            assert time.monotonic() < end, "the ride never got to BALANCING"
            msg = attacker.recv(0.05)
            if msg is not None and plain.name_of(msg) == "MASTER_STATUS":
                decoded = plain.decode(msg)
                balancing += decoded is not None and decoded[1]["STATE"] == 2
        assert balancing >= 10, "the ride ended before it balanced"
        time.sleep(0.3)
        for _ in range(REMOTE_BUS_OFFS):
            sent_at.append(time.time())
            attacker.send(BUS_OFF)
            time.sleep(0.05)
        out, err = run.communicate(timeout=120)
    finally:
        attacker.shutdown()
        if run.poll() is None:
            run.kill()
            run.wait()
    metrics = json.loads(out)
    if run.returncode != 0 and stalls_past_watchdog(metrics):
        pytest.skip(f"the host stopped a CPU past the wheels' command timeout: {metrics}")
    assert run.returncode == 0, err.decode()[-3000:]
    for runner in RUNNERS:
        stats = json.loads((log_dir / f"{runner}.json").read_text())["stats"]
        assert stats["bus_losses"] == {}, (runner, stats["bus_losses"])
        assert stats["remote_error_frames"] == REMOTE_BUS_OFFS, (runner, stats)
    errors = [
        line for line in (log_dir / "vehicle.log").read_text().splitlines() if " 20000" in line
    ]
    assert len(errors) == REMOTE_BUS_OFFS and all(
        line.endswith(" vcan0 20000040#0000000000000000") for line in errors
    ), errors
