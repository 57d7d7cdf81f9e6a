"""Per-message codecs compiled once from the DBC: the bit-field plan of cantools, as code.

cantools decodes a frame through bitstruct formats and one conversion object per signal,
which is general and costs tens of µs a frame; the lock-step run moves thousands of frames
per simulated second. `compile_message` reads cantools' `Message` and `Signal` objects
(start bit, length, byte order, signedness, ``is_float``, and the `conversion` with its
scale and offset) and writes, for that message, one straight-line decode function and one
encode function over the payload as a Python integer: shifts and masks, the sign fix, the
IEEE conversion of float signals, then the same scaling expressions cantools evaluates,
with the same constants. So the DBC stays the only definition of a frame; this is a
faster way of reading it, checked bit for bit against cantools on every message of both
databases (tests/test_compiled_codec.py).

The decoded values are what `can_db.codec.Codec.decode` returns: ``raw * scale + offset``
as cantools computes it, then ``int(round(·))`` for integral signals (integer raw, scale
and offset) and ``float(·)`` for the others. Encoding takes physical numbers already
checked against the DBC's limits (the codec does that) and rounds them to raw values as
cantools' ``numeric_scaled_to_raw`` does; a raw value that does not fit its field raises
`ValueError`. Multiplexed and container messages are not compiled (`compile_message`
returns None) and stay with cantools.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from cantools.database.can import Message, Signal
from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
    NamedSignalConversion,
)

from can_db.e2e import CRC8_TABLE

__all__ = ["MessagePlan", "compile_message"]

# IEEE formats by bit length, as bitstruct's f16/f32/f64 (cantools' float signals).
_FLOAT_FORMATS = {16: struct.Struct("<e"), 32: struct.Struct("<f"), 64: struct.Struct("<d")}


@dataclass(frozen=True)
class MessagePlan:
    """One message's compiled codec; `source` is the generated code, for reading."""

    name: str
    length: int
    decode: Callable[[bytes], dict[str, int | float]]
    encode: Callable[[Mapping[str, float]], bytes]
    # The checked encode of the common case (see `_checked_encoder_source`), if compiled.
    encode_checked: Callable[[Mapping[str, object]], bytes | None] | None
    # (values, None) of a good payload, ({}, reason) of a bad one (`_checked_decoder_source`).
    decode_checked: Callable[[bytes], tuple[dict[str, int | float], str | None]] | None
    source: str


