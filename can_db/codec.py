"""The one place where frames are encoded and decoded: the DBC's messages, by name.

`Codec` encodes physical values (or choice names) to frames and decodes frames to
physical values, checking each against the DBC (length, range, VAL_ tables) and filling
and checking the end-to-end protection of `can_db.e2e` (CRC-8, rolling counters). The bit
layout of every message is read from cantools' objects once and compiled to code
(`can_db.compiled`); messages it cannot compile (multiplexed ones) go through cantools.
The CRC is encoded at 0, computed over the other bytes, then patched into its byte.
What each message needs is read from the DBC once, into a `can_db.spec.MessageSpec`.

Secured messages (a ``*_MAC`` signal, `can_db.secoc`): a plain `Codec` writes and checks
the CRC of authentication off in the MAC field's first byte; a codec given a node's
`SecOCSession` (`Codec.with_session`) writes the MAC instead and verifies it in
`decode_checked`, where a frame that fails comes back with the reason "auth".
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Mapping
from functools import partial

import can
from cantools.database.can import Database, Message, Signal

from can_db.compiled import MessagePlan, is_integral
from can_db.e2e import COUNTER_SUFFIX, CRC_SUFFIX, MAC_SUFFIX, crc8_j1850
from can_db.frames import EncodedMessage, FrameError, SignalValues
from can_db.payload_checks import frame_fault, payload_values, value_fault
from can_db.secoc import SecOCSession, SecuredLayout
from can_db.spec import (
    REASON_AUTH,
    REASON_CRC,
    REASON_LENGTH,
    MessageSpec,
    build_spec,
    crc_byte_index,
    secured_layout,
)

log = logging.getLogger(__name__)


class Codec:
    """Encode and decode the frames of one database (`can_db.load_vehicle()` or `load_io()`).

    Stateless apart from lookup tables built once here (and `decode_checked`'s cache of the
    latest payload of each message, a pure function of it), so one instance may serve any
    number of boards; rolling counters live with the sender (`RollingCounter`). The one
    exception is a codec made by `with_session`: it carries one node's authentication
    state, so it serves that node alone.
    """

    def __init__(self, db: Database) -> None:
        self._db = db
        self._by_name: dict[str, Message] = {m.name: m for m in db.messages}
        # Only standard frames: an extended frame with the same number is a different frame.
        self._by_id: dict[int, Message] = {
            m.frame_id: m for m in db.messages if not m.is_extended_frame
        }
        # Message → (the signal holding its CRC, its byte): the CRC signal, or for a secured
        # message the MAC's first byte (authentication off).
        self._crc: dict[str, tuple[str, int]] = {}
        self._counter: dict[str, str] = {}
        self._secured: dict[str, SecuredLayout] = {}
        for message in db.messages:
            crcs = [s for s in message.signals if s.name.endswith(CRC_SUFFIX)]
            macs = [s for s in message.signals if s.name.endswith(MAC_SUFFIX)]
            counters = [s for s in message.signals if s.name.endswith(COUNTER_SUFFIX)]
            if len(crcs) + len(macs) > 1 or len(counters) > 1:
                raise ValueError(
                    f"{message.name} has several {CRC_SUFFIX}/{MAC_SUFFIX}/{COUNTER_SUFFIX} "
                    f"signals ({[s.name for s in crcs + macs + counters]}): keep at most one "
                    f"counter and one CRC or MAC"
                )
            if crcs:
                self._crc[message.name] = (crcs[0].name, crc_byte_index(message, crcs[0]))
            if macs:
                layout = secured_layout(message, macs[0], counters[0] if counters else None)
                self._secured[message.name] = layout
                self._crc[message.name] = (macs[0].name, layout.mac_byte)
            if counters:
                self._counter[message.name] = counters[0].name
        self._specs: dict[str, MessageSpec] = {
            m.name: build_spec(m, self._crc.get(m.name), self._secured.get(m.name))
            for m in db.messages
        }
        self._specs_by_id: dict[int, MessageSpec] = {
            frame_id: self._specs[m.name] for frame_id, m in self._by_id.items()
        }
        # decode_checked's cache: frame ID → (payload, values, fault) of its latest call.
        self._last_checked: dict[int, tuple[bytes, SignalValues, str | None]] = {}
        self._session: SecOCSession | None = None

    def with_session(self, session: SecOCSession) -> Codec:
        """This codec for one node, with its authentication (`can_db.secoc`): the same
        compiled tables, the node's key and freshness. With a key, secured frames get their
        MAC on encode and have it verified by `decode_checked`; without one (authentication
        off) they carry the CRC as from a plain codec, and a frame that fails it is logged
        as perhaps authenticated."""
        twin = copy.copy(self)
        twin._session = session
        twin._last_checked = {}  # the plain cache holds CRC verdicts, not MAC ones
        return twin

    @property
    def session(self) -> SecOCSession | None:
        return self._session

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

    def _spec(self, name: str) -> MessageSpec:
        spec = self._specs.get(name)
        if spec is None:
            self.message(name)  # raises the KeyError that lists the messages
            raise AssertionError(name)  # pragma: no cover - message() raised
        return spec

    def plan(self, name: str) -> MessagePlan | None:
        """The compiled codec of `name` (None where cantools' own is used): its generated
        `source` is for reading, its functions for measuring what a frame costs at least."""
        return self._spec(name).plan

    def _db_name(self) -> str:
        attribute = self._db.dbc.attributes.get("DBName") if self._db.dbc else None
        return repr(attribute.value) if attribute is not None else "(unnamed)"

    def is_protected(self, name: str) -> bool:
        """True when `name` carries a CRC (or a MAC) that `encode` fills and `check` (or a
        session codec's `decode_checked`) verifies."""
        self.message(name)
        return name in self._crc

    def secured(self, name: str) -> SecuredLayout | None:
        """Where secured message `name` keeps its MAC, None for one without a MAC."""
        self.message(name)
        return self._secured.get(name)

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
            values[signal.name] = int(value) if is_integral(signal) else float(value)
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
        spec = self._specs.get(name) or self._spec(name)
        plan = spec.plan
        if plan is not None and plan.encode_checked is not None and not clamp:
            # The common case compiled whole: exactly the signals, numbers inside the DBC
            # limits. Anything else (None) takes the general path below, with its messages.
            data = plan.encode_checked(signals)
            if data is not None:
                if spec.secured is not None and self._session is not None:
                    data = self._protect(spec.secured, data, signals)
                return EncodedMessage.standard(spec.frame_id, data)
        known = spec.known
        given = signals.keys()
        if given != spec.required and given != known:
            unknown = given - known
            if unknown:
                raise ValueError(
                    f"{name} has no signal(s) {sorted(unknown)}; its signals are {sorted(known)}"
                )
            missing = spec.required - given
            if missing:
                raise ValueError(
                    f"{name} needs signal(s) {sorted(missing)}; start from "
                    f"codec.defaults({name!r}) to fill the ones you do not set"
                )
        message = spec.message
        values: dict[str, float] = {}
        for tx in spec.tx:
            value = signals[tx.name]
            if tx.bounded and isinstance(value, (int, float)):
                number = float(value)
                # NaN and ±inf fail this and get _physical's message.
                if tx.low <= number <= tx.high:
                    values[tx.name] = number
                    continue
            values[tx.name] = self._physical(message, tx.signal, value, clamp)
        # The ranges are checked above (the codec's own, stricter than cantools' strict
        # mode) and the signal set too: the bit packing need not check them again.
        pack = spec.plan.encode if spec.plan is not None else partial(message.encode, strict=False)
        crc_name = spec.crc_name
        if crc_name is None:
            data: bytes | bytearray = pack(values)
        else:
            values[crc_name] = 0
            first = pack(values)
            crc_byte = spec.crc_byte
            crc = crc8_j1850(
                first[:crc_byte] + first[crc_byte + 1 :] if spec.crc_inner else first[:crc_byte]
            )
            if spec.crc_patch:
                # The CRC owns its whole byte with raw = physical: a second encode would only
                # OR the CRC into that byte (cantools ORs the packed signals together).
                data = bytearray(first)
                data[crc_byte] |= crc
            else:
                values[crc_name] = crc
                data = pack(values)
        if spec.secured is not None and self._session is not None:
            data = self._protect(spec.secured, data, signals)
        return EncodedMessage.standard(spec.frame_id, data)

    def _protect(
        self, layout: SecuredLayout, data: bytes | bytearray, signals: Mapping[str, object]
    ) -> bytearray:
        """`data` with its MAC (authentication on), else as it is (the CRC is in)."""
        frame = bytearray(data)
        assert self._session is not None
        self._session.protect(layout, frame, int(signals[layout.counter]))  # type: ignore[call-overload]
        return frame

    def name_of(self, msg: can.Message) -> str | None:
        """The message name for `msg`'s ID, None if this database does not define it."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        message = self._by_id.get(msg.arbitration_id)
        return message.name if message is not None else None

    def _spec_of(self, msg: can.Message) -> MessageSpec | None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        return self._specs_by_id.get(msg.arbitration_id)

    def decode(self, msg: can.Message) -> tuple[str, SignalValues] | None:
        """(name, physical values as plain ints and floats), or None for a foreign ID.

        Enumerated signals come back as their numbers. Raises `FrameError` when the length
        does not match the DBC; call `check` to verify the CRC and ranges (or
        `decode_checked` to do both with one decode).
        """
        spec = self._spec_of(msg)
        if spec is None:
            return None
        data = bytes(msg.data)
        if len(data) != spec.length:
            raise FrameError(
                REASON_LENGTH,
                f"{spec.name} (0x{spec.frame_id:03X}) must have {spec.length} data bytes, "
                f"got {len(data)}: the sender uses another version of the DBC",
            )
        return spec.name, payload_values(spec, data)

    def decode_checked(self, msg: can.Message) -> tuple[str, SignalValues, str | None] | None:
        """(name, values, fault) with a single decode, or None for a foreign ID.

        ``fault`` is what `check` would return for the payload; the values are those
        `decode` would return when the frame is good, and empty when it is not, so that
        corrupt values cannot be used by mistake.
        """
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        spec = self._specs_by_id.get(msg.arbitration_id)
        if spec is None:
            return None
        data = bytes(msg.data)
        if spec.secured is not None and self._session is not None:
            return self._decode_secured(spec, data, self._session, msg.timestamp)
        # One frame on a bus reaches several receivers, which often share this codec: the
        # latest payload of each message is decoded once for all of them.
        last = self._last_checked.get(spec.frame_id)
        if last is not None and last[0] == data:
            return spec.name, dict(last[1]), last[2]
        plan = spec.plan
        if plan is not None and plan.decode_checked is not None:
            values, fault = plan.decode_checked(data)
        else:
            fault = frame_fault(spec, data)
            if fault is None:
                values = payload_values(spec, data)
                fault = value_fault(spec, data, values)
                if fault is not None:
                    values = {}
            else:
                values = {}
        # A fresh copy for each caller: a board may keep or change the dict it was given.
        self._last_checked[spec.frame_id] = (data, dict(values), fault)
        return spec.name, values, fault

    def _decode_secured(
        self, spec: MessageSpec, data: bytes, session: SecOCSession, stamp: float
    ) -> tuple[str, SignalValues, str | None]:
        """decode_checked of a secured message for a node with a session: no cache (the
        verdict depends on the node's freshness)."""
        layout = spec.secured
        assert layout is not None
        if not session.authenticated:
            # No MAC to tell the slots apart: the DBC sender, as far as this node can tell.
            session.source, session.repeat = layout.sender, False
            fault = frame_fault(spec, data)
            if fault == REASON_CRC:
                session.crc_failed(layout)
            if fault is not None:
                return spec.name, {}, fault
            values = payload_values(spec, data)
            fault = value_fault(spec, data, values)
            return spec.name, ({} if fault is not None else values), fault
        if len(data) != spec.length:
            # No MAC where the layout has it: it does not verify, so SecOC drops it before
            # E2E sees it (counted there, a fuzzer's short frames could make the genuine
            # stream INVALID and the board go safe).
            return spec.name, {}, REASON_AUTH
        # The MAC before the values' checks, as SecOC verifies before anything reads the
        # frame: a forged frame is "auth" whatever it holds.
        values = payload_values(spec, data)
        if not session.verify(layout, data, int(values[layout.counter]), stamp):
            return spec.name, {}, REASON_AUTH
        fault = value_fault(spec, data, values)
        return spec.name, ({} if fault is not None else values), fault

    def check(self, name: str, data: bytes) -> str | None:
        """Why the payload `data` of `name` is bad, or None when it is good.

        Reasons, in the order checked: "length" (DLC differs from the DBC), "crc" (the CRC
        byte does not match), "range" (a value outside its DBC [min, max]), "choice" (an
        enumerated signal holds a number its VAL_ table does not name). A secured message's
        MAC field is checked as with authentication off (its CRC); the MAC itself needs the
        receiver's freshness, which a session codec's `decode_checked` has.
        """
        spec = self._spec(name)
        data = bytes(data)
        fault = frame_fault(spec, data)
        if fault is not None:
            return fault
        return value_fault(spec, data, payload_values(spec, data))
