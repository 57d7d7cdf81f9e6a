"""What the DBC says of one payload, read off its `can_db.spec.MessageSpec`: its physical
values (`payload_values`), its length and CRC (`frame_fault`), its ranges and VAL_ tables
(`value_fault`). Pure functions of the spec and the bytes; `can_db.codec.Codec` calls them
for every message the compiled codecs (`can_db.compiled`) do not cover."""

from __future__ import annotations

from can_db.e2e import crc8_j1850
from can_db.frames import SignalValues
from can_db.spec import REASON_CHOICE, REASON_CRC, REASON_LENGTH, REASON_RANGE, MessageSpec


def payload_values(spec: MessageSpec, data: bytes) -> SignalValues:
    """The physical values of `data`, plain ints and floats (enumerations as numbers)."""
    if spec.plan is not None:
        return spec.plan.decode(data)
    message = spec.message
    decoded = message.decode(data, decode_choices=False, scaling=True, allow_excess=False)
    if spec.as_decoded:
        return decoded  # type: ignore[return-value]  # numbers only, see MessageSpec
    out: SignalValues = {}
    for name, integral in spec.rx:
        value = decoded[name]
        if not isinstance(value, (int, float)):  # decode_choices=False gives numbers only
            raise TypeError(f"{message.name}.{name} decoded to {value!r}")
        out[name] = int(round(value)) if integral else float(value)
    return out


def frame_fault(spec: MessageSpec, data: bytes) -> str | None:
    """The length or CRC fault of the raw bytes ("length", "crc"), or None."""
    if len(data) != spec.length:
        return REASON_LENGTH
    if spec.crc_name is not None:
        crc_byte = spec.crc_byte
        covered = data[:crc_byte] + data[crc_byte + 1 :] if spec.crc_inner else data[:crc_byte]
        if data[crc_byte] != crc8_j1850(covered):
            return REASON_CRC
    return None


def value_fault(spec: MessageSpec, data: bytes, values: SignalValues) -> str | None:
    """The range or choice fault of the decoded values ("range", "choice"), or None."""
    for name, low, high in spec.ranges:
        value = values[name]
        if value < low or value > high:  # NaN is in range, as it always was
            return REASON_RANGE
    for name, named, scale, offset in spec.choices:
        if (int(values[name]) - offset) // scale not in named:
            return REASON_CHOICE
    if spec.raw_choices:
        raw = spec.message.decode(data, decode_choices=False, scaling=False)
        for name, named in spec.raw_choices:
            if int(raw[name]) not in named:
                return REASON_CHOICE
    return None
