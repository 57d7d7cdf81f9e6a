"""Bus SPECs, bus resolution and opening, and the loopback-pinned multicast fallback.

Every loopback bus here runs on its own random free port (and a test group), so parallel
test runs do not hear each other, and no frame leaves the host (checked below).
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import select
import socket
import subprocess
import sys
import textwrap
import threading
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from firmware.runtime.bus import (
    BusOpenError,
    BusSpec,
    SpecError,
    open_bus,
    parse_spec,
    resolve_spec,
    sniff_hint,
    socketcan_problem,
)
from firmware.runtime.loopback import (
    IO_GROUP,
    MAX_BURST_FRAMES,
    VEHICLE_GROUP,
    LoopbackMulticastBus,
    free_ports,
)

TEST_GROUP = "239.74.67.250"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def port() -> int:
    return free_ports()[0]


@pytest.fixture
def pair(port: int) -> Iterator[tuple[LoopbackMulticastBus, LoopbackMulticastBus]]:
    sender = LoopbackMulticastBus(TEST_GROUP, port=port)
    receiver = LoopbackMulticastBus(TEST_GROUP, port=port)
    yield sender, receiver
    sender.shutdown()
    receiver.shutdown()


@pytest.fixture
def no_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No CAN_* variables; returns a config file path that does not exist yet."""
    for name in list(os.environ):
        if name.startswith("CAN_"):
            monkeypatch.delenv(name)
    return tmp_path / "can.ini"


# --- SPEC syntax ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("socketcan:can0@1000000", BusSpec("socketcan", "can0", 1_000_000)),
        ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
        (
            "slcan:/dev/ttyACM0@1000000,ttyBaudrate=115200",
            BusSpec("slcan", "/dev/ttyACM0", 1_000_000, {"ttyBaudrate": 115200}),
        ),
        ("pcan:PCAN_USBBUS1@1000000", BusSpec("pcan", "PCAN_USBBUS1", 1_000_000)),
        ("kvaser:0@500000", BusSpec("kvaser", "0", 500_000)),
        ("virtual:vehicle", BusSpec("virtual", "vehicle")),
        ("loopback", BusSpec("loopback")),
        (
            "loopback:239.74.67.1,port=45000",
            BusSpec("loopback", "239.74.67.1", None, {"port": 45000}),
        ),
        ("slcan:socket://localhost:20000", BusSpec("slcan", "socket://localhost:20000")),
        (
            "gs_usb,index=0,fd=true,gain=0.5,name=x",
            BusSpec("gs_usb", None, None, {"index": 0, "fd": True, "gain": 0.5, "name": "x"}),
        ),
    ],
)
def test_parse_spec_and_round_trip(text: str, expected: BusSpec) -> None:
    spec = parse_spec(text)
    assert spec == expected
    assert parse_spec(str(spec)) == spec
    assert str(spec) == text.replace("fd=true", "fd=True")


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "empty"),
        ("   ", "empty"),
        ("socketcan:can0@fast", "bitrate 'fast'"),
        ("socketcan:can0@0", "bitrate '0'"),
        ("socketcan:can0@-5", "bitrate '-5'"),
        ("socketcan:", "channel"),
        (":can0", "interface"),
        ("sock can:can0", "interface"),
        ("pcan:X,nokey", "'nokey' is not key=value"),
        ("pcan:X,bitrate=500000", "'bitrate' belongs in"),
        ("pcan:X,a=1,a=2", "twice"),
    ],
)
def test_parse_spec_errors_name_the_spec(text: str, problem: str) -> None:
    with pytest.raises(SpecError) as caught:
        parse_spec(text)
    message = str(caught.value)
    assert repr(text) in message
    assert problem in message


def test_bus_spec_refuses_what_it_could_not_print() -> None:
    with pytest.raises(SpecError, match="channel"):
        BusSpec("pcan", "a,b")
    with pytest.raises(SpecError, match="bitrate"):
        BusSpec("pcan", "X", 0)
    with pytest.raises(SpecError, match="value"):
        BusSpec("pcan", "X", None, {"names": "a,b"})
    assert str(BusSpec("pcan", "X", None, {"tiny": 1e-7})) == "pcan:X,tiny=1.0e-07"
    assert parse_spec("pcan:X,tiny=1.0e-07").options["tiny"] == 1e-7


# --- resolution ----------------------------------------------------------------------


def vcan_present(_channel: str) -> str | None:
    return None


def test_explicit_spec_wins_over_config(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path
) -> None:
    monkeypatch.setenv("CAN_INTERFACE_vehicle", "virtual")
    spec = resolve_spec("vehicle", "pcan:PCAN_USBBUS1@500000", config_path=str(no_can_config))
    assert spec == BusSpec("pcan", "PCAN_USBBUS1", 500_000)


