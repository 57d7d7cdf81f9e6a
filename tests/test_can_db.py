"""The CAN databases and their codec: structure, round trips, E2E protection, bus load."""

from __future__ import annotations

import math
import subprocess
import sys

import can
import cantools
import pytest
from cantools.database.can import Database, Message, Signal

from can_db import (
    EMCY_BASE_ID,
    HEARTBEAT_BASE_ID,
    IO_DBC,
    NODE_IDS,
    VEHICLE_DBC,
    counter_modulo,
    emcy_name,
    heartbeat_name,
    load_io,
    load_vehicle,
)
from can_db.bus_load import bus_load_percent, frame_bits_worst_case, lowest_bitrate
from can_db.codec import Codec
from can_db.e2e import (
    FILLED_SUFFIXES,
    CounterCheck,
    CounterStatus,
    RollingCounter,
    crc8_j1850,
)
from can_db.frames import FrameError, extend_tick, tick_low

BOTH = pytest.mark.parametrize("load", [load_vehicle, load_io], ids=["vehicle", "io"])
# CiA 301's NMT node control: ID 0, the highest priority on any bus (a reset must win
# arbitration over all traffic), event-driven (a command, never cyclic), and sent by
# whichever node is NMT master (the HMI, the master, a host tool): the one message exempt
# from "I/O IDs below vehicle IDs", "a cycle time" and "one sender".
NMT_COMMAND = "NMT_NODE_CONTROL"


def _mid_value(signal: Signal) -> float | int:
    """A value inside the signal's range, off-centre so that a swapped sign or offset shows."""
    if signal.choices:
        return max(signal.choices)  # the last choice: not the all-zero default
    low, high = signal.minimum, signal.maximum
    assert low is not None and high is not None, f"{signal.name} has no DBC range"
    if signal.length == 1:
        return 1
    value = low + 0.37 * (high - low)
    if float(signal.scale).is_integer():
        return round(value)
    return value


def _forge(codec: Codec, name: str, values: dict[str, float]) -> bytes:
    """A payload with a *valid* CRC but values the codec's own encode refuses to send."""
    message = codec.message(name)
    crc = next(s for s in message.signals if s.name.endswith(FILLED_SUFFIXES))
    data = message.encode({**values, crc.name: 0}, strict=False)
    i = crc.start // 8  # the CRC's byte (a MAC field's first, with authentication off)
    return message.encode({**values, crc.name: crc8_j1850(data[:i] + data[i + 1 :])}, strict=False)


# --- the databases -------------------------------------------------------------------------


@BOTH
def test_loads_strictly(load) -> None:
    db = load()
    assert isinstance(db, Database) and db.messages
    # The same file loads through cantools directly, as the command-line tools do.
    path = VEHICLE_DBC if load is load_vehicle else IO_DBC
    assert len(cantools.database.load_file(str(path), strict=True).messages) == len(db.messages)


def _io_below_vehicle_violations(vehicle: Database, io: Database) -> list[str]:
    """Vehicle messages at or below an I/O ID, but for the NMT command (ID 0 by CiA 301)."""
    highest_io = max(m.frame_id for m in io.messages)
    return [m.name for m in vehicle.messages if m.frame_id <= highest_io and m.name != NMT_COMMAND]


def test_ids_disjoint_standard_and_io_below_vehicle() -> None:
    vehicle_ids = {m.frame_id for m in load_vehicle().messages}
    io_ids = {m.frame_id for m in load_io().messages}
    assert not vehicle_ids & io_ids
    assert all(not m.is_extended_frame for m in load_vehicle().messages + load_io().messages)
    # The wiring wins arbitration on a shared bus: every I/O ID is below every vehicle ID,
    # but for the NMT command, which CiA 301 puts at ID 0, above everything.
    assert _io_below_vehicle_violations(load_vehicle(), load_io()) == []
    assert load_vehicle().get_message_by_name(NMT_COMMAND).frame_id == 0


