"""The one place where frames are encoded and decoded, all through cantools.

End-to-end protection
---------------------
A message is *protected* when it has a signal named ``*_CRC`` (8 bits, byte-aligned); it
also carries a ``*_COUNTER`` (rolling, 4 bits). The CRC is CRC-8 SAE J1850 (`crc8_j1850`)
over every payload byte except the CRC's own byte, in byte order 0, 1, …, DLC−1. In the
vehicle DBC the CRC is always the last byte, so the CRC covers bytes 0 … DLC−2. The codec
encodes with the CRC at 0, computes the CRC over those bytes, and encodes again with it.

The sender owns a `RollingCounter` per message and passes its value; the receiver owns a
`CounterCheck` per message and feeds it the decoded counter of every frame that passed
`Codec.check`.

Bus load
--------
`bus_load_percent` uses the worst-case length of a classic CAN frame with bit stuffing,
Davis, Burns, Bril & Lukkien, "Controller Area Network (CAN) schedulability analysis:
Refuted, revisited and revised", Real-Time Systems 35 (2007), eq. (1):

    C = g + 8 s + 13 + ⌊(g + 8 s − 1) / 4⌋   bits,

with s the data bytes and g = 34 (11-bit ID) or 54 (29-bit ID) the header and CRC bits
exposed to stuffing; the 13 are the CRC delimiter, ACK, end of frame and the 3-bit
interframe space, which are never stuffed. An 8-byte standard frame is 135 bits.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Iterable, Mapping

import can
from cantools.database.can import Database, Message, Signal

log = logging.getLogger(__name__)

CRC_SUFFIX = "_CRC"
COUNTER_SUFFIX = "_COUNTER"
STANDARD_BITRATES: tuple[int, ...] = (125_000, 250_000, 500_000, 1_000_000)
TICK_LOW_BITS = 16  # the sample and drive frames of plant_io.dbc carry tick mod 2**16

SignalValues = dict[str, float | int]

# Reasons `Codec.check` returns; EMCY FAULT_DETAIL has a choice of the same name, upper-case.
REASON_LENGTH = "length"
REASON_CRC = "crc"
REASON_RANGE = "range"
REASON_CHOICE = "choice"


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, not reflected, xor-out 0xFF.

    Check value: crc8_j1850(b"123456789") == 0x4B.
    """
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


