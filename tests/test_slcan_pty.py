"""The SLCAN adapter emulated on a pty, driven by python-can's own ``slcan`` interface.

Each test bridges the adapter to a python-can ``virtual`` bus with its own channel name and
talks to that bus through a second ``virtual`` bus (the "rest of the vehicle"). The tests
that use python-can's ``slcan`` interface need pyserial; those that speak LAWICEL on the
raw pty do not.
"""

from __future__ import annotations

import importlib.util
import os
import select
import time
import tty
import uuid
from collections.abc import Iterator

import can
import pytest
from conftest import wait_for

import can_db
from can_db.codec import Codec
from escooter.slcan_pty import SlcanPty, format_frame, parse_frame

needs_serial = pytest.mark.skipif(
    importlib.util.find_spec("serial") is None,
    reason="python-can's slcan interface needs pyserial (python-can[serial])",
)


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(backend the adapter is wired to, peer on the same virtual bus)."""
    channel = f"slcan-{uuid.uuid4().hex}"
    backend = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    yield backend, peer
    backend.shutdown()
    peer.shutdown()


@pytest.fixture
def pty(buses: tuple[can.BusABC, can.BusABC]) -> Iterator[SlcanPty]:
    with SlcanPty(buses[0]) as adapter:
        yield adapter


def open_slcan(pty: SlcanPty, bitrate: int = 1_000_000) -> can.BusABC:
    bus = can.Bus(interface="slcan", channel=pty.device, bitrate=bitrate, sleep_after_open=0)
    # The adapter answers in order: once V is answered, python-can's init is done.
    assert bus.get_version(1) == (10, 13)
    assert pty.is_open
    return bus


class RawHost:
    """The host end of the pty without pyserial: one LAWICEL command, one answer."""

    def __init__(self, device: str) -> None:
        self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)

    def ask(self, command: str, timeout: float = 1.0) -> bytes:
        os.write(self.fd, command.encode() + b"\r")
        return self.read_line(timeout)

    def read_line(self, timeout: float = 1.0) -> bytes:
        answer = b""
        while not answer.endswith((b"\r", b"\a")):
            ready, _, _ = select.select([self.fd], [], [], timeout)
            assert ready, f"no answer, got {answer!r} so far"
            answer += os.read(self.fd, 1)
        return answer

    def close(self) -> None:
        os.close(self.fd)


def test_frame_lines_round_trip() -> None:
    for msg in (
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\xab"),
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x42, is_extended_id=False, is_remote_frame=True, dlc=3),
    ):
        back = parse_frame(format_frame(msg)[:-1].decode())
        assert back.equals(msg, timestamp_delta=None)
    one = can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\xbe")
    assert format_frame(one, timestamp_ms=5) == b"t0101BE0005\r"
    for bad in ("t12", "t1232AB", "t8000", "T200000000", "t1239" + "00" * 9, "r1230AB"):
        with pytest.raises(ValueError):
            parse_frame(bad)


def test_lawicel_commands_on_the_raw_pty(pty: SlcanPty, buses) -> None:
    _, peer = buses
    host = RawHost(pty.device)
    try:
        assert host.ask("t1230") == b"\a"  # closed: frames are refused
        assert host.ask("O") == b"\a"  # no bitrate yet
        assert host.ask("F") == b"\a"
        assert host.ask("V") == b"V1013\r"
        assert host.ask("N") == b"NES01\r"
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x09"))
        assert wait_for(lambda: pty.stats.dropped_closed == 1)  # not written while closed
        assert host.ask("S9") == b"\r" and pty.bitrate == 83_300
        assert host.ask("S6") == b"\r" and pty.bitrate == 500_000
        assert host.ask("SX") == b"\a"
        assert host.ask("O") == b"\r"
        assert host.ask("S8") == b"\a"  # no bitrate change while open
        assert host.ask("t1230") == b"z\r"
        assert host.ask("T1ABCDEF02BEEF") == b"Z\r"
        assert host.ask("t12") == b"\a"  # malformed
        assert host.ask("F") == b"F00\r"
        assert host.ask("d1230") == b"\a"  # CAN FD is not supported
        first, second = peer.recv(1), peer.recv(1)
        assert (first.arbitration_id, first.dlc, first.is_extended_id) == (0x123, 0, False)
        assert (second.arbitration_id, bytes(second.data), second.is_extended_id) == (
            0x1ABCDEF0,
            b"\xbe\xef",
            True,
        )
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x09\x08"))
        assert host.read_line() == b"t32120908\r"
        assert host.ask("C") == b"\r" and not pty.is_open
        assert pty.stats.to_backend == 2
        assert wait_for(lambda: pty.stats.to_host == 1)  # counted just after the write
        assert pty.stats.refused == 7
    finally:
        host.close()


def test_no_ack_and_bitrate_mismatch_set_error_flags(buses) -> None:
    backend, peer = buses
    with SlcanPty(backend, bus_bitrate=500_000) as pty:
        host = RawHost(pty.device)
        try:
            assert host.ask("S8") == b"\r" and host.ask("O") == b"\r"
            assert host.ask("t1000") == b"z\r"  # queued in the adapter, never ACKed
            assert host.ask("F") == b"FA4\r" and host.ask("F") == b"F00\r"
            assert host.ask("C") == b"\r" and host.ask("S6") == b"\r" and host.ask("O") == b"\r"
            pty.no_ack = True
            assert host.ask("t1000") == b"z\r"
            assert host.ask("F") == b"FA4\r"
            pty.no_ack = False
            assert host.ask("t1001AA") == b"z\r"
            assert host.ask("F") == b"F00\r"
        finally:
            host.close()
        assert pty.stats.dropped_no_ack == 2 and pty.stats.to_backend == 1
    msg = peer.recv(1)
    assert msg.arbitration_id == 0x100 and bytes(msg.data) == b"\xaa"
    assert peer.recv(0.05) is None


def test_host_that_does_not_read_overruns_instead_of_blocking(pty: SlcanPty, buses) -> None:
    _, peer = buses
    host = RawHost(pty.device)
    try:
        assert host.ask("S8") == b"\r" and host.ask("O") == b"\r"
        frame = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8))
        sent = 0
        while pty.stats.dropped_overrun == 0:
            peer.send(frame)
            sent += 1
            assert sent < 100_000
            if sent % 100 == 0:
                time.sleep(0.001)
        assert wait_for(lambda: pty.stats.to_host + pty.stats.dropped_overrun == sent, timeout=5)
        assert pty.stats.to_host > 0
        assert host.read_line() == b"t7FF80000000000000000\r"  # whole lines, none torn
    finally:
        host.close()


@needs_serial
def test_slcan_bus_frames_reach_the_backend(pty: SlcanPty, buses) -> None:
    _, peer = buses
    bus = open_slcan(pty)
    try:
        # python-can's init: C, S8, "" (no FD data rate), O, then O again (answered BELL).
        assert pty.bitrate == 1_000_000 and pty.stats.refused == 1
        assert bus.get_serial_number(1) == "ES01"
        sent = [
            can.Message(arbitration_id=0x110, is_extended_id=False, data=b"\x01\x02\x03"),
            can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=bytes(range(8))),
            can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
            can.Message(arbitration_id=0x7E0, is_extended_id=False, is_remote_frame=True, dlc=8),
        ]
        for msg in sent:
            bus.send(msg)
        for msg in sent:
            got = peer.recv(1)
            assert got is not None
            assert got.equals(msg, timestamp_delta=None, check_channel=False), (got, msg)
        assert wait_for(lambda: pty.stats.to_backend == len(sent))  # counted just after the send
    finally:
        bus.shutdown()


@needs_serial
def test_backend_frames_reach_the_slcan_bus(pty: SlcanPty, buses) -> None:
    _, peer = buses
    bus = open_slcan(pty, bitrate=500_000)
    try:
        assert pty.bitrate == 500_000
        sent = [
            can.Message(arbitration_id=0x120, is_extended_id=False, data=b"\xde\xad\xbe\xef"),
            can.Message(arbitration_id=0x18DAF110, is_extended_id=True, data=b"\x02\x10"),
            can.Message(arbitration_id=0x7DF, is_extended_id=False, is_remote_frame=True, dlc=2),
        ]
        for msg in sent:
            peer.send(msg)
        for msg in sent:
            got = bus.recv(1)
            while got is not None and got.arbitration_id != msg.arbitration_id:
                got = bus.recv(1)  # never: the acks (\r, \a) are swallowed by recv
            assert got is not None
            assert got.equals(msg, timestamp_delta=None, check_channel=False), (got, msg)
        assert wait_for(lambda: pty.stats.to_host == len(sent))  # counted just after the write
    finally:
        bus.shutdown()


@needs_serial
def test_unplug_makes_the_slcan_bus_fail(pty: SlcanPty) -> None:
    bus = open_slcan(pty)
    pty.unplug()
    # pyserial reads EIO from the hung-up pty; python-can wraps it in CanOperationError.
    with pytest.raises(can.CanOperationError):
        bus.recv(0.1)
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=b"\x00"))
    assert not os.path.exists(pty.device)  # as /dev/ttyACM0 disappears
    with pytest.raises(can.CanOperationError):
        bus.shutdown()  # it writes C first
    with pytest.raises(can.CanInitializationError):
        can.Bus(interface="slcan", channel=pty.device, bitrate=1_000_000, sleep_after_open=0)


@needs_serial
def test_torque_cmd_crosses_the_adapter_intact(pty: SlcanPty, buses) -> None:
    _, peer = buses
    codec = Codec(can_db.load_vehicle())
    bus = open_slcan(pty)
    try:
        values = {"TORQUE_L": 12.34, "TORQUE_R": -5.67, "MODE": 1, "TORQUE_CMD_COUNTER": 7}
        bus.send(codec.encode("TORQUE_CMD", values))
        got = peer.recv(1)
        assert got is not None
        decoded = codec.decode_checked(got)
        assert decoded is not None
        name, signals, fault = decoded
        assert (name, fault) == ("TORQUE_CMD", None)
        assert signals["TORQUE_L"] == pytest.approx(12.34)
        assert signals["TORQUE_R"] == pytest.approx(-5.67)
        assert (signals["MODE"], signals["TORQUE_CMD_COUNTER"]) == (1, 7)
        # And back: the wheel's view of the master through the same adapter.
        peer.send(got)
        back = bus.recv(1)
        assert back is not None and codec.decode_checked(back)[2] is None
    finally:
        bus.shutdown()


def test_bus_off_refuses_host_frames_and_writes_none(pty: SlcanPty, buses) -> None:
    _, peer = buses
    host = RawHost(pty.device)
    try:
        assert host.ask("S8") == b"\r" and host.ask("O") == b"\r"
        pty.bus_off = True
        assert host.ask("t1000") == b"\a"  # nothing to send with: BELL, not z
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01"))
        assert wait_for(lambda: pty.stats.dropped_bus_off == 2)
        assert host.ask("F") == b"FA4\r"
        pty.bus_off = False  # the controller's restart
        assert host.ask("F") == b"F00\r"
        peer.send(can.Message(arbitration_id=0x322, is_extended_id=False, data=b"\x02"))
        assert host.read_line() == b"t322102\r"  # the one from before the restart is gone
        assert host.ask("t1001AA") == b"z\r"
    finally:
        host.close()
    assert peer.recv(1).arbitration_id == 0x100
    assert pty.stats.to_backend == 1


@needs_serial
def test_replug_brings_the_adapter_back_behind_the_same_link(buses, tmp_path) -> None:
    backend, peer = buses
    link = tmp_path / "ttyCAN0"
    first = SlcanPty(backend, link=link)
    second = None
    try:
        assert os.readlink(link) == first.device
        bus = can.Bus(interface="slcan", channel=str(link), bitrate=1_000_000, sleep_after_open=0)
        first.unplug()
        assert not os.path.lexists(link)  # as udev removes /dev/serial/by-id/...
        with pytest.raises(can.CanOperationError):
            bus.recv(0.1)
        with pytest.raises(can.CanOperationError):
            bus.shutdown()
        second = first.replug()
        assert os.readlink(link) == second.device and second.bitrate is None
        assert first.unplugged and not second.unplugged
        bus = can.Bus(interface="slcan", channel=str(link), bitrate=500_000, sleep_after_open=0)
        try:
            assert bus.get_version(1) == (10, 13)
            bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
            assert peer.recv(1).arbitration_id == 0x123
            peer.send(can.Message(arbitration_id=0x124, is_extended_id=False, data=b"\x02"))
            got = bus.recv(1)
            assert got is not None and got.arbitration_id == 0x124
        finally:
            bus.shutdown()
    finally:
        first.close()
        if second is not None:
            second.close()
    assert not os.path.lexists(link)  # closed: the link goes with it


def test_a_link_path_that_is_no_symlink_is_refused(buses, tmp_path) -> None:
    taken = tmp_path / "ttyCAN0"
    taken.write_text("not a device")
    with pytest.raises(FileExistsError, match="is no symlink"):
        SlcanPty(buses[0], link=taken)


@needs_serial
def test_python_can_slcan_sees_no_ack_and_bus_off_as_silence(pty: SlcanPty, buses) -> None:
    """What a node can know through python-can's slcan: no exception, no error frame, no
    status; only the frames that do not come (its watchdogs and heartbeat consumers)."""
    _, peer = buses
    bus = open_slcan(pty)
    try:
        frame = can.Message(arbitration_id=0x121, is_extended_id=False, data=b"\x01")
        pty.no_ack = True
        bus.send(frame)  # answered z, which python-can does not read
        assert peer.recv(0.1) is None
        pty.no_ack, pty.bus_off = False, True
        bus.send(frame)  # answered BELL, which it does not read either
        peer.send(frame)
        assert bus.recv(0.1) is None and peer.recv(0.05) is None
        assert (pty.stats.dropped_no_ack, pty.stats.dropped_bus_off) == (1, 2)
        assert not hasattr(bus, "get_status")
    finally:
        bus.shutdown()
