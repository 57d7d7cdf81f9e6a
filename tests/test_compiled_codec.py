"""The compiled per-message codecs (`can_db.compiled`) against cantools, bit for bit.

Every message of both databases, and a synthetic one with what those lack (big-endian,
float, scaled integer signals), with random payloads to decode and random physical values
to encode: the compiled code must give exactly cantools' bytes and values.
"""

from __future__ import annotations

import math
import random
import struct

import can
import cantools
import pytest
from cantools.database.can import Database, Message

from can_db import load_io, load_vehicle
from can_db.codec import Codec
from can_db.compiled import compile_message
from can_db.e2e import FILLED_SUFFIXES

ROUNDS = 300

SYNTHETIC_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 100 MIXED: 8 A
 SG_ BIG_SIGNED : 7|12@0- (0.5,-3) [-1027|1020.5] "" B
 SG_ BIG_UNSIGNED : 11|9@0+ (3,7) [7|1540] "" B
 SG_ LITTLE_FLOAT : 32|32@1- (1,0) [-1e6|1e6] "" B
 SG_ ODD : 16|3@1+ (1,0) [0|7] "" B
 SG_ TINY : 24|5@1- (0.25,0.125) [-3.875|3.875] "" B
 SG_ FLAG : 29|1@1+ (1,0) [0|1] "" B
BO_ 101 BIG_FLOAT: 8 A
 SG_ GAIN : 7|32@0- (0.5,1) [-1e6|1e6] "" B
 SG_ RAW_FLOAT : 39|32@0- (1,0) [-1e6|1e6] "" B
BO_ 102 DOUBLE: 8 A
 SG_ VALUE : 0|64@1- (1,0) [-1e9|1e9] "" B
SIG_VALTYPE_ 100 LITTLE_FLOAT : 1;
SIG_VALTYPE_ 101 GAIN : 1;
SIG_VALTYPE_ 101 RAW_FLOAT : 1;
SIG_VALTYPE_ 102 VALUE : 2;
"""


def synthetic() -> Database:
    db = cantools.database.load_string(SYNTHETIC_DBC, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


def messages() -> list[Message]:
    return [*load_vehicle().messages, *load_io().messages, *synthetic().messages]


def codec_value(message: Message, name: str, value: object) -> object:
    """What `Codec.decode` makes of cantools' scaled value."""
    signal = message.get_signal_by_name(name)
    integral = (
        not signal.is_float
        and float(signal.scale).is_integer()
        and float(signal.offset).is_integer()
    )
    assert isinstance(value, (int, float))
    return int(round(value)) if integral else float(value)