class FrameError(ValueError):
    """A frame with a known ID that cannot be decoded; `reason` is one of check's reasons."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _crc_byte_index(message: Message, signal: Signal) -> int:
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


def _is_integral(signal: Signal) -> bool:
    return (
        not signal.is_float
        and float(signal.scale).is_integer()
        and float(signal.offset).is_integer()
    )


class Codec:
    """Encode and decode the frames of one database (`can_db.load_vehicle()` or `load_io()`).

    Stateless apart from lookup tables built once here, so one instance may serve any number
    of boards; rolling counters live with the sender (`RollingCounter`).
    """

    def __init__(self, db: Database) -> None:
        self._db = db
        self._by_name: dict[str, Message] = {m.name: m for m in db.messages}
        # Only standard frames: an extended frame with the same number is a different frame.
        self._by_id: dict[int, Message] = {
            m.frame_id: m for m in db.messages if not m.is_extended_frame
        }
        self._crc: dict[str, tuple[str, int]] = {}
        self._counter: dict[str, str] = {}
        for message in db.messages:
            crcs = [s for s in message.signals if s.name.endswith(CRC_SUFFIX)]
            counters = [s for s in message.signals if s.name.endswith(COUNTER_SUFFIX)]
            if len(crcs) > 1 or len(counters) > 1:
                raise ValueError(
                    f"{message.name} has several {CRC_SUFFIX}/{COUNTER_SUFFIX} signals "
                    f"({[s.name for s in crcs + counters]}): keep at most one of each"
                )
            if crcs:
                self._crc[message.name] = (crcs[0].name, _crc_byte_index(message, crcs[0]))
            if counters:
                self._counter[message.name] = counters[0].name

    @property
    def db(self) -> Database:
        return self._db

    @property
    def names(self) -> list[str]:
        return list(self._by_name)

    def message(self, name: str) -> Message:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(
                f"no message {name!r} in database {self._db_name()}; "
                f"its messages are {sorted(self._by_name)}"
            ) from None

    def _db_name(self) -> str:
        attribute = self._db.dbc.attributes.get("DBName") if self._db.dbc else None
        return repr(attribute.value) if attribute is not None else "(unnamed)"

    def is_protected(self, name: str) -> bool:
        """True when `name` carries a CRC that `encode` fills and `check` verifies."""
        self.message(name)
        return name in self._crc

    def counter_signal(self, name: str) -> str | None:
        """The name of `name`'s rolling counter signal, or None if it has none."""
        self.message(name)
        return self._counter.get(name)

    def cycle_ms(self, name: str) -> int | None:
        """GenMsgCycleTime of `name`, None for event-driven messages."""
        return self.message(name).cycle_time

    def defaults(self, name: str) -> SignalValues:
        """Every signal `encode` needs, at its DBC start value (or 0 clipped into range).

        For building a frame from a few fields: ``{**codec.defaults(n), "MODE": 1}``.
        """
        message = self.message(name)
        crc = self._crc.get(name, (None, 0))[0]
        values: SignalValues = {}
        for signal in message.signals:
            if signal.name == crc:
                continue
            value: float = signal.initial if isinstance(signal.initial, (int, float)) else 0
            if signal.minimum is not None:
                value = max(value, signal.minimum)
            if signal.maximum is not None:
                value = min(value, signal.maximum)
            values[signal.name] = int(value) if _is_integral(signal) else float(value)
        return values

    def _physical(self, message: Message, signal: Signal, value: object, clamp: bool) -> float:
        """Validate one value for `encode`: a number (or choice name) within the DBC range."""
        where = f"{message.name}.{signal.name}"
        if isinstance(value, str):
            choices = signal.choices or {}
            by_name = {str(text): raw for raw, text in choices.items()}
            if value not in by_name:
                raise ValueError(f"{where} has no choice {value!r}; its choices are {by_name}")
            return by_name[value] * signal.scale + signal.offset
        if not isinstance(value, (int, float)):
            raise TypeError(f"{where} must be a number, got {type(value).__name__} {value!r}")
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{where} must be finite, got {value!r}: refusing to send it")
        low, high = signal.minimum, signal.maximum
        if (low is not None and number < low) or (high is not None and number > high):
            if not clamp:
                raise ValueError(
                    f"{where} = {value!r} is outside its DBC range [{low}, {high}] "
                    f"{signal.unit or ''}: limit it before sending, or pass clamp=True "
                    f"for a diagnostic value that may saturate"
                )
            clipped = max(number, low) if low is not None else number
            clipped = min(clipped, high) if high is not None else clipped
            log.debug("%s clamped from %r to %r", where, value, clipped)
            number = clipped
        return number

    def encode(
        self, name: str, signals: Mapping[str, object], *, clamp: bool = False
    ) -> can.Message:
        """Encode `signals` (physical values, or choice names) as the frame `name`.

        Every signal must be given except the CRC, which is computed (a given CRC value is
        replaced). Out-of-range values raise unless `clamp` is set, which saturates them to
        the DBC limits (for diagnostic values such as ĝ that may drift).
        """
        message = self.message(name)
        crc_name, crc_byte = self._crc.get(name, (None, 0))
        known = {s.name for s in message.signals}
        unknown = set(signals) - known
        if unknown:
            raise ValueError(
                f"{name} has no signal(s) {sorted(unknown)}; its signals are {sorted(known)}"
            )
        missing = known - set(signals) - {crc_name}
        if missing:
            raise ValueError(
                f"{name} needs signal(s) {sorted(missing)}; start from "
                f"codec.defaults({name!r}) to fill the ones you do not set"
            )
        values: dict[str, float] = {
            s.name: self._physical(message, s, signals[s.name], clamp)
            for s in message.signals
            if s.name != crc_name
        }
        if crc_name is not None:
            values[crc_name] = 0
            first = message.encode(values, strict=True)
            values[crc_name] = crc8_j1850(first[:crc_byte] + first[crc_byte + 1 :])
        data = message.encode(values, strict=True)
        return can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)

    def name_of(self, msg: can.Message) -> str | None:
        """The message name for `msg`'s ID, None if this database does not define it."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        message = self._by_id.get(msg.arbitration_id)
        return message.name if message is not None else None

    def decode(self, msg: can.Message) -> tuple[str, SignalValues] | None:
        """(name, physical values as plain ints and floats), or None for a foreign ID.

        Enumerated signals come back as their numbers. Raises `FrameError` when the length
        does not match the DBC; call `check` to verify the CRC and ranges.
        """
        name = self.name_of(msg)
        if name is None:
            return None
        message = self._by_name[name]
        data = bytes(msg.data)
        if len(data) != message.length:
            raise FrameError(
                REASON_LENGTH,
                f"{name} (0x{message.frame_id:03X}) must have {message.length} data bytes, "
                f"got {len(data)}: the sender uses another version of the DBC",
            )
        return name, self._decode(message, data)

    @staticmethod
    def _decode(message: Message, data: bytes) -> SignalValues:
        decoded = message.decode(data, decode_choices=False, scaling=True, allow_excess=False)
        out: SignalValues = {}
        for signal in message.signals:
            value = decoded[signal.name]
            if not isinstance(value, (int, float)):  # decode_choices=False gives numbers only
                raise TypeError(f"{message.name}.{signal.name} decoded to {value!r}")
            out[signal.name] = int(round(value)) if _is_integral(signal) else float(value)
        return out

    def check(self, name: str, data: bytes) -> str | None:
        """Why the payload `data` of `name` is bad, or None when it is good.

        Reasons, in the order checked: "length" (DLC differs from the DBC), "crc" (the CRC
        byte does not match), "range" (a value outside its DBC [min, max]), "choice" (an
        enumerated signal holds a number its VAL_ table does not name).
        """
        message = self.message(name)
        data = bytes(data)
        if len(data) != message.length:
            return REASON_LENGTH
        if name in self._crc:
            _, crc_byte = self._crc[name]
            if data[crc_byte] != crc8_j1850(data[:crc_byte] + data[crc_byte + 1 :]):
                return REASON_CRC
        physical = self._decode(message, data)
        raw = message.decode(data, decode_choices=False, scaling=False)
        for signal in message.signals:
            value = physical[signal.name]
            # Half a step of slack: the DBC limits are decimal, the raw grid is binary.
            slack = abs(signal.scale) / 2
            if (signal.minimum is not None and value < signal.minimum - slack) or (
                signal.maximum is not None and value > signal.maximum + slack
            ):
                return REASON_RANGE
        for signal in message.signals:
            if signal.choices and int(raw[signal.name]) not in signal.choices:
                return REASON_CHOICE
        return None


class RollingCounter:
    """Sender side: the value for the next frame's ``*_COUNTER``, wrapping at 2**bits."""

    def __init__(self, bits: int = 4, start: int = 0) -> None:
        if not 1 <= bits <= 32:
            raise ValueError(f"RollingCounter bits must be 1..32, got {bits}")
        self.modulus = 1 << bits
        if not 0 <= start < self.modulus:
            raise ValueError(f"RollingCounter start must be 0..{self.modulus - 1}, got {start}")
        self._value = start

    @property
    def value(self) -> int:
        """The value the next call to `next` returns."""
        return self._value

    def next(self) -> int:
        value = self._value
        self._value = (value + 1) % self.modulus
        return value