def _shift(signal: Signal, length_bytes: int) -> tuple[bool, int]:
    """(little-endian, shift of the field's LSB in the payload read as an integer of that
    byte order)."""
    if signal.byte_order == "little_endian":
        return True, signal.start
    # cantools' start of a big-endian signal is its MSB in the sawtooth numbering; in
    # network order (bit 0 = MSB of byte 0) that is 8 (start // 8) + 7 − start % 8.
    msb = 8 * (signal.start // 8) + 7 - signal.start % 8
    return False, 8 * length_bytes - msb - signal.length


def _linear(conversion: BaseConversion) -> BaseConversion:
    """The numeric conversion behind a signal's (a VAL_ table wraps one)."""
    if isinstance(conversion, NamedSignalConversion):
        return conversion._conversion  # noqa: SLF001 - cantools keeps the numeric one there
    return conversion


def _literal(value: object, what: str) -> str:
    if type(value) not in (int, float):
        raise TypeError(f"{what} is {type(value).__name__} {value!r}; expected int or float")
    return repr(value)


def is_integral(signal: Signal) -> bool:
    """Decodes to int: an integer signal whose scale and offset are whole numbers."""
    return (
        not signal.is_float
        and float(signal.scale).is_integer()
        and float(signal.offset).is_integer()
    )


def _decode_lines(index: int, signal: Signal, length_bytes: int) -> tuple[list[str], str]:
    little, shift = _shift(signal, length_bytes)
    word = "le" if little else "be"
    mask = (1 << signal.length) - 1
    raw = f"r{index}"
    lines = [f"    {raw} = ({word} >> {shift}) & {mask:#x}"]
    if signal.is_float:
        if signal.length not in _FLOAT_FORMATS:
            raise ValueError(
                f"{signal.name}: a float signal must be 16, 32 or 64 bits, not {signal.length}"
            )
        lines.append(
            f"    {raw} = _float{signal.length}({raw}.to_bytes({signal.length // 8}, 'little'))[0]"
        )
    elif signal.is_signed:
        sign = 1 << (signal.length - 1)
        lines.append(f"    if {raw} & {sign:#x}:")
        lines.append(f"        {raw} -= {1 << signal.length:#x}")
    conversion = signal.conversion
    numeric = _linear(conversion)
    if isinstance(numeric, IdentityConversion):
        scaled = raw
    else:
        scale = _literal(numeric.scale, f"{signal.name}'s scale")
        offset = _literal(numeric.offset, f"{signal.name}'s offset")
        scaled = f"{raw} * {scale} + {offset}"
    # An integral signal's scaled value is an int already (integer raw, scale and offset),
    # which is what int(round(·)) would give.
    value = scaled if is_integral(signal) else f"float({scaled})"
    return lines, value


def _encode_lines(
    index: int, signal: Signal, length_bytes: int, value: str
) -> tuple[list[str], str, str]:
    """Lines computing raw value ``r<index>`` (as an unsigned field) from the physical
    `value` (an expression), its word and shift."""
    little, shift = _shift(signal, length_bytes)
    raw = f"r{index}"
    numeric = _linear(signal.conversion)
    # cantools' numeric_scaled_to_raw of each conversion, written out.
    if isinstance(numeric, IdentityConversion):
        expr = value if numeric.is_float else f"round({value})"
    elif isinstance(numeric, LinearConversion):
        scale = _literal(numeric.scale, f"{signal.name}'s scale")
        offset = _literal(numeric.offset, f"{signal.name}'s offset")
        quotient = f"({value} - {offset}) / {scale}"
        expr = quotient if numeric.is_float else f"round({quotient})"
    elif isinstance(numeric, LinearIntegerConversion):
        expr = f"_linear_integer({value}, {numeric.scale!r}, {numeric.offset!r})"
    else:  # a conversion of a later cantools: ask it
        expr = f"_conversions[{signal.name!r}].numeric_scaled_to_raw({value})"
    lines = [f"    {raw} = {expr}"]
    mask = (1 << signal.length) - 1
    if signal.is_float:
        lines.append(f"    {raw} = _from_bytes(_pack{signal.length}({raw}), 'little')")
    else:
        low, high = (-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1)
        if not signal.is_signed:
            low, high = 0, mask
        lines.append(f"    if not {low} <= {raw} <= {high}:")
        lines.append(f"        _does_not_fit({signal.name!r}, {raw}, {low}, {high})")
        if signal.is_signed:
            lines.append(f"    {raw} &= {mask:#x}")
    return lines, "le" if little else "be", f"({raw} << {shift})"


def _linear_integer(value: float, scale: int, offset: int) -> int:
    """LinearIntegerConversion.numeric_scaled_to_raw (cantools): exact where it divides."""
    shifted = value - offset
    quotient, remainder = divmod(shifted, scale)
    return round(quotient if remainder == 0 else shifted / scale)


def _does_not_fit(name: str, raw: int, low: int, high: int) -> None:
    raise ValueError(
        f"{name}: raw value {raw} does not fit its field ({low}..{high}): the DBC's limits "
        "reach beyond the signal's length; fix the DBC"
    )


@dataclass(frozen=True)
class Checks:
    """What `Codec.check` verifies of a message, for `MessagePlan.decode_checked`.

    ranges: (signal, low, high) whose decoded value must not be below low or above high
    (NaN passes). choices: (signal, raw values named, scale, offset) of integral signals
    whose raw value (value − offset) // scale must be named. reasons: the fault names for
    "length", "crc", "range" and "choice".
    """

    ranges: tuple[tuple[str, float, float], ...]
    choices: tuple[tuple[str, frozenset[int], int, int], ...]
    reasons: Mapping[str, str]


def compile_message(
    message: Message,
    limits: Mapping[str, tuple[float, float]] | None = None,
    crc: tuple[str, int] | None = None,
    checks: Checks | None = None,
) -> MessagePlan | None:
    """The compiled codec of `message`; None for a multiplexed or container message.

    With `limits` (signal → finite DBC [min, max]) and `crc` (the CRC signal and its byte,
    or None for an unprotected message) it also compiles `MessagePlan.encode_checked`;
    with `checks` (and `crc`), `MessagePlan.decode_checked`.
    """
    if message.is_container or message.is_multiplexed():
        return None
    length = message.length
    signals = list(message.signals)
    decode_src = [
        "def decode(data):",
        "    le = _from_bytes(data, 'little')",
    ]
    if any(s.byte_order == "big_endian" for s in signals):
        decode_src.append("    be = _from_bytes(data, 'big')")
    items = []
    for index, signal in enumerate(signals):
        lines, value = _decode_lines(index, signal, length)
        decode_src += lines
        items.append(f"{signal.name!r}: {value}")
    decode_src.append("    return {" + ", ".join(items) + "}")

    encode_src = ["def encode(values):"]
    words: dict[str, list[str]] = {"le": [], "be": []}
    for index, signal in enumerate(signals):
        lines, word, term = _encode_lines(index, signal, length, f"values[{signal.name!r}]")
        encode_src += lines
        words[word].append(term)
    le = " | ".join(words["le"]) or "0"
    encode_src.append(f"    le = {le}")
    if words["be"]:
        be = " | ".join(words["be"])
        encode_src.append(f"    le |= _from_bytes(({be}).to_bytes({length}, 'big'), 'little')")
    encode_src.append(f"    return le.to_bytes({length}, 'little')")

    source = "\n".join(decode_src) + "\n\n\n" + "\n".join(encode_src) + "\n"
    checked = _checked_encoder_source(message, limits, crc)
    if checked is not None:
        source += "\n\n" + checked
    if checks is not None:
        source += "\n\n" + _checked_decoder_source(message, crc, checks, items)
    namespace: dict[str, object] = {
        "_from_bytes": int.from_bytes,
        "_linear_integer": _linear_integer,
        "_does_not_fit": _does_not_fit,
        "_conversions": {s.name: s.conversion for s in signals},
        **{f"_float{n}": fmt.unpack for n, fmt in _FLOAT_FORMATS.items()},
        **{f"_pack{n}": fmt.pack for n, fmt in _FLOAT_FORMATS.items()},
        "_crc_table": CRC8_TABLE,
        **{
            f"_named{i}": named
            for i, (_, named, _, _) in enumerate(checks.choices if checks else ())
        },
        **{f"_reason_{k}": v for k, v in (checks.reasons if checks else {}).items()},
    }
    exec(compile(source, f"<can_db.compiled {message.name}>", "exec"), namespace)  # noqa: S102
    return MessagePlan(
        name=message.name,
        length=length,
        decode=namespace["decode"],  # type: ignore[arg-type]
        encode=namespace["encode"],  # type: ignore[arg-type]
        encode_checked=namespace.get("encode_checked"),  # type: ignore[arg-type]
        decode_checked=namespace.get("decode_checked"),  # type: ignore[arg-type]
        source=source,
    )


def _checked_encoder_source(
    message: Message,
    limits: Mapping[str, tuple[float, float]] | None,
    crc: tuple[str, int] | None,
) -> str | None:
    """``encode_checked(signals)``: the whole of `Codec.encode` for the common case, or
    None to say "not this case, take the general path". It takes exactly the signals but
    the CRC, each an int or float inside its DBC limits (what the general path passes on
    unchanged as ``float(value)``), packs them, and fills the CRC byte. Not compiled (None)
    when a signal has no finite limits, or the CRC signal is not raw = physical."""
    if limits is None:
        return None
    crc_name, crc_byte = crc if crc is not None else (None, -1)
    signals = [s for s in message.signals if s.name != crc_name]
    if any(s.name not in limits for s in signals):
        return None
    if crc_name is not None:
        crc_signal = message.get_signal_by_name(crc_name)
        if crc_signal.conversion.scale != 1 or crc_signal.conversion.offset != 0:
            return None
    length = message.length
    src = [
        "def encode_checked(signals):",
        f"    if len(signals) != {len(signals)}:",
        "        return None",
        "    try:",
    ]
    src += [f"        v{i} = signals[{s.name!r}]" for i, s in enumerate(signals)]
    src += ["    except KeyError:", "        return None"]
    words: dict[str, list[str]] = {"le": [], "be": []}
    for i, signal in enumerate(signals):
        low, high = limits[signal.name]
        src += [
            f"    if v{i}.__class__ is not float:",
            f"        if v{i}.__class__ is not int:",
            "            return None",
            f"        v{i} = float(v{i})",
            f"    if not {float(low)!r} <= v{i} <= {float(high)!r}:",
            "        return None",
        ]
        lines, word, term = _encode_lines(i, signal, length, f"v{i}")
        src += lines
        words[word].append(term)
    src.append(f"    le = {' | '.join(words['le']) or '0'}")
    if words["be"]:
        be = " | ".join(words["be"])
        src.append(f"    le |= _from_bytes(({be}).to_bytes({length}, 'big'), 'little')")
    if crc_name is not None:
        # CRC-8 over every byte but the CRC's own, in byte order (can_db.e2e), unrolled.
        src.append("    crc = 0xFF")
        for byte in range(length):
            if byte != crc_byte:
                src.append(f"    crc = _crc_table[crc ^ ((le >> {8 * byte}) & 0xFF)]")
        src.append(f"    le |= (crc ^ 0xFF) << {8 * crc_byte}")
    src.append(f"    return le.to_bytes({length}, 'little')")
    return "\n".join(src) + "\n"


def _checked_decoder_source(
    message: Message, crc: tuple[str, int] | None, checks: Checks, items: list[str]
) -> str:
    """``decode_checked(data)``: `Codec.decode_checked`'s length, CRC, range and choice
    checks and the decode in one function, in the order `Codec.check` gives reasons."""
    length = message.length
    src = [
        "def decode_checked(data):",
        f"    if len(data) != {length}:",
        "        return {}, _reason_length",
        "    le = _from_bytes(data, 'little')",
    ]
    if any(s.byte_order == "big_endian" for s in message.signals):
        src.append("    be = _from_bytes(data, 'big')")
    if crc is not None:
        _, crc_byte = crc
        src.append("    crc = 0xFF")
        for byte in range(length):
            if byte != crc_byte:
                src.append(f"    crc = _crc_table[crc ^ ((le >> {8 * byte}) & 0xFF)]")
        src += [
            f"    if (le >> {8 * crc_byte}) & 0xFF != crc ^ 0xFF:",
            "        return {}, _reason_crc",
        ]
    for index, signal in enumerate(message.signals):
        lines, _ = _decode_lines(index, signal, length)
        src += lines
    src.append("    values = {" + ", ".join(items) + "}")
    for name, low, high in checks.ranges:
        # An infinite limit (the DBC gives none on that side) is no test.
        tests = [f"value < {low!r}" for _ in (0,) if math.isfinite(low)]
        tests += [f"value > {high!r}" for _ in (0,) if math.isfinite(high)]
        if tests:
            src += [
                f"    value = values[{name!r}]",
                f"    if {' or '.join(tests)}:",
                "        return {}, _reason_range",
            ]
    for i, (name, _, scale, offset) in enumerate(checks.choices):
        src += [
            f"    if (int(values[{name!r}]) - {offset!r}) // {scale!r} not in _named{i}:",
            "        return {}, _reason_choice",
        ]
    src.append("    return values, None")
    return "\n".join(src) + "\n"