def test_environment_config_context_wins_over_vcan(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path
) -> None:
    monkeypatch.setenv("CAN_INTERFACE_vehicle", "virtual")
    monkeypatch.setenv("CAN_CHANNEL_vehicle", "bench")
    monkeypatch.setenv("CAN_BITRATE_vehicle", "500000")
    monkeypatch.setenv("CAN_CONFIG_vehicle", '{"receive_own_messages": true}')
    spec = resolve_spec("vehicle", config_path=str(no_can_config), probe=vcan_present)
    assert spec == BusSpec("virtual", "bench", 500_000, {"receive_own_messages": True})
    # The io role has its own context and is not affected.
    assert resolve_spec("io", config_path=str(no_can_config), probe=vcan_present) == BusSpec(
        "socketcan", "vcan1"
    )


def test_file_config_context_under_environment(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path
) -> None:
    no_can_config.write_text(
        textwrap.dedent(
            """\
            [default]
            interface = kvaser
            channel = 0
            [vehicle]
            interface = pcan
            channel = PCAN_USBBUS1
            bitrate = 250000
            fd = true
            """
        )
    )
    spec = resolve_spec("vehicle", config_path=str(no_can_config), probe=vcan_present)
    assert spec == BusSpec("pcan", "PCAN_USBBUS1", 250_000, {"fd": True})
    monkeypatch.setenv("CAN_BITRATE_vehicle", "1000000")
    spec = resolve_spec("vehicle", config_path=str(no_can_config), probe=vcan_present)
    assert spec.bitrate == 1_000_000
    # [default] and unsuffixed CAN_INTERFACE name the user's one adapter; not for io.
    monkeypatch.setenv("CAN_INTERFACE", "kvaser")
    assert resolve_spec("io", config_path=str(no_can_config), probe=vcan_present) == BusSpec(
        "socketcan", "vcan1"
    )


def test_config_context_without_interface_is_an_error(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path
) -> None:
    monkeypatch.setenv("CAN_CHANNEL_io", "can1")
    with pytest.raises(SpecError, match="CAN_INTERFACE_io"):
        resolve_spec("io", config_path=str(no_can_config))


def test_vcan_wins_over_the_fallback(no_can_config: Path) -> None:
    assert resolve_spec("vehicle", config_path=str(no_can_config), probe=vcan_present) == (
        BusSpec("socketcan", "vcan0")
    )


def test_fallback_is_announced_in_one_info_line(
    no_can_config: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="firmware.runtime.bus")
    spec = resolve_spec("io", config_path=str(no_can_config), probe=lambda ch: f"no {ch} here")
    assert spec == BusSpec("loopback", IO_GROUP, None, {"port": 43111})
    [record] = caplog.records
    assert record.levelno == logging.INFO
    message = record.getMessage()
    assert "\n" not in message
    assert "no vcan1 here" in message and "loopback" in message
    assert sniff_hint(spec) in message


def test_real_probe_on_this_machine(no_can_config: Path) -> None:
    problem = socketcan_problem("vcan0")
    spec = resolve_spec("vehicle", config_path=str(no_can_config))
    if problem is None:
        assert spec == BusSpec("socketcan", "vcan0")
    else:
        assert spec == BusSpec("loopback", VEHICLE_GROUP, None, {"port": 43110})


def test_unknown_role_is_refused() -> None:
    with pytest.raises(ValueError, match="role"):
        resolve_spec("chassis")


# --- opening -------------------------------------------------------------------------


@pytest.mark.skipif(socketcan_problem("vcan0") is None, reason="this machine has vcan0")
def test_missing_vcan_says_how_to_create_it_and_names_the_fallback() -> None:
    with pytest.raises(BusOpenError) as caught:
        open_bus(parse_spec("socketcan:vcan0"), "vehicle")
    message = str(caught.value)
    assert "\n" not in message
    assert "socketcan:vcan0" in message
    assert "ip link add dev vcan0 type vcan" in message
    assert "--vehicle loopback" in message
    assert caught.value.spec == BusSpec("socketcan", "vcan0")
    assert isinstance(caught.value.__cause__, OSError)


def test_unknown_interface_lists_the_known_ones() -> None:
    with pytest.raises(BusOpenError, match="unknown interface 'sockcan'.*socketcan"):
        open_bus("sockcan:vcan0", "vehicle")


