"""Per-message tables for `can_db.codec.Codec`, built once from the DBC: where the CRC
and the MAC are, which signals need a range or a choice check on decode, which decode to
int, and the compiled bit-field codec (`can_db.compiled`). Nothing here runs per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cantools.database.can import Message, Signal

import can_db
from can_db.compiled import Checks, MessagePlan, compile_message, is_integral
from can_db.e2e import COUNTER_SUFFIX, CRC_SUFFIX, MAC_SUFFIX
from can_db.secoc import SecuredLayout, slot_data_id

# Reasons `Codec.check` returns; EMCY FAULT_DETAIL has a choice of the same name, upper-case.
REASON_LENGTH = "length"
REASON_CRC = "crc"
REASON_RANGE = "range"
REASON_CHOICE = "choice"
REASON_AUTH = "auth"  # a secured frame's MAC did not verify with a fresh freshness value
REASONS = {  # the names `can_db.compiled` checks return, by reason
    "length": REASON_LENGTH,
    "crc": REASON_CRC,
    "range": REASON_RANGE,
    "choice": REASON_CHOICE,
}


def crc_byte_index(message: Message, signal: Signal) -> int:
    """The payload byte holding `signal`, which must be exactly one whole unsigned byte."""
    # For big-endian signals cantools' start is the MSB's position: bit 7 of its byte.
    aligned = signal.start % 8 == (0 if signal.byte_order == "little_endian" else 7)
    if signal.length != 8 or signal.is_signed or signal.is_float or not aligned:
        raise ValueError(
            f"{message.name}.{signal.name} must be an unsigned 8-bit signal on a byte "
            f"boundary to hold a CRC-8 (got start bit {signal.start}, length "
            f"{signal.length}); move it in the DBC or rename it so it does not end in "
            f"{CRC_SUFFIX}"
        )
    return signal.start // 8


def secured_layout(message: Message, mac: Signal, counter: Signal | None) -> SecuredLayout:
    """Where `message` keeps its MAC and truncated freshness; the DBC must make it plain
    bytes (little-endian, unsigned, whole bytes, raw = physical) and give a counter."""
    where = f"{message.name}.{mac.name}"
    if (
        mac.byte_order != "little_endian"
        or mac.start % 8
        or mac.length % 8
        or not 16 <= mac.length <= 64
        or mac.is_signed
        or mac.is_float
        or mac.scale != 1
        or mac.offset != 0
    ):
        raise ValueError(
            f"{where} must be an unsigned little-endian field of 2 to 8 whole bytes with "
            f"scale 1 and offset 0 to hold a MAC (got start bit {mac.start}, length "
            f"{mac.length}); fix the DBC or rename it so it does not end in {MAC_SUFFIX}"
        )
    if counter is None:
        raise ValueError(
            f"{message.name} has a MAC but no {COUNTER_SUFFIX} signal, whose bits are the "
            "truncated freshness value: add one to the DBC"
        )
    if len(message.senders) != 1:
        raise ValueError(f"{message.name} is secured but has senders {message.senders}: give one")
    sender = message.senders[0]
    slots: tuple[str, ...] = (sender,)
    # A substitute sends the sender's messages, not its emergencies: those are the node's
    # own (the standby's are EMCY_MASTER_B), and a slot no one uses only adds candidates.
    if message.frame_id != can_db.EMCY_BASE_ID + can_db.NODE_IDS.get(sender, -1):
        slots += can_db.SUBSTITUTES.get(sender, ())
    return SecuredLayout(
        name=message.name,
        frame_id=message.frame_id,
        sender=sender,
        length=message.length,
        mac_signal=mac.name,
        mac_byte=mac.start // 8,
        mac_bytes=mac.length // 8,
        counter=counter.name,
        counter_bits=counter.length,
        slots=tuple((slot, slot_data_id(message.frame_id, slot, sender)) for slot in slots),
        periodic=bool(message.cycle_time),
    )


# Integers up to this magnitude are exact as floats: an integral signal whose physical
# values stay below it gives back its raw value as (physical − offset) / scale exactly.
_EXACT_FLOAT_INT = 1 << 53


@dataclass(frozen=True, slots=True)
class TxSignal:
    """What `encode` needs of one signal it is given (every one but the CRC)."""

    signal: Signal
    name: str
    # Both DBC limits are finite numbers, low and high: a number inside them needs no
    # further check (otherwise every value goes through `Codec._physical`).
    bounded: bool
    low: float
    high: float


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """Per-message tables, built once in `Codec.__init__` so no call walks the DBC again."""

    message: Message
    name: str
    frame_id: int
    length: int
    known: frozenset[str]  # every signal
    required: frozenset[str]  # every signal but the CRC
    crc_name: str | None
    crc_byte: int  # meaningful only with crc_name
    crc_inner: bool  # bytes follow the CRC byte (in the vehicle DBC it is always the last)
    # The CRC signal is raw = physical (scale 1, offset 0): encode patches its byte in place
    # of a second encode.
    crc_patch: bool
    tx: tuple[TxSignal, ...]  # every signal but the CRC, in DBC order
    # (name, integral) of every signal, in DBC order: integral ones decode to int, the
    # others to float.
    rx: tuple[tuple[str, bool], ...]
    # cantools' decoded dict already has the DBC's order and every value the type of `rx`
    # (int or float), so it is the result as it is; otherwise it is rebuilt from `rx`.
    as_decoded: bool
    # (name, min − slack, max + slack) of the signals that can decode to a value outside
    # their DBC limits (a 4-bit [0|15] counter cannot); ∓inf where the DBC gives none.
    ranges: tuple[tuple[str, float, float], ...]
    # (name, raw values named, scale, offset) of the enumerated signals that can hold an
    # unnamed raw value, where raw = (physical − offset) / scale exactly (integral ones).
    choices: tuple[tuple[str, frozenset[int], int, int], ...]
    # Enumerated signals whose raw value must come from a raw decode (non-integral ones).
    raw_choices: tuple[tuple[str, frozenset[int]], ...]
    # The compiled bit-field codec (`can_db.compiled`); None: cantools does the work.
    plan: MessagePlan | None
    # Secured messages: where the MAC is (a codec with a key verifies it in decode_checked).
    secured: SecuredLayout | None = None


def _raw_extremes(signal: Signal) -> tuple[int, int] | None:
    """The smallest and largest raw value of an integer signal; None for a float one."""
    if signal.is_float:
        return None
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def _decoded_value(signal: Signal, raw: int) -> int | float:
    """What `Codec.decode` gives for `raw`: cantools' scaling, then int or float."""
    value = signal.conversion.raw_to_scaled(raw, False)
    assert isinstance(value, (int, float))
    return int(round(value)) if is_integral(signal) else float(value)


