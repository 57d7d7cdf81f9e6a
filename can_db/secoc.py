"""Authenticated frames, AUTOSAR SecOC style: a truncated AES-CMAC over ID, payload, freshness.

CRC-8 and a 4-bit counter (`can_db.e2e`) catch noise; anyone on the bus computes them too.
A message whose DBC has a ``*_MAC`` signal is *secured*: its sender appends the first bits
of ``AES-CMAC(key, DataID ‖ authentic payload ‖ FV)`` and every receiver recomputes it,
with a 128-bit key shared by the boards of one scooter (`escooter.keys`).

- DataID: the 11-bit CAN ID as two bytes, big-endian (SecOCDataId), so a MAC of one message
  is no MAC of another.
- Authentic payload: every byte of the frame but the MAC's own, in byte order.
- FV, the freshness value: 64 bits, big-endian. It is time-based (SecOC's "timestamp"
  freshness, with the host's clock in place of a vehicle's synchronised global time):
  the sender's wall clock in milliseconds, moved to the nearest value whose low bits equal
  the frame's E2E rolling counter (``*_COUNTER``, tick mod 16 today), and never below the FV
  of its previous frame. Only those low bits travel (SecOC's truncated freshness value):
  the counter, unchanged, so the lock-step logic that reads it as tick mod 16 is untouched.
- The receiver rebuilds the full FV from the counter, the frame's bus time stamp (or its
  own clock, where the stamp is on another clock) and the last FV it accepted of that
  message: the candidates with those low bits up to that clock + `SKEW_MS` (or
  `AHEAD_WRAPS` counter wraps past the last FV accepted, for a sender whose burst ran ahead
  of its clock), down to the last accepted FV (a repeat of that frame is the E2E check's
  "repeated", not a forgery) and no further back than `MAX_AGE_MS`, tried outward from the
  likeliest (the clock, or just after the last FV). Each candidate costs one CMAC;
  normally the first one verifies.

So a frame is taken at most once per FV and never once a newer one was; a replayed old
log carries FVs older than `MAX_AGE_MS` (another run: rejected) or than the last accepted
one (this run: rejected), and a rogue sender without the key gets a 24-bit MAC right once in
16.7 million tries. Frames that fail are rejected with the reason "auth" and logged (once,
then counted: `AuthLog`), naming the message and its DBC sender.

Authentication off (`SecOCSession` without a key, for hardware without AES): the MAC field
carries the CRC-8 SAE J1850 of `can_db.e2e` in its first byte and zeros in the others, so
noise is still caught; that is also what a `Codec` without a session reads and writes.
"""

from __future__ import annotations

import hmac
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from can_db.e2e import crc8_j1850

log = logging.getLogger(__name__)

KEY_BYTES = 16  # AES-128, as SecOC's CMAC profiles
FV_BYTES = 8  # the full freshness value in the MAC's input
FV_UNIT_S = 0.001  # one FV step: a millisecond of the sender's clock
# Clock difference (and rounding to the counter's low bits) tolerated between a sender and
# its receivers: the FV is within half a counter wrap of the sender's clock, and a board on
# another host keeps its clock to a few ms (NTP).
SKEW_MS = 24
# Oldest FV a receiver accepts behind its clock: a frame that late is stale anyway, and a
# run that ended that long ago cannot be replayed into this one.
MAX_AGE_MS = 1000
# How far past the last FV accepted a frame's may be, in counter wraps: a sender that sent a
# burst (a backlog of ticks after a stall) runs ahead of its clock by one FV per frame, and
# a receiver that lost frames of that burst must still find the next one.
AHEAD_WRAPS = 4
# A frame's bus time stamp at most this far behind the receiver's clock anchors its FV
# window (a receiver reading a backlog late still finds the FV at once); one further back,
# or ahead, is on another clock (an adapter's own, the in-process bus's counter): the
# receiver's clock anchors then.
MAX_BACKLOG_S = 5.0
AUTH_LOG_EVERY_S = 1.0  # failures after the first are logged as counts, at most this often