def test_the_nmt_exemptions_still_catch_a_violation() -> None:
    """The exemptions are the NMT command's only: another low ID or an acyclic message is
    still caught."""
    rogue = cantools.database.load_string(
        'BU_: MASTER\nBO_ 1 LOW_STATUS: 1 MASTER\n SG_ S : 0|8@1+ (1,0) [0|255] "" MASTER\n',
        database_format="dbc",
    )
    assert _io_below_vehicle_violations(rogue, load_io()) == ["LOW_STATUS"]
    assert _cycle_violations(rogue) == ["LOW_STATUS has no GenMsgCycleTime"]
    assert _cycle_violations(load_vehicle()) == []


def _cycle_violations(db: Database) -> list[str]:
    """EMCY frames are events; every other message but the NMT command has a cycle time."""
    out = []
    for message in db.messages:
        if message.name.startswith("EMCY_") or message.name == NMT_COMMAND:
            if message.cycle_time is not None or message.send_type != "Event":
                out.append(f"{message.name} is not event-driven")
        elif not message.cycle_time:
            out.append(f"{message.name} has no GenMsgCycleTime")
    return out


@BOTH
def test_every_message_declares_sender_receivers_and_cycle(load) -> None:
    for message in load().messages:
        if message.name == NMT_COMMAND:
            assert set(message.senders) == {"HMI", "MASTER"}, message.senders
        else:
            assert len(message.senders) == 1, message.name
        assert message.receivers, message.name
        assert message.length <= 8, f"{message.name}: classic CAN only"
        for signal in message.signals:
            assert signal.receivers, f"{message.name}.{signal.name}"
            assert set(signal.receivers) <= set(message.receivers)
            assert signal.minimum is not None and signal.maximum is not None
    assert _cycle_violations(load()) == []


def test_nmt_command_is_cia_301s() -> None:
    """ID 0, 2 bytes: the command specifier, then the node id (0 = all), as `cansend
    vcan0 000#8100` (reset all nodes) writes it."""
    message = load_vehicle().get_message_by_name(NMT_COMMAND)
    assert (message.frame_id, message.length) == (0, 2)
    command = message.get_signal_by_name("COMMAND")
    assert {int(k): str(v) for k, v in command.choices.items()} == {
        1: "START",
        2: "STOP",
        0x80: "ENTER_PRE_OPERATIONAL",
        0x81: "RESET_NODE",
        0x82: "RESET_COMMUNICATION",
    }
    node = message.get_signal_by_name("NODE_ID")
    assert {int(k): str(v) for k, v in node.choices.items()} == {
        0: "ALL",
        **{i: n for n, i in NODE_IDS.items()},
    }
    assert message.encode({"COMMAND": "RESET_NODE", "NODE_ID": 0}) == bytes([0x81, 0])
    assert {"WHEEL_L", "WHEEL_R"} <= set(message.receivers)


def test_cycle_times_follow_the_spec() -> None:
    vehicle = {m.name: m.cycle_time for m in load_vehicle().messages}
    for name in ("TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_STATUS_R", "WHEEL_POS_L", "WHEEL_POS_R"):
        assert vehicle[name] == 5
    assert vehicle["MASTER_STATUS"] == 20
    assert vehicle["HMI_STATUS"] == 100
    for node in NODE_IDS:
        assert vehicle[heartbeat_name(node)] == 100
    io = {m.name: m.cycle_time for m in load_io().messages}
    assert all(io[n] == 5 for n in io if n != "HMI_BUTTON")


def test_node_ids_heartbeat_and_emergency_frames() -> None:
    db = load_vehicle()
    assert {n.name: n.dbc.attributes["NodeId"].value for n in db.nodes} == dict(NODE_IDS)
    for node, node_id in NODE_IDS.items():
        heartbeat = db.get_message_by_name(heartbeat_name(node))
        assert heartbeat.frame_id == HEARTBEAT_BASE_ID + node_id
        assert heartbeat.length == 1 and heartbeat.senders == [node]
        state = heartbeat.get_signal_by_name("NMT_STATE")
        assert {int(k): str(v) for k, v in state.choices.items()} == {
            0: "BOOT",
            4: "STOPPED",
            5: "OPERATIONAL",
            127: "PRE_OPERATIONAL",
        }
        emcy = db.get_message_by_name(emcy_name(node))
        assert emcy.frame_id == EMCY_BASE_ID + node_id and emcy.senders == [node]
        codes = {str(v) for v in emcy.get_signal_by_name("ERROR_CODE").choices.values()}
        assert {"TORQUE_CMD_TIMEOUT", "HEARTBEAT_LOST", "TILT_CUTOFF", "BUS_ERROR"} <= codes
        assert "ERROR_REGISTER" in {s.name for s in emcy.signals}
    with pytest.raises(KeyError, match="WHEEL_X"):
        heartbeat_name("WHEEL_X")