def test_open_virtual_bus_in_process() -> None:
    channel = f"test-{os.getpid()}-{time.monotonic_ns()}"
    with open_bus(f"virtual:{channel}", "vehicle") as a, open_bus(f"virtual:{channel}", "io") as b:
        a.send(can.Message(arbitration_id=0x10, data=b"\x2a", is_extended_id=False))
        received = b.recv(1.0)
    assert received is not None and received.data == b"\x2a"


def test_open_loopback_uses_the_role_group_and_the_spec_port(port: int) -> None:
    with open_bus("loopback", "io", port=port) as bus:
        assert isinstance(bus, LoopbackMulticastBus)
        assert (bus.channel, bus.port) == (IO_GROUP, port)
    with open_bus(f"loopback:{TEST_GROUP},port={port}", "vehicle") as bus:
        assert (bus.channel, bus.port) == (TEST_GROUP, port)


def test_open_loopback_refusal_is_a_bus_open_error(port: int) -> None:
    with pytest.raises(BusOpenError, match="multicast_interface='192.168.1.5' is refused"):
        open_bus(f"loopback:{TEST_GROUP},port={port},multicast_interface=192.168.1.5", "vehicle")


def test_sniff_hints() -> None:
    assert sniff_hint(parse_spec("socketcan:vcan0")) == "candump -L vcan0"
    assert sniff_hint(parse_spec("pcan:PCAN_USBBUS1@500000")) == (
        "python -m can.logger -i pcan -c PCAN_USBBUS1 -b 500000"
    )
    hint = sniff_hint(parse_spec("loopback"))
    assert VEHICLE_GROUP in hint and "43110" in hint