@dataclass(frozen=True)
class SecuredLayout:
    """Where one secured message keeps its MAC and truncated freshness (from the DBC)."""

    name: str
    frame_id: int
    sender: str  # the DBC sender, for the failure's line
    length: int
    mac_signal: str
    mac_byte: int  # first byte of the MAC field
    mac_bytes: int
    counter: str  # the E2E counter signal: the truncated FV
    counter_bits: int

    def authentic(self, data: bytes | bytearray) -> bytes:
        """The payload without the MAC field, in byte order."""
        return bytes(data[: self.mac_byte]) + bytes(data[self.mac_byte + self.mac_bytes :])

    def unauthenticated_field(self, data: bytes | bytearray) -> bytes:
        """What the MAC field holds with authentication off: CRC-8 of the rest, zeros."""
        rest = bytes(data[: self.mac_byte]) + bytes(self.mac_bytes - 1)
        rest += bytes(data[self.mac_byte + self.mac_bytes :])
        return bytes([crc8_j1850(rest)]) + bytes(self.mac_bytes - 1)


class Authenticator:
    """Truncated AES-CMAC with one key (`cryptography`'s CMAC; the key schedule once)."""

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(
                f"a SecOC key has {KEY_BYTES} bytes (AES-128), got {len(key)}: the key file "
                "holds 32 hex digits (delete it and a new one is made; copy it to every board)"
            )
        self._base = cmac.CMAC(algorithms.AES(bytes(key)))

    def tag(self, frame_id: int, authentic: bytes, fv: int, length: int) -> bytes:
        """The first `length` bytes of CMAC(DataID ‖ authentic ‖ FV)."""
        mac = self._base.copy()
        mac.update(frame_id.to_bytes(2, "big") + authentic + fv.to_bytes(FV_BYTES, "big"))
        return mac.finalize()[:length]