def test_enumerations_of_mode_and_state() -> None:
    db = load_vehicle()
    mode = db.get_message_by_name("TORQUE_CMD").get_signal_by_name("MODE")
    assert {str(v) for v in mode.choices.values()} == {"OFF", "BALANCE", "FAULT_STOP"}
    state = db.get_message_by_name("MASTER_STATUS").get_signal_by_name("STATE")
    assert [str(state.choices[i]) for i in range(5)] == [
        "INIT",
        "CALIBRATING",
        "BALANCING",
        "FAULT",
        "STOPPED",
    ]


def test_torque_resolution_and_range() -> None:
    message = load_vehicle().get_message_by_name("TORQUE_CMD")
    for name in ("TORQUE_L", "TORQUE_R"):
        signal = message.get_signal_by_name(name)
        assert signal.scale <= 0.01 and signal.unit == "N.m" and signal.is_signed
        assert signal.minimum <= -100 and signal.maximum >= 100
        # The raw field itself holds the DBC range.
        assert signal.scale * (2 ** (signal.length - 1) - 1) >= signal.maximum
    for side in "LR":
        drive = load_io().get_message_by_name(f"MOTOR_DRIVE_{side}")
        assert drive.get_signal_by_name("DRIVE_TORQUE").scale <= 0.01


def test_wheel_angle_covers_a_ride_at_fine_resolution() -> None:
    """Eq. (6) needs the wheel positions: 35 s at 5 m/s, resolution ≤ 0.1 mm at R = 0.2 m."""
    radius = 0.2
    for side in "LR":
        angle = (
            load_vehicle()
            .get_message_by_name(f"WHEEL_POS_{side}")
            .get_signal_by_name("WHEEL_ANGLE")
        )
        assert angle.unit == "rad" and angle.length == 32
        assert angle.scale * radius <= 1e-4
        assert angle.maximum * radius >= 35 * 5.0 and angle.minimum * radius <= -35 * 5.0


@BOTH
def test_protected_messages_have_crc_and_4_bit_counter(load) -> None:
    codec = Codec(load())
    for message in load().messages:
        if codec.is_protected(message.name):
            counter = codec.counter_signal(message.name)
            assert counter is not None, message.name
            assert message.get_signal_by_name(counter).length == 4
    assert {"TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_POS_R"} <= {
        m.name for m in load_vehicle().messages if Codec(load_vehicle()).is_protected(m.name)
    }


def test_io_frames_carry_the_tick() -> None:
    for message in load_io().messages:
        names = {s.name for s in message.signals}
        if message.name == "PLANT_TICK":
            assert message.get_signal_by_name("TICK").length == 32
        else:
            assert message.get_signal_by_name("TICK_LOW").length >= 16, message.name
            assert "TICK_LOW" in names


# --- codec ---------------------------------------------------------------------------------


def test_crc8_j1850_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00  # init 0xFF xor-out 0xFF


@pytest.mark.parametrize(
    ("load", "name"),
    [(load, m.name) for load in (load_vehicle, load_io) for m in load().messages],
)
def test_round_trip_every_message(load, name: str) -> None:
    db = load()
    message: Message = db.get_message_by_name(name)
    codec = Codec(db)
    values = {
        s.name: _mid_value(s) for s in message.signals if not s.name.endswith(FILLED_SUFFIXES)
    }
    frame = codec.encode(message.name, values)
    assert frame.arbitration_id == message.frame_id and not frame.is_extended_id
    assert frame.dlc == message.length
    assert codec.check(message.name, frame.data) is None
    name, decoded = codec.decode(frame)
    assert name == message.name
    for signal in message.signals:
        value = decoded[signal.name]
        assert type(value) in (int, float), f"{signal.name}: {type(value)}"
        if signal.name in values:
            assert value == pytest.approx(values[signal.name], abs=abs(signal.scale) / 2 + 1e-12)