def test_entry_point_line_registers_the_plug_in(tmp_path: Path, port: int) -> None:
    """With the proposed entry point, python-can itself finds the ``loopback`` interface."""
    dist = tmp_path / "escooter_bus_probe-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: escooter-bus-probe\nVersion: 0\n")
    (dist / "entry_points.txt").write_text(
        "[can.interface]\nloopback = firmware.runtime.loopback:LoopbackMulticastBus\n"
    )
    script = textwrap.dedent(
        f"""
        import can
        from firmware.runtime.bus import parse_spec, sniff_hint
        from firmware.runtime.loopback import LoopbackMulticastBus
        bus = can.Bus(interface="loopback", channel="{TEST_GROUP}", port={port})
        assert isinstance(bus, LoopbackMulticastBus), type(bus)
        bus.shutdown()
        print(sniff_hint(parse_spec("loopback:{TEST_GROUP},port={port}")))
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    result = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=20
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == (
        f"python -m can.logger -i loopback -c {TEST_GROUP} --bus-kwargs port={port}"
    )


# --- the loopback bus ----------------------------------------------------------------


@pytest.mark.parametrize("burst", [False, True])
def test_frames_arrive_intact_and_the_sender_does_not_hear_itself(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus], burst: bool
) -> None:
    """Sent one by one, or all in `send_burst` (15 frames: two datagrams), each frame
    arrives on its own, in order."""
    sender, receiver = pair
    frames = [
        can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE01, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x42, data=bytes(range(64)), is_fd=True, bitrate_switch=True),
        can.Message(arbitration_id=0x43, data=b"", is_extended_id=False),
    ]
    if burst:
        frames *= 3
        sender.send_burst(frames)
    else:
        for frame in frames:
            sender.send(frame)
    for frame in frames:
        got = receiver.recv(1.0)
        assert got is not None
        assert got.equals(frame, timestamp_delta=None, check_channel=False), (got, frame)
        assert got.is_rx
    assert receiver.recv(0.05) is None
    assert sender.recv(0.05) is None
    assert sender.stats.sent == len(frames)
    # The kernel's filter drops the echo before it reaches Python (Linux).
    echoes = 0 if sender._kernel_filtered else len(frames)
    assert sender.stats.dropped_own == echoes
    assert receiver.stats.received == len(frames)


def test_receive_own_messages_on_request(port: int) -> None:
    with LoopbackMulticastBus(TEST_GROUP, port=port, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x5, data=b"\x05", is_extended_id=False))
        echo = bus.recv(1.0)
    assert echo is not None and echo.arbitration_id == 0x5 and not echo.is_rx


def test_fileno_works_with_select(pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus]) -> None:
    sender, receiver = pair
    assert select.select([receiver.fileno()], [], [], 0.05)[0] == []
    sender.send(can.Message(arbitration_id=0x1, data=b"\x00", is_extended_id=False))
    assert select.select([receiver.fileno()], [], [], 1.0)[0] == [receiver.fileno()]
    assert receiver.recv(0) is not None
    receiver.shutdown()
    assert receiver.fileno() == -1
    receiver.shutdown()  # twice is fine


def test_groups_on_one_port_are_separate_buses(port: int) -> None:
    with (
        LoopbackMulticastBus("239.74.67.251", port=port) as a,
        LoopbackMulticastBus("239.74.67.252", port=port) as b,
    ):
        a.send(can.Message(arbitration_id=0x1, is_extended_id=False))
        assert b.recv(0.1) is None


def test_filters_and_malformed_datagrams(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus],
) -> None:
    sender, receiver = pair
    receiver.set_filters([{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    sender.send(can.Message(arbitration_id=0x200, is_extended_id=False))
    sender._socket.sendto(b"not a frame", (TEST_GROUP, sender.port))
    sender.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    got = receiver.recv(1.0)
    assert got is not None and got.arbitration_id == 0x100
    assert receiver.stats.malformed == 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_ATTACH_FILTER is Linux's")
@pytest.mark.parametrize("burst", [1, 3, MAX_BURST_FRAMES + 2])
def test_kernel_filters_accept_exactly_what_python_cans_filters_accept(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus], burst: int
) -> None:
    """The BPF program (and, in a burst, the Python filter of the frames the kernel's filter
    let through with the one it found) against `BusABC._matches_filters`, on random IDs,
    masks and flags, sent one by one or `burst` frames per `send_burst`."""
    rng = random.Random(5)
    sender, receiver = pair
    reference = types.SimpleNamespace(_filters=None)  # enough for BusABC._matches_filters
    for _ in range(5):
        filters = []
        for _ in range(rng.randint(1, 4)):
            f = {"can_id": rng.getrandbits(11), "can_mask": rng.choice([0x7FF, 0x700, 0x0F0])}
            if rng.random() < 0.5:
                f["extended"] = rng.random() < 0.5
            filters.append(f)
        receiver.set_filters(filters)
        reference._filters = filters
        assert receiver._kernel_filtered
        frames = []
        for f in filters:  # some that match, many that do not
            frames.append(can.Message(arbitration_id=f["can_id"], is_extended_id=False))
        for _ in range(60):
            extended = rng.random() < 0.3
            ident = rng.getrandbits(29 if extended else 11)
            frames.append(can.Message(arbitration_id=ident, is_extended_id=extended))
        frames.append(can.Message(arbitration_id=0, is_error_frame=True))
        rng.shuffle(frames)
        for start in range(0, len(frames), burst):
            if burst == 1:
                sender.send(frames[start])
            else:
                sender.send_burst(frames[start : start + burst])
        expected = [
            (m.arbitration_id, m.is_extended_id)
            for m in frames
            if m.is_error_frame or can.BusABC._matches_filters(reference, m)
        ]
        got = []
        while (msg := receiver._recv_internal(0.05)[0]) is not None:  # below BusABC.recv
            got.append((msg.arbitration_id, msg.is_extended_id))
        assert got == expected, filters
    receiver.set_filters(None)
    sender.send(can.Message(arbitration_id=0x123, is_extended_id=False))
    assert receiver.recv(1.0).arbitration_id == 0x123


def count_datagrams(port: int, action: Callable[[], None]) -> int:
    """Datagrams on TEST_GROUP:port while `action` runs, seen by a plain UDP socket."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    membership = socket.inet_aton(TEST_GROUP) + socket.inet_aton("127.0.0.1")
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
    sock.bind((TEST_GROUP, port))
    sock.setblocking(False)
    try:
        action()
        time.sleep(0.05)
        count = 0
        with contextlib.suppress(BlockingIOError):
            while sock.recv(4096):
                count += 1
        return count
    finally:
        sock.close()


def test_a_burst_is_one_datagram_up_to_its_limit(port: int) -> None:
    frames = [
        can.Message(arbitration_id=i, data=bytes([i]), is_extended_id=False) for i in range(20)
    ]
    with LoopbackMulticastBus(TEST_GROUP, port=port) as sender:
        assert count_datagrams(port, lambda: sender.send_burst(frames[:MAX_BURST_FRAMES])) == 1
        assert count_datagrams(port, lambda: sender.send_burst(frames)) == 3
        assert count_datagrams(port, lambda: sender.send(frames[0])) == 1


def test_select_sees_a_burst_until_its_last_frame_is_read(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus],
) -> None:
    """An event loop that reads one frame per readable select (python-can's asyncio
    Notifier) must get every frame of a burst without waiting for the next datagram."""
    sender, receiver = pair
    sender.send_burst([can.Message(arbitration_id=i, is_extended_id=False) for i in range(3)])
    got = []
    while select.select([receiver.fileno()], [], [], 0.2)[0]:
        msg = receiver.recv(0)
        assert msg is not None, "readable, and nothing to read"
        got.append(msg.arbitration_id)
    assert got == [0, 1, 2]