class CounterStatus(enum.Enum):
    FIRST = "first"  # first frame since construction or reset: nothing to compare with
    OK = "ok"  # counter advanced by one
    LOST = "lost"  # counter jumped: `last_gap` frames went missing; this frame is fresh
    REPEATED = "repeated"  # same counter as the previous frame: stale data, reject it


class CounterCheck:
    """Receiver side: counts lost and repeated frames from the rolling counter.

    With n bits a gap of exactly 2**n frames looks like no gap (80 ms for 4 bits at 5 ms),
    so a receiver also needs a timeout shorter than that; `reset` after the timeout makes
    the next frame start a new sequence.
    """

    def __init__(self, bits: int = 4) -> None:
        if not 1 <= bits <= 32:
            raise ValueError(f"CounterCheck bits must be 1..32, got {bits}")
        self.modulus = 1 << bits
        self.received = 0  # frames that were not repeats
        self.lost = 0  # frames missing, summed over all gaps
        self.gaps = 0  # number of jumps
        self.repeats = 0
        self.last_gap = 0  # frames missing just before the latest frame
        self._last: int | None = None

    def reset(self) -> None:
        self._last = None

    def update(self, counter: int) -> CounterStatus:
        if not 0 <= counter < self.modulus:
            raise ValueError(f"counter {counter} is outside 0..{self.modulus - 1}")
        last, self._last = self._last, counter
        self.last_gap = 0
        if last is None:
            self.received += 1
            return CounterStatus.FIRST
        step = (counter - last) % self.modulus
        if step == 0:
            self.repeats += 1
            return CounterStatus.REPEATED
        self.received += 1
        if step == 1:
            return CounterStatus.OK
        self.last_gap = step - 1
        self.lost += self.last_gap
        self.gaps += 1
        return CounterStatus.LOST