def test_encode_accepts_choice_names_and_fills_crc(vehicle: Codec) -> None:
    frame = vehicle.encode(
        "TORQUE_CMD",
        {"TORQUE_L": 12.34, "TORQUE_R": -56.78, "MODE": "BALANCE", "TORQUE_CMD_COUNTER": 9},
    )
    data = bytes(frame.data)
    # A secured message without a session: the MAC field holds the CRC of authentication
    # off in its first byte (byte 5), over the other bytes, and zeros.
    assert data[5] == crc8_j1850(data[:5] + data[6:]) and data[6:] == b"\0\0"
    _, decoded = vehicle.decode(frame)
    assert decoded["MODE"] == 1 and decoded["TORQUE_CMD_COUNTER"] == 9
    assert decoded["TORQUE_L"] == pytest.approx(12.34) and decoded["TORQUE_R"] == -56.78
    # A stale CRC handed in (re-encoding a decoded frame) is replaced, not trusted.
    again = vehicle.encode("TORQUE_CMD", {**decoded, "TORQUE_CMD_MAC": 0})
    assert bytes(again.data) == data


def test_flipped_bit_fails_crc(vehicle: Codec) -> None:
    frame = vehicle.encode(
        "TORQUE_CMD",
        {"TORQUE_L": 40.0, "TORQUE_R": -3.21, "MODE": 1, "TORQUE_CMD_COUNTER": 5},
    )
    data = bytes(frame.data)
    for bit in range(8 * len(data)):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert vehicle.check("TORQUE_CMD", bytes(bad)) == "crc", f"bit {bit}"


def test_check_reasons(vehicle: Codec) -> None:
    good = {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1, "TORQUE_CMD_COUNTER": 0}
    data = bytes(vehicle.encode("TORQUE_CMD", good).data)
    assert vehicle.check("TORQUE_CMD", data[:-1]) == "length"
    assert vehicle.check("TORQUE_CMD", _forge(vehicle, "TORQUE_CMD", {**good, "MODE": 7})) == (
        "choice"
    )
    too_much = {**good, "TORQUE_L": 150.0}
    assert vehicle.check("TORQUE_CMD", _forge(vehicle, "TORQUE_CMD", too_much)) == "range"
    heartbeat = vehicle.message("HEARTBEAT_MASTER").encode({"NMT_STATE": 3}, strict=False)
    assert vehicle.check("HEARTBEAT_MASTER", heartbeat) == "choice"


def test_encode_rejects_bad_input(vehicle: Codec) -> None:
    good = {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1, "TORQUE_CMD_COUNTER": 0}
    with pytest.raises(ValueError, match="needs signal"):
        vehicle.encode("TORQUE_CMD", {"TORQUE_L": 1.0})
    with pytest.raises(ValueError, match="no signal"):
        vehicle.encode("TORQUE_CMD", {**good, "TORQUE_X": 1.0})
    with pytest.raises(ValueError, match="outside its DBC range"):
        vehicle.encode("TORQUE_CMD", {**good, "TORQUE_L": 100.5})
    with pytest.raises(ValueError, match="finite"):
        vehicle.encode("TORQUE_CMD", {**good, "TORQUE_R": math.nan})
    with pytest.raises(ValueError, match="no choice"):
        vehicle.encode("TORQUE_CMD", {**good, "MODE": "TURBO"})
    with pytest.raises(KeyError, match="TORQUE_COMMAND"):
        vehicle.encode("TORQUE_COMMAND", good)


def test_clamp_saturates_diagnostics(vehicle: Codec) -> None:
    values = {**vehicle.defaults("MASTER_YAW"), "YAW_RATE": -5700.0, "YAW_RATE_REF": 1e6}
    _, decoded = vehicle.decode(vehicle.encode("MASTER_YAW", values, clamp=True))
    assert decoded["YAW_RATE"] == pytest.approx(-32.768)
    assert decoded["YAW_RATE_REF"] == pytest.approx(32.767)