def same(a: object, b: object) -> bool:
    """Equal in type and value, NaN equal to NaN with the same bits."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        assert isinstance(b, float)
        return struct.pack("<d", a) == struct.pack("<d", b)
    return a == b


def random_raw(rng: random.Random, message: Message) -> dict[str, int | float]:
    """Physical values of raw values drawn inside both the field and the DBC limits."""
    values: dict[str, int | float] = {}
    for signal in message.signals:
        for _ in range(1000):
            if signal.is_float:
                raw: int | float = rng.uniform(-1e5, 1e5)
                if signal.length == 32:
                    raw = struct.unpack("<f", struct.pack("<f", raw))[0]
            elif signal.is_signed:
                raw = rng.randrange(-(1 << (signal.length - 1)), 1 << (signal.length - 1))
            else:
                raw = rng.randrange(0, 1 << signal.length)
            value = signal.conversion.raw_to_scaled(raw, decode_choices=False)
            assert isinstance(value, (int, float))
            low, high = signal.minimum, signal.maximum
            if (low is None or value >= low) and (high is None or value <= high):
                values[signal.name] = float(value)
                break
        else:
            pytest.fail(f"no raw value of {message.name}.{signal.name} inside its limits")
    return values


def random_physical(rng: random.Random, message: Message) -> dict[str, float]:
    """Any physical value inside the DBC limits, off the raw grid."""
    values = {}
    for signal in message.signals:
        low = signal.minimum if signal.minimum is not None else -100.0
        high = signal.maximum if signal.maximum is not None else 100.0
        values[signal.name] = rng.uniform(low, high)
    return values


@pytest.mark.parametrize("message", messages(), ids=lambda m: m.name)
def test_decode_is_cantools_bit_for_bit(message: Message) -> None:
    plan = compile_message(message)
    assert plan is not None
    rng = random.Random(f"decode {message.name}")
    payloads = [bytes(message.length), b"\xff" * message.length]
    payloads += [rng.randbytes(message.length) for _ in range(ROUNDS)]
    for data in payloads:
        expected = message.decode(data, decode_choices=False, scaling=True)
        got = plan.decode(data)
        assert list(got) == [s.name for s in message.signals]
        for name, value in expected.items():
            want = codec_value(message, name, value)
            assert same(got[name], want), (message.name, name, data.hex(), got[name], want)


@pytest.mark.parametrize("message", messages(), ids=lambda m: m.name)
def test_encode_is_cantools_bit_for_bit(message: Message) -> None:
    plan = compile_message(message)
    assert plan is not None
    rng = random.Random(f"encode {message.name}")
    for draw in (random_raw, random_physical):
        for _ in range(ROUNDS):
            values = draw(rng, message)
            try:
                expected = message.encode(values, strict=False)
            except Exception:  # noqa: BLE001 - rounded past the field: the plan must refuse too
                with pytest.raises(ValueError, match="does not fit"):
                    plan.encode(values)
                continue
            assert plan.encode(values) == expected, (message.name, values)


def test_round_trip_of_the_synthetic_message() -> None:
    message = synthetic().get_message_by_name("MIXED")
    plan = compile_message(message)
    assert plan is not None
    values = {
        "BIG_SIGNED": -1027.0,
        "BIG_UNSIGNED": 1540.0,
        "LITTLE_FLOAT": -1.5,
        "ODD": 5.0,
        "TINY": -3.875,
        "FLAG": 1.0,
    }
    data = plan.encode(values)
    assert data == message.encode(values, strict=False)
    decoded = plan.decode(data)
    assert decoded == {**values, "BIG_UNSIGNED": 1540, "ODD": 5, "FLAG": 1}
    assert math.copysign(1.0, decoded["TINY"]) == -1.0


def test_a_raw_value_outside_its_field_is_refused() -> None:
    plan = compile_message(load_vehicle().get_message_by_name("TORQUE_CMD"))
    assert plan is not None
    values = dict.fromkeys(("TORQUE_L", "TORQUE_R", "MODE", "TORQUE_CMD_COUNTER"), 0.0)
    values["TORQUE_CMD_MAC"] = 0.0
    values["TORQUE_L"] = 400.0  # 40000 raw: beyond a signed 16-bit field
    with pytest.raises(ValueError, match="TORQUE_L: raw value 40000 does not fit"):
        plan.encode(values)


def codec_messages() -> list[tuple[Codec, str]]:
    return [
        (codec, message.name)
        for codec in (Codec(load_vehicle()), Codec(load_io()))
        for message in codec.db.messages
    ]


@pytest.mark.parametrize(
    ("codec", "name"), codec_messages(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_the_checked_encode_is_the_general_path(codec: Codec, name: str) -> None:
    """`Codec.encode`'s compiled common case (CRC included) gives the general path's bytes
    (clamp=True takes it: with values inside the limits clamping changes nothing)."""
    message = codec.message(name)
    plan = compile_message(message)
    assert plan is not None
    rng = random.Random(f"checked {name}")
    crc = next((s.name for s in message.signals if s.name.endswith(FILLED_SUFFIXES)), None)
    for _ in range(ROUNDS):
        values = {k: v for k, v in random_raw(rng, message).items() if k != crc}
        if rng.random() < 0.5:  # ints where the raw grid allows, as boards send counters
            values = {k: int(v) if float(v).is_integer() else v for k, v in values.items()}
        fast = codec.encode(name, values)
        assert bytes(fast.data) == bytes(codec.encode(name, values, clamp=True).data)
        # CRC, length and range hold (a random number need not be one a VAL_ table names).
        assert codec.check(name, bytes(fast.data)) in (None, "choice")


def test_the_checked_encode_leaves_the_odd_cases_to_the_general_path() -> None:
    codec = Codec(load_vehicle())
    base = {**codec.defaults("TORQUE_CMD"), "TORQUE_L": 1.5}
    plan = codec._spec("TORQUE_CMD").plan  # noqa: SLF001 - the compiled case itself
    assert plan is not None and plan.encode_checked is not None
    assert plan.encode_checked(base) is not None
    odd = [
        {**base, "TORQUE_L": 100.5},  # outside the DBC limits
        {**base, "TORQUE_L": float("nan")},
        {**base, "MODE": True},  # a bool is no plain number here
        {**base, "TORQUE_CMD_MAC": 0},  # the CRC given too
        {k: v for k, v in base.items() if k != "MODE"},  # one missing
    ]
    for values in odd:
        assert plan.encode_checked(values) is None, values
    with pytest.raises(ValueError, match="outside its DBC range"):
        codec.encode("TORQUE_CMD", odd[0])
    with pytest.raises(ValueError, match="finite"):
        codec.encode("TORQUE_CMD", odd[1])
    assert (
        codec.encode("TORQUE_CMD", odd[2]).data
        == codec.encode("TORQUE_CMD", {**base, "MODE": 1}).data
    )
    assert codec.encode("TORQUE_CMD", odd[3]).data == codec.encode("TORQUE_CMD", base).data
    with pytest.raises(ValueError, match="needs signal"):
        codec.encode("TORQUE_CMD", odd[4])


@pytest.mark.parametrize(
    ("codec", "name"), codec_messages(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_the_checked_decode_is_decode_plus_check(codec: Codec, name: str) -> None:
    """The compiled decode_checked against the general path's `check` and `decode`, on
    random payloads (most with a bad CRC) and on good frames with random values."""
    message = codec.message(name)
    rng = random.Random(f"checked decode {name}")
    crc = next((s.name for s in message.signals if s.name.endswith(FILLED_SUFFIXES)), None)
    payloads = [rng.randbytes(message.length) for _ in range(ROUNDS)]
    payloads += [rng.randbytes(message.length + 1), b""]
    for _ in range(ROUNDS):
        values = {k: v for k, v in random_raw(rng, message).items() if k != crc}
        payloads.append(bytes(codec.encode(name, values).data))
    for data in payloads:
        frame = can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)
        got_name, values, fault = codec.decode_checked(frame)
        assert got_name == name
        assert fault == codec.check(name, data), data.hex()
        if fault is None:
            _, expected = codec.decode(frame)
            assert list(values) == list(expected)
            assert all(same(values[k], expected[k]) for k in expected), data.hex()
        else:
            assert values == {}