def test_a_burst_that_no_filter_accepts_does_not_wake_the_receiver(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus],
) -> None:
    sender, receiver = pair
    receiver.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
    if not receiver._kernel_filtered:
        pytest.skip("no kernel filters here")
    sender.send_burst([can.Message(arbitration_id=i, is_extended_id=False) for i in (1, 2, 3)])
    assert select.select([receiver.fileno()], [], [], 0.1)[0] == []
    sender.send_burst([can.Message(arbitration_id=i, is_extended_id=False) for i in (1, 0x100, 3)])
    assert receiver.recv(1.0).arbitration_id == 0x100
    assert receiver.recv(0.05) is None
    assert receiver.stats.received == 1  # the others were never decoded


def test_a_truncated_burst_keeps_its_whole_frames(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus], caplog: pytest.LogCaptureFixture
) -> None:
    sender, receiver = pair
    frames = [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in (1, 2)]
    datagram = b"".join(sender._frame(msg, time.time()) for msg in frames)
    sender._socket.sendto(datagram[:-3], (TEST_GROUP, sender.port))
    with caplog.at_level(logging.WARNING):
        assert receiver.recv(1.0).arbitration_id == 1
        assert receiver.recv(0.05) is None
    assert receiver.stats.malformed == 1
    assert "not a whole frame" in caplog.text


def test_burst_of_2000_frames_to_a_draining_receiver(
    pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus],
) -> None:
    sender, receiver = pair
    count = 2000
    received: list[int] = []

    def drain() -> None:
        while len(received) < count:
            msg = receiver.recv(0.5)
            if msg is None:
                return
            received.append(int.from_bytes(msg.data, "little"))

    thread = threading.Thread(target=drain)
    thread.start()
    for index in range(count):
        sender.send(can.Message(arbitration_id=0x300, data=index.to_bytes(4, "little")))
    thread.join(timeout=10)
    lost = count - len(received)
    logging.getLogger(__name__).info("burst: %d of %d frames lost", lost, count)
    assert received == sorted(received), "frames were reordered"
    assert lost <= count // 100, f"{lost} of {count} frames lost"


def read_net_dev() -> dict[str, tuple[int, int]]:
    """Interface -> (rx packets, tx packets) from /proc/net/dev."""
    counters = {}
    for line in Path("/proc/net/dev").read_text().splitlines()[2:]:
        name, fields = line.split(":", 1)
        values = fields.split()
        counters[name.strip()] = (int(values[1]), int(values[9]))
    return counters


@pytest.mark.skipif(not Path("/proc/net/dev").exists(), reason="needs Linux /proc/net/dev")
def test_no_frame_leaves_the_host(pair: tuple[LoopbackMulticastBus, LoopbackMulticastBus]) -> None:
    sender, receiver = pair
    sock = sender._socket
    assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    interface = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
    assert socket.inet_ntoa(interface) == "127.0.0.1"
    assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1

    count = 2000
    before = read_net_dev()
    for index in range(count):
        sender.send(can.Message(arbitration_id=0x400, data=index.to_bytes(2, "little")))
    after = read_net_dev()
    lo_rx = after["lo"][0] - before["lo"][0]
    lo_tx = after["lo"][1] - before["lo"][1]
    assert lo_rx >= count and lo_tx >= count, (lo_rx, lo_tx)
    for name in after.keys() - {"lo"}:
        tx = after[name][1] - before.get(name, (0, 0))[1]
        # Other processes may send a few packets meanwhile; our 2000 frames would show.
        assert tx < count * 0.05, f"{name} sent {tx} packets while we sent {count} frames"
    assert receiver.recv(1.0) is not None


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"multicast_interface": "0.0.0.0"}, "multicast_interface"),
        ({"multicast_interface": "10.1.2.3"}, "multicast_interface"),
        ({"ttl": 1}, "ttl"),
        ({"hop_limit": 1}, "hop_limit"),
        ({"channel": "224.0.0.251"}, "239.0.0.0/8"),
        ({"channel": "ff15::1"}, "239.0.0.0/8"),
        ({"channel": "vcan0"}, "not an IP address"),
        ({"port": 70000}, "port"),
    ],
)
def test_settings_that_could_leave_the_host_are_refused(kwargs: dict, option: str) -> None:
    kwargs = {"channel": TEST_GROUP, "port": free_ports()[0], **kwargs}
    with pytest.raises(ValueError, match=option.replace(".", r"\.")):
        LoopbackMulticastBus(**kwargs)