def test_adaptive_estimates_travel_as_float32(vehicle: Codec) -> None:
    """ĝ and τ̂ at the firmware's precision: a τ̂ of 1e-4 is not 0, a drifting ĝ not cut."""
    message = vehicle.message("MASTER_ADAPT")
    assert all(s.is_float and s.length == 32 for s in message.signals)
    for ghat, tauhat in ((-6.2912345, 1.234567e-4), (-5700.123, -2.5e-7), (-1e5, 37.25)):
        _, decoded = vehicle.decode(
            vehicle.encode("MASTER_ADAPT", {"GHAT": ghat, "TAUHAT": tauhat})
        )
        assert decoded["GHAT"] == pytest.approx(ghat, rel=1e-7)
        assert decoded["TAUHAT"] == pytest.approx(tauhat, rel=1e-7)
    with pytest.raises(ValueError, match="finite"):
        vehicle.encode("MASTER_ADAPT", {"GHAT": math.inf, "TAUHAT": 0.0})


def test_defaults_are_encodable(vehicle: Codec) -> None:
    for name in vehicle.names:
        defaults = vehicle.defaults(name)
        assert not any(k.endswith(FILLED_SUFFIXES) for k in defaults)
        assert vehicle.check(name, vehicle.encode(name, defaults).data) is None


def test_decode_foreign_and_malformed_frames(vehicle: Codec) -> None:
    assert vehicle.decode(can.Message(arbitration_id=0x011, data=bytes(8))) is None  # I/O bus
    extended = can.Message(arbitration_id=0x110, data=bytes(6), is_extended_id=True)
    assert vehicle.decode(extended) is None
    with pytest.raises(FrameError) as caught:
        vehicle.decode(can.Message(arbitration_id=0x110, data=bytes(6), is_extended_id=False))
    assert caught.value.reason == "length"  # TORQUE_CMD has 8 bytes since it has a MAC


def test_tick_low_and_extend() -> None:
    for tick in (0, 1, 65535, 65536, 70000, 2**32 - 1):
        assert extend_tick(tick_low(tick), tick) == tick
        assert extend_tick(tick_low(tick), tick + 3) == tick  # reference a little later
        assert extend_tick(tick_low(tick), max(tick - 3, 0)) == tick
    assert extend_tick(2, 65534) == 65538  # across the wrap


# --- counters ------------------------------------------------------------------------------


def test_rolling_counter_wraps() -> None:
    counter = RollingCounter(bits=4, start=14)
    assert [counter.next() for _ in range(4)] == [14, 15, 0, 1]
    with pytest.raises(ValueError):
        RollingCounter(bits=4, start=16)


def test_counter_check_counts_gaps_and_repeats() -> None:
    check = CounterCheck(bits=4)
    statuses = [check.update(c) for c in (14, 15, 0, 0, 3, 4, 2)]
    assert statuses == [
        CounterStatus.FIRST,
        CounterStatus.OK,
        CounterStatus.OK,  # wrap 15 -> 0
        CounterStatus.REPEATED,
        CounterStatus.LOST,  # 1 and 2 lost
        CounterStatus.OK,
        CounterStatus.LOST,  # 4 -> 2 is 13 frames lost (mod 16), not "late"
    ]
    assert check.repeats == 1 and check.gaps == 2 and check.lost == 2 + 13
    assert check.received == 6 and check.last_gap == 13
    check.reset()
    assert check.update(9) is CounterStatus.FIRST
    with pytest.raises(ValueError):
        check.update(16)


def test_counter_check_with_a_sender_that_drops_frames() -> None:
    sender, receiver = RollingCounter(), CounterCheck()
    dropped = {5, 6, 20, 33}
    for frame in range(40):
        value = sender.next()
        if frame not in dropped:
            receiver.update(value)
    assert receiver.lost == len(dropped) and receiver.gaps == 3 and receiver.repeats == 0


# --- bus load ------------------------------------------------------------------------------


def test_worst_case_frame_bits() -> None:
    # Davis et al. 2007: 135 bits for 8 data bytes with an 11-bit ID, 160 with a 29-bit ID.
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(8, extended=True) == 160
    assert frame_bits_worst_case(0) == 55
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