def tick_low(tick: int) -> int:
    """The TICK_LOW a frame of `tick` carries."""
    return tick % (1 << TICK_LOW_BITS)


def extend_tick(low: int, reference: int) -> int:
    """The full tick nearest `reference` whose low 16 bits are `low` (undoes `tick_low`)."""
    modulus = 1 << TICK_LOW_BITS
    if not 0 <= low < modulus:
        raise ValueError(f"TICK_LOW {low} is outside 0..{modulus - 1}")
    diff = (low - reference) % modulus
    if diff >= modulus // 2:
        diff -= modulus
    return reference + diff


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of a classic CAN data frame with worst-case stuffing (Davis 2007, eq. 1),
    interframe space included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4


def bus_load_percent(
    db: Database | Iterable[Database],
    bitrate: int,
    periods_override: Mapping[str, float | None] | None = None,
) -> float:
    """Worst-case share of the bus the periodic messages of `db` take at `bitrate`, in %.

    `db` may be several databases sharing one bus. `periods_override` maps message names to
    a period in ms (replacing GenMsgCycleTime, or giving an event message a rate to assume)
    or to None (leave the message out).
    """
    if bitrate <= 0:
        raise ValueError(f"bitrate must be positive bit/s, got {bitrate}")
    databases = [db] if isinstance(db, Database) else list(db)
    messages = [m for d in databases for m in d.messages]
    overrides = dict(periods_override or {})
    unknown = set(overrides) - {m.name for m in messages}
    if unknown:
        raise KeyError(f"periods_override names unknown message(s) {sorted(unknown)}")
    bits_per_s = 0.0
    for message in messages:
        period_ms = overrides.get(message.name, message.cycle_time)
        if message.name in overrides and period_ms is None:
            continue
        if not period_ms:
            continue  # event-driven: no cycle time
        if period_ms < 0:
            raise ValueError(f"period of {message.name} must be positive ms, got {period_ms}")
        bits = frame_bits_worst_case(message.length, message.is_extended_frame)
        bits_per_s += bits * 1000.0 / period_ms
    return 100.0 * bits_per_s / bitrate


def lowest_bitrate(
    db: Database | Iterable[Database],
    limit_percent: float = 50.0,
    bitrates: Iterable[int] = STANDARD_BITRATES,
    periods_override: Mapping[str, float | None] | None = None,
) -> int | None:
    """The lowest of `bitrates` at which `bus_load_percent` stays under `limit_percent`."""
    databases = [db] if isinstance(db, Database) else list(db)
    for bitrate in sorted(bitrates):
        if bus_load_percent(databases, bitrate, periods_override) < limit_percent:
            return bitrate
    return None