class TxFreshness:
    """Sender side of one message: the full FV of each frame it sends."""

    def __init__(self, bits: int) -> None:
        self.modulus = 1 << bits
        self.last: int | None = None

    def next(self, counter: int, now_ms: int) -> int:
        """The smallest FV with low bits `counter` at or after both the clock's rounding
        window and the previous frame's FV (equal: the same frame again)."""
        m = self.modulus
        floor = now_ms - (m // 2 - 1)
        if self.last is not None and self.last > floor:
            floor = self.last
        fv = floor + (counter - floor) % m
        self.last = fv
        return fv


@dataclass
class RxFreshness:
    """Receiver side of one message: the last FV accepted, and the candidates of a frame."""

    bits: int
    last: int | None = None
    modulus: int = field(init=False)

    def __post_init__(self) -> None:
        self.modulus = 1 << self.bits

    def candidates(self, counter: int, now_ms: int) -> Iterator[int]:
        """FVs with low bits `counter` the frame may carry, the likeliest first (module
        doc): outward from the clock, or from just after the last FV accepted when that is
        ahead of the clock."""
        m = self.modulus
        high = now_ms + SKEW_MS
        low = now_ms - MAX_AGE_MS
        expected = now_ms
        if self.last is not None:
            high = max(high, self.last + AHEAD_WRAPS * m)
            low = max(low, self.last)
            expected = max(expected, self.last + 1)
        nearest = expected + (counter - expected + m // 2) % m - m // 2
        above, below = nearest, nearest - m
        while above <= high or below >= low:
            if low <= above <= high:
                yield above
            if low <= below <= high:
                yield below
            above += m
            below -= m

    def accept(self, fv: int) -> None:
        if self.last is None or fv > self.last:
            self.last = fv


class AuthLog:
    """The lines of one message's failures: the first at once, then the count at most every
    `AUTH_LOG_EVERY_S` while they go on (a rogue sender floods; the log must not)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.total = 0
        self._unlogged = 0
        self._logged_at: float | None = None

    def failure(self, level: int, text: str) -> None:
        self.total += 1
        now = self._clock()
        if self._logged_at is None or now - self._logged_at >= AUTH_LOG_EVERY_S:
            if self._unlogged:
                text = f"{text} ({self._unlogged} more since the last line)"
            else:
                text = f"{text}; further failures are counted"
            log.log(level, "%s", text)
            self._logged_at = now
            self._unlogged = 0
        else:
            self._unlogged += 1


class SecOCSession:
    """One node's authentication: its key (None: off) and its freshness, per message.

    A `Codec` given a session (`Codec.with_session`) fills the MAC of every secured frame it
    encodes and verifies it in `decode_checked`; one session per node, since the freshness
    is the node's own.
    """

    def __init__(
        self,
        key: bytes | None,
        node: str,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.node = node
        self._auth = Authenticator(key) if key is not None else None
        self._clock = clock
        self._tx: dict[int, TxFreshness] = {}
        self._rx: dict[int, RxFreshness] = {}
        self._logs: dict[int, AuthLog] = {}
        self.rejected: dict[str, int] = {}  # secured message → frames rejected

    @property
    def authenticated(self) -> bool:
        return self._auth is not None

    def _now_ms(self) -> int:
        return int(self._clock() / FV_UNIT_S)

    def protect(self, layout: SecuredLayout, data: bytearray, counter: int) -> None:
        """Write the MAC of `data` (its counter `counter`) into its MAC field."""
        if self._auth is None:
            return  # the codec's frame carries the unauthenticated CRC already
        tx = self._tx.get(layout.frame_id)
        if tx is None:
            tx = self._tx[layout.frame_id] = TxFreshness(layout.counter_bits)
        fv = tx.next(counter, self._now_ms())
        # What this node sent is as good as accepted: a copy of it played back later is
        # stale to this node too, so only a second sender's newer frame verifies here (a
        # duplicate node id, firmware.runtime.receive), never a replay of its own.
        self._rx_freshness(layout).accept(fv)
        tag = self._auth.tag(layout.frame_id, layout.authentic(data), fv, layout.mac_bytes)
        data[layout.mac_byte : layout.mac_byte + layout.mac_bytes] = tag

    def _rx_freshness(self, layout: SecuredLayout) -> RxFreshness:
        rx = self._rx.get(layout.frame_id)
        if rx is None:
            rx = self._rx[layout.frame_id] = RxFreshness(layout.counter_bits)
        return rx

    def verify(
        self, layout: SecuredLayout, data: bytes, counter: int, stamp: float | None = None
    ) -> bool:
        """True when `data`'s MAC verifies with a fresh FV (which is then the last one
        accepted); False, logged, otherwise. `stamp`: the frame's bus time stamp [s], which
        anchors the FV window when it is plausible (`MAX_BACKLOG_S`)."""
        auth = self._auth
        assert auth is not None, "verify() needs a key; without one the codec checks the CRC"
        rx = self._rx_freshness(layout)
        field = bytes(data[layout.mac_byte : layout.mac_byte + layout.mac_bytes])
        authentic = layout.authentic(data)
        wall = now = self._clock()
        if stamp is not None and 0.0 <= wall - stamp <= MAX_BACKLOG_S:
            now = stamp
        for fv in rx.candidates(counter, int(now / FV_UNIT_S)):
            tag = auth.tag(layout.frame_id, authentic, fv, layout.mac_bytes)
            if hmac.compare_digest(tag, field):
                rx.accept(fv)
                return True
        self.rejected[layout.name] = self.rejected.get(layout.name, 0) + 1
        late = wall - stamp if stamp is not None and stamp > 1e9 else 0.0  # a Unix time?
        if late > MAX_BACKLOG_S:
            text = (
                f"{layout.name} from {layout.sender} was read {late:.1f} s after it was sent: "
                "too late to verify, rejected (this node falls behind its bus)"
            )
        elif field == layout.unauthenticated_field(data):
            text = (
                f"{layout.name} from {layout.sender} carries no MAC, only the CRC of "
                "authentication off: start its sender without --no-auth, or this node with "
                "--no-auth on hardware without AES"
            )
        else:
            text = (
                f"authentication failed for {layout.name} from {layout.sender}: keys differ? "
                "Both sides need the same --secoc-key file (a forged or replayed frame fails "
                "the same way). Frame rejected"
            )
        self._log(layout).failure(logging.WARNING, self._about(layout, text))
        return False

    def crc_failed(self, layout: SecuredLayout) -> None:
        """Authentication off, and a secured frame failed its CRC: perhaps a MAC."""
        self.rejected[layout.name] = self.rejected.get(layout.name, 0) + 1
        text = (
            f"{layout.name} from {layout.sender} fails the CRC of authentication off: does "
            "its sender authenticate? This node runs with --no-auth"
        )
        self._log(layout).failure(logging.WARNING, self._about(layout, text))

    def _log(self, layout: SecuredLayout) -> AuthLog:
        entry = self._logs.get(layout.frame_id)
        if entry is None:
            entry = self._logs[layout.frame_id] = AuthLog()
        return entry

    def _about(self, layout: SecuredLayout, text: str) -> str:
        return f"Node({self.node}): {text}"