def test_bus_load_of_a_known_database() -> None:
    db = cantools.database.load_string(
        'BU_: A\nBO_ 1 M: 8 A\n SG_ S : 0|8@1+ (1,0) [0|255] "" A\n'
        'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;\nBA_ "GenMsgCycleTime" BO_ 1 1;\n',
        database_format="dbc",
    )
    assert bus_load_percent(db, 1_000_000) == pytest.approx(13.5)  # 135 bits per ms
    assert bus_load_percent(db, 500_000, periods_override={"M": 2}) == pytest.approx(13.5)
    assert bus_load_percent(db, 500_000, periods_override={"M": None}) == 0.0
    with pytest.raises(KeyError):
        bus_load_percent(db, 500_000, periods_override={"N": 1})


def test_vehicle_bus_load() -> None:
    db = load_vehicle()
    load_1m = bus_load_percent(db, 1_000_000)
    # < 25 % required; 15.1 % with the MACs of every control-period frame (TORQUE_CMD,
    # WHEEL_STATUS_L/R, WHEEL_POS_L/R).
    assert 10.0 < load_1m < 16.0
    assert bus_load_percent(db, 500_000) == pytest.approx(2 * load_1m)
    assert lowest_bitrate(db, limit_percent=50.0) == 500_000
    # Emergency frames only add when something happens: a burst of all five (the standby
    # master's too) at 5 ms still fits (28.7 %: the MACs of the control-period frames add
    # 1.3 % to every period).
    burst = {emcy_name(n): 5 for n in NODE_IDS}
    assert bus_load_percent(db, 1_000_000, periods_override=burst) < 29.0


# --- command-line tools --------------------------------------------------------------------


@pytest.mark.parametrize("path", [VEHICLE_DBC, IO_DBC], ids=["vehicle", "io"])
def test_cantools_dump(path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "Messages" in result.stdout


def test_cantools_decode_a_candump_line(vehicle: Codec) -> None:
    frame = vehicle.encode(
        "TORQUE_CMD",
        {"TORQUE_L": 12.34, "TORQUE_R": -7.5, "MODE": "BALANCE", "TORQUE_CMD_COUNTER": 3},
    )
    line = f"(1700000000.000000) vcan0 {frame.arbitration_id:03X}#{bytes(frame.data).hex().upper()}"
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(VEHICLE_DBC)],
        input=line + "\n",
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "TORQUE_CMD(" in out, out
    assert "TORQUE_L: 12.34 N.m" in out and "TORQUE_R: -7.5 N.m" in out, out
    assert "MODE: BALANCE" in out and "TORQUE_CMD_COUNTER: 3" in out, out


def test_cantools_decode_reads_the_float_signals(vehicle: Codec) -> None:
    frame = vehicle.encode("MASTER_ADAPT", {"GHAT": -5700.125, "TAUHAT": 1.5e-4})
    line = f"(1700000000.000000) vcan0 {frame.arbitration_id:03X}#{bytes(frame.data).hex().upper()}"
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(VEHICLE_DBC)],
        input=line + "\n",
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "GHAT: -5700.125 kg.m^2" in result.stdout, result.stdout
    assert "TAUHAT: 0.00015" in result.stdout, result.stdout


# --- the codec's fast paths against the plain cantools computation -----------------------

ALL_MESSAGES = [(load, m.name) for load in (load_vehicle, load_io) for m in load().messages]


def _reference_values(message: Message, data: bytes) -> dict[str, float | int]:
    """Decode as the codec always has: cantools, then int for integral signals, else float."""
    decoded = message.decode(data, decode_choices=False, scaling=True, allow_excess=False)
    out: dict[str, float | int] = {}
    for s in message.signals:
        integral = not s.is_float and float(s.scale).is_integer() and float(s.offset).is_integer()
        value = decoded[s.name]
        out[s.name] = int(round(value)) if integral else float(value)
    return out


def _reference_check(message: Message, data: bytes) -> str | None:
    """The check, signal by signal, with a second (raw) decode for the choices."""
    if len(data) != message.length:
        return "length"
    crc = next((s for s in message.signals if s.name.endswith(FILLED_SUFFIXES)), None)
    if crc is not None:
        i = crc.start // 8
        if data[i] != crc8_j1850(data[:i] + data[i + 1 :]):
            return "crc"
    physical = _reference_values(message, data)
    raw = message.decode(data, decode_choices=False, scaling=False)
    for s in message.signals:
        slack = abs(s.scale) / 2
        value = physical[s.name]
        if (s.minimum is not None and value < s.minimum - slack) or (
            s.maximum is not None and value > s.maximum + slack
        ):
            return "range"
    for s in message.signals:
        if s.choices and int(raw[s.name]) not in s.choices:
            return "choice"
    return None