def _scaled_type(signal: Signal) -> type:
    """The type cantools' scaled decode of `signal` has: raw·scale + offset (or raw) with an
    int raw for integer signals, so int exactly when scale and offset are ints too."""
    conversion = signal.conversion
    integer = type(conversion.scale) is int and type(conversion.offset) is int
    return int if not signal.is_float and integer else float


def _in_order(message: Message) -> bool:
    """True when cantools decodes `message` to a dict in DBC signal order."""
    try:
        decoded = message.decode(bytes(message.length), decode_choices=False, scaling=True)
    except Exception:  # noqa: BLE001 - a multiplexed or odd message: rebuild the dict
        return False
    return list(decoded) == [s.name for s in message.signals]


def build_spec(
    message: Message, crc: tuple[str, int] | None, secured: SecuredLayout | None = None
) -> MessageSpec:
    crc_name, crc_byte = crc if crc is not None else (None, 0)
    crc_signal = message.get_signal_by_name(crc_name) if crc_name is not None else None
    tx = []
    ranges = []
    choices = []
    raw_choices = []
    for signal in message.signals:
        low, high = signal.minimum, signal.maximum
        if signal.name != crc_name:
            if low is not None and high is not None and math.isfinite(low) and math.isfinite(high):
                tx.append(TxSignal(signal, signal.name, True, float(low), float(high)))
            else:
                tx.append(TxSignal(signal, signal.name, False, 0.0, 0.0))
        extremes = _raw_extremes(signal)
        if low is not None or high is not None:
            # Half a step of slack: the DBC limits are decimal, the raw grid is binary.
            slack = abs(signal.scale) / 2
            limits = (
                None if low is None else low - slack,
                None if high is None else high + slack,
            )

            def inside(value: float, limits: tuple[float | None, float | None] = limits) -> bool:
                return not (
                    (limits[0] is not None and value < limits[0])
                    or (limits[1] is not None and value > limits[1])
                )

            # Scaling is monotonic (in floating point too), so when both extreme raw values
            # decode inside the limits every raw value does.
            if extremes is None or not all(inside(_decoded_value(signal, r)) for r in extremes):
                ranges.append(
                    (
                        signal.name,
                        -math.inf if limits[0] is None else limits[0],
                        math.inf if limits[1] is None else limits[1],
                    )
                )
        if signal.choices:
            named = frozenset(int(raw) for raw in signal.choices)
            raws = range(extremes[0], extremes[1] + 1) if extremes is not None else None
            if raws is not None and len(named) >= len(raws) and all(r in named for r in raws):
                continue  # every raw value has a name: none can fail the choice check
            exact = (
                extremes is not None
                and max(map(abs, extremes)) * abs(signal.scale) + abs(signal.offset)
                < _EXACT_FLOAT_INT
            )
            if is_integral(signal) and exact and signal.scale != 0:
                choices.append((signal.name, named, int(signal.scale), int(signal.offset)))
            else:
                raw_choices.append((signal.name, named))
    rx = tuple((s.name, is_integral(s)) for s in message.signals)
    typed = all(
        _scaled_type(s) is (int if integral else float)
        for s, (_, integral) in zip(message.signals, rx, strict=True)
    )
    checks = None if raw_choices else Checks(tuple(ranges), tuple(choices), REASONS)
    return MessageSpec(
        message=message,
        name=message.name,
        frame_id=message.frame_id,
        length=message.length,
        known=frozenset(s.name for s in message.signals),
        required=frozenset(s.name for s in message.signals if s.name != crc_name),
        crc_name=crc_name,
        crc_byte=crc_byte,
        crc_inner=crc_byte < message.length - 1,
        crc_patch=crc_signal is not None and crc_signal.scale == 1 and crc_signal.offset == 0,
        tx=tuple(tx),
        rx=rx,
        as_decoded=typed and _in_order(message),
        ranges=tuple(ranges),
        choices=tuple(choices),
        raw_choices=tuple(raw_choices),
        plan=compile_message(
            message, {t.name: (t.low, t.high) for t in tx if t.bounded}, crc, checks
        ),
        secured=secured,
    )