def _typed(values: dict[str, float | int]) -> dict[str, tuple[type, float | int | str]]:
    # A float signal's random payload may be a NaN, which equals nothing, not even itself.
    return {k: (type(v), "nan" if v != v else v) for k, v in values.items()}


def _payloads(message: Message, rng) -> list[bytes]:
    """Random payloads, half of them with a correct CRC (so that the value checks run),
    plus a short and a long one."""
    crc = next((s for s in message.signals if s.name.endswith(FILLED_SUFFIXES)), None)
    out = []
    for k in range(300):
        data = bytearray(rng.randbytes(message.length))
        if crc is not None and k % 2 == 0:
            i = crc.start // 8
            data[i] = crc8_j1850(bytes(data[:i] + data[i + 1 :]))
        out.append(bytes(data))
    out += [rng.randbytes(message.length - 1), rng.randbytes(message.length + 1)]
    out += [bytes(message.length), b"\xff" * message.length]
    # One valid payload for sure: random bytes seldom hit the choices of a message that is
    # mostly enumerations (the NMT command: 5 commands × 6 node ids of 65,536; an EMCY: 21
    # error codes of 65,536, its CRC right once in 256).
    valid = bytearray(message.encode({s.name: _mid_value(s) for s in message.signals}))
    if crc is not None:
        i = crc.start // 8
        valid[i] = crc8_j1850(bytes(valid[:i] + valid[i + 1 :]))
    out.append(bytes(valid))
    return out


@pytest.mark.parametrize(("load", "name"), ALL_MESSAGES)
def test_decode_checked_is_decode_plus_check(load, name: str) -> None:
    import random

    codec = Codec(load())
    message = codec.message(name)
    rng = random.Random(name)
    faults = set()
    for data in _payloads(message, rng):
        msg = can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)
        expected_fault = _reference_check(message, data)
        faults.add(expected_fault)
        assert codec.check(name, data) == expected_fault, data.hex()
        if expected_fault == "length":
            with pytest.raises(FrameError):
                codec.decode(msg)
        else:
            got_name, values = codec.decode(msg)  # type: ignore[misc]
            assert got_name == name
            assert list(values) == [s.name for s in message.signals]
            assert _typed(values) == _typed(_reference_values(message, data))
        for _ in range(2):  # the second answer comes from the cache
            got = codec.decode_checked(msg)
            assert got is not None
            expected = {} if expected_fault else _reference_values(message, data)
            assert (got[0], _typed(got[1]), got[2]) == (name, _typed(expected), expected_fault)
    assert None in faults and "length" in faults


def test_decode_checked_hands_out_independent_dicts(vehicle: Codec) -> None:
    frame = vehicle.encode("TORQUE_CMD", {**vehicle.defaults("TORQUE_CMD"), "TORQUE_L": 2.5})
    first = vehicle.decode_checked(frame)
    assert first is not None and first[2] is None
    first[1]["TORQUE_L"] = 99.0  # a board scribbling on what it was given
    second = vehicle.decode_checked(frame)
    assert second is not None and second[1]["TORQUE_L"] == pytest.approx(2.5)
    assert second[1] is not first[1]
    foreign = can.Message(arbitration_id=0x011, data=bytes(8), is_extended_id=False)
    assert vehicle.decode_checked(foreign) is None
    extended = can.Message(arbitration_id=frame.arbitration_id, data=frame.data)
    assert vehicle.decode_checked(extended) is None
    corrupt = bytearray(frame.data)
    corrupt[0] ^= 1
    bad = can.Message(arbitration_id=frame.arbitration_id, data=corrupt, is_extended_id=False)
    assert vehicle.decode_checked(bad) == ("TORQUE_CMD", {}, "crc")


@pytest.mark.parametrize(("load", "name"), ALL_MESSAGES)
def test_encode_is_the_strict_double_encode(load, name: str) -> None:
    """One cantools encode with the CRC byte patched in gives the bytes of the strict encode,
    CRC at 0, CRC computed, strict encode again."""
    import random

    codec = Codec(load())
    message = codec.message(name)
    crc = next((s.name for s in message.signals if s.name.endswith(FILLED_SUFFIXES)), None)
    rng = random.Random(name)
    for _ in range(100):
        values: dict[str, float] = {}
        for s in message.signals:
            if s.name == crc:
                continue
            assert s.minimum is not None and s.maximum is not None
            value = rng.uniform(s.minimum, s.maximum)
            if s.choices:  # a named value, so that the frame also passes check
                value = rng.choice(list(s.choices))
            values[s.name] = round(value) if float(s.scale).is_integer() else value
        physical = {k: float(v) for k, v in values.items()}
        if crc is None:
            expected = message.encode(physical, strict=True)
        else:
            first = message.encode({**physical, crc: 0}, strict=True)
            i = message.get_signal_by_name(crc).start // 8
            expected = message.encode(
                {**physical, crc: crc8_j1850(first[:i] + first[i + 1 :])}, strict=True
            )
        frame = codec.encode(name, values)
        assert bytes(frame.data) == expected
        assert (frame.arbitration_id, frame.is_extended_id, frame.dlc) == (
            message.frame_id,
            False,
            message.length,
        )
        assert codec.check(name, frame.data) is None


def test_crc8_table_matches_the_bitwise_definition() -> None:
    import random

    def bitwise(data: bytes) -> int:
        crc = 0xFF
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc ^ 0xFF

    rng = random.Random(8)
    for n in range(2000):
        data = rng.randbytes(n % 12)
        assert crc8_j1850(data) == bitwise(data)


def test_encoded_frame_deep_copies_like_a_message(vehicle: Codec) -> None:
    import copy

    frame = vehicle.encode("TORQUE_CMD", {**vehicle.defaults("TORQUE_CMD"), "TORQUE_R": -1.0})
    assert isinstance(frame, can.Message)
    frame.channel = "vcan0"
    twin = copy.deepcopy(frame)
    plain = copy.deepcopy(can.Message(**{k: getattr(frame, k) for k in _MESSAGE_FIELDS}))
    assert twin is not frame and twin.data is not frame.data
    for field in _MESSAGE_FIELDS:
        assert getattr(twin, field) == getattr(frame, field) == getattr(plain, field), field
    twin.data[0] ^= 0xFF  # the copy is independent of the original
    assert bytes(frame.data) != bytes(twin.data)
    assert frame.equals(copy.deepcopy(frame))


_MESSAGE_FIELDS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)


def test_encode_with_values_outside_the_fast_path(vehicle: Codec) -> None:
    """Choice names, clamping and bad values still go through the full validation."""
    base = {**vehicle.defaults("TORQUE_CMD"), "TORQUE_CMD_COUNTER": 2}
    by_name = vehicle.encode("TORQUE_CMD", {**base, "MODE": "FAULT_STOP"})
    by_number = vehicle.encode("TORQUE_CMD", {**base, "MODE": 2})
    assert bytes(by_name.data) == bytes(by_number.data)
    clamped = vehicle.encode("TORQUE_CMD", {**base, "TORQUE_L": 1e9}, clamp=True)
    assert vehicle.decode(clamped)[1]["TORQUE_L"] == pytest.approx(100.0)  # type: ignore[index]
    with pytest.raises(ValueError, match="finite"):
        vehicle.encode("TORQUE_CMD", {**base, "TORQUE_L": math.inf})
    with pytest.raises(TypeError, match="must be a number"):
        vehicle.encode("TORQUE_CMD", {**base, "TORQUE_L": None})
    # A CRC handed in is allowed and replaced.
    with_crc = vehicle.encode("TORQUE_CMD", {**base, "TORQUE_CMD_MAC": 17})
    assert bytes(with_crc.data) == bytes(vehicle.encode("TORQUE_CMD", base).data)


def test_the_command_and_the_wheel_status_counters_wrap_together() -> None:
    # The master pairs a wheel status with the command of the same tick by their counts,
    # and the wheels tag their status with the tick the command answers: one width.
    names = ("TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_STATUS_R", "WHEEL_POS_L", "WHEEL_POS_R")
    assert {counter_modulo(name) for name in names} == {16}
    with pytest.raises(KeyError, match="no rolling counter"):
        counter_modulo("HMI_STATUS")
