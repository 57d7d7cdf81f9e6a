"""Authenticated frames, AUTOSAR SecOC style: a truncated AES-CMAC over ID, payload, freshness.

CRC-8 and a 4-bit counter (`can_db.e2e`) catch noise; anyone on the bus computes them too.
A message whose DBC has a ``*_MAC`` signal is *secured*: its sender appends the first bits
of ``AES-CMAC(key, DataID ‖ authentic payload ‖ FV)`` and every receiver recomputes it,
with a 128-bit key shared by the boards of one scooter (`escooter.keys`).

- DataID (SecOCDataId), two bytes, big-endian: the 11-bit CAN ID for the message's DBC
  sender, so a MAC of one message is no MAC of another. A node that may send the message in
  its sender's place (`can_db.SUBSTITUTES`: the hot-standby master for MASTER) has a slot of
  its own, ``(its node id << 11) | CAN ID``: a receiver tells the two apart by the slot that
  verifies (`SecOCSession.source`), and neither's frame verifies as the other's.
- Authentic payload: every byte of the frame but the MAC's own, in byte order.
- FV, the freshness value: 64 bits, big-endian. It is time-based (SecOC's "timestamp"
  freshness, with the host's clock in place of a vehicle's synchronised global time):
  the sender's wall clock in milliseconds, moved to the nearest value whose low bits equal
  the frame's E2E rolling counter (``*_COUNTER``, tick mod 16 for the cyclic messages, +1
  per frame for the sporadic EMCY), and never below the FV of its previous frame, so frames
  sent within one millisecond get distinct FVs. Only those low bits travel (SecOC's
  truncated freshness value): the counter, unchanged, so the lock-step logic that reads it
  as tick mod 16 is untouched.
- The receiver rebuilds the full FV from the counter, the frame's bus time stamp (or its
  own clock, where the stamp is on another clock) and what it accepted of that message in
  that slot, and tries few candidates (each one more chance for a random MAC): the FVs with
  those low bits within `SKEW_MS` of the time stamp, and within `AHEAD_WRAPS` counter wraps
  of the highest FV accepted (a sender whose burst ran ahead of its clock, lock-step faster
  than real time), the likeliest first. Normally the first one verifies.
- Anti-replay window (as IPsec's and DTLS's, RFC 4303 §3.4.3, RFC 6347 §4.1.2.6): the
  highest FV accepted and a bitmap of the FVs accepted within `REPLAY_WINDOW_MS` below it.
  A candidate already accepted, or older than the window, is not tried; one not accepted
  yet is, even below the highest. So a forged frame whose MAC matched by chance is taken
  once and changes one sample: its FV, even ahead of the clock, never makes the genuine
  stream's next FVs stale (a window that only moved forward did: one forgery 64 ms ahead
  locked the genuine frames out for as long).

Accepted once per FV: a replayed old log carries FVs older than the window or the clock
(rejected), and a rogue sender without the key gets a 24-bit MAC right once in 16.7
million tries per candidate (`scripts/forgery_odds.py` prints the odds of every secured
message). The one exception is the frame accepted last, again, byte for byte (a lock-step
tick re-sent): it costs no CMAC, is no new data, and comes back as accepted with
`SecOCSession.repeat` set, so the E2E check sees it as "repeated" (a real-time receiver
refuses it: `firmware.runtime.receive`). Frames that fail are rejected with the reason
"auth", counted per message (`SecOCSession.rejected`) and logged (once, then counted:
`can_db.log_repeats`), naming the message and its DBC sender.

Authentication off (`SecOCSession` without a key, for hardware without AES): the MAC field
carries the CRC-8 SAE J1850 of `can_db.e2e` in its first byte and zeros in the others, so
noise is still caught; that is also what a `Codec` without a session reads and writes.
"""

from __future__ import annotations

import hmac
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

import can_db
from can_db.e2e import crc8_j1850
from can_db.log_repeats import RepeatedLine

log = logging.getLogger(__name__)

KEY_BYTES = 16  # AES-128, as SecOC's CMAC profiles
FV_BYTES = 8  # the full freshness value in the MAC's input
FV_UNIT_S = 0.001  # one FV step: a millisecond of the sender's clock
DATA_ID_BYTES = 2  # SecOCDataId
# A substitute sender's DataID: its node id above the 11 bits of the CAN ID.
SLOT_SHIFT = 11
# Clock difference (and rounding to the counter's low bits) tolerated between a sender and
# its receivers: the FV is within half a counter wrap of the sender's clock, and a board on
# another host keeps its clock to a few ms (NTP). Candidates on the clock's side come from
# within this much of it.
SKEW_MS = 24
# How far past the highest FV accepted a frame's may be, in counter wraps: a sender that
# sent a burst (a backlog of ticks after a stall, or lock-step faster than real time) runs
# ahead of its clock by one FV per frame, and a receiver that lost up to 2 wraps - 1 frames
# of that burst must still find the next one. Each wrap is one more candidate.
AHEAD_WRAPS = 2
# The anti-replay window below the highest FV accepted: an FV not accepted yet within it is
# still taken. It must outlast how far a forged frame's FV may run ahead of the genuine
# stream (SKEW_MS + AHEAD_WRAPS wraps, 56 ms a forgery): only many forgeries within it
# stacked on one another, at odds of 2^-16 a candidate, could push the highest further.
REPLAY_WINDOW_MS = 1024
# A stream whose highest FV accepted is at most this far behind the clock: a frame's FV lies
# between them (a sender slower than real time, lock-step on a slow machine, advances its FV
# by more than SKEW_MS a frame, and a frame encoded then held before it went out is older
# than its stamp), so those FVs are candidates too. A live stream's gap is one period (no
# candidate beyond the SKEW_MS span); a stream silent for longer gets none.
STREAM_GAP_MS = 256
# A frame's bus time stamp at most this far behind the receiver's clock anchors its FV
# window (a receiver reading a backlog late still finds the FV at once); one further back,
# or ahead, is on another clock (an adapter's own, the in-process bus's counter): the
# receiver's clock anchors then.
MAX_BACKLOG_S = 5.0
AUTH_LOG_EVERY_S = 1.0  # failures after the first are logged as counts, at most this often


def slot_data_id(frame_id: int, slot: str, sender: str) -> int:
    """The SecOC DataID of message `frame_id` sent by `slot`: the CAN ID for its DBC
    `sender` (the MACs of before slots existed), ``node id << 11 | CAN ID`` for another."""
    if slot == sender:
        return frame_id
    return (can_db.NODE_IDS[slot] << SLOT_SHIFT) | frame_id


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
    # The DataID slots a receiver tries, the DBC sender's first, then its substitutes'
    # (`can_db.SUBSTITUTES`), each as (node, DataID).
    slots: tuple[tuple[str, int], ...] = ()
    periodic: bool = False  # a cycle time in the DBC: a stream, not sporadic frames

    def slot_of(self, node: str) -> tuple[str, int]:
        """The slot `node` sends in: its own where it may substitute for the sender, else
        the sender's (a tool or bench holding the key)."""
        for slot in self.slots:
            if slot[0] == node:
                return slot
        return self.slots[0] if self.slots else (self.sender, self.frame_id)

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

    def tag(self, data_id: int, authentic: bytes, fv: int, length: int) -> bytes:
        """The first `length` bytes of CMAC(DataID ‖ authentic ‖ FV)."""
        mac = self._base.copy()
        mac.update(
            data_id.to_bytes(DATA_ID_BYTES, "big") + authentic + fv.to_bytes(FV_BYTES, "big")
        )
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


class RxFreshness:
    """Receiver side of one message in one slot: the anti-replay window (the highest FV
    accepted, a bitmap of those accepted below it) and the candidates of a frame."""

    def __init__(
        self, bits: int, window: int = REPLAY_WINDOW_MS, first_reach_ms: int = SKEW_MS
    ) -> None:
        self.modulus = 1 << bits
        self.window = window
        # How far behind the clock a first frame may be, with nothing accepted yet.
        self.first_reach_ms = first_reach_ms
        self.highest: int | None = None
        self._seen = 0  # bit i: FV highest − i was accepted (i < window)
        self.latest: bytes | None = None  # the frame accepted last (a re-sent one is that)

    def seen(self, fv: int) -> bool:
        """Accepted already, or too old to tell (below the window)."""
        highest = self.highest
        if highest is None or fv > highest:
            return False
        age = highest - fv
        return age >= self.window or bool(self._seen >> age & 1)

    def candidates(self, counter: int, now_ms: int) -> list[int]:
        """FVs with low bits `counter` the frame may carry and that were not accepted yet,
        the likeliest first (module doc): within `SKEW_MS` of the clock, within
        `AHEAD_WRAPS` wraps of the highest FV accepted, on both sides (a stream that runs
        ahead of the clock, lock-step faster than real time, follows its highest FV: one a
        forgery pushed ahead must not lose it), and between the highest FV and the clock
        while that gap is within `STREAM_GAP_MS` (a sender slower than real time); with
        nothing accepted yet, back to `first_reach_ms` behind the clock."""
        m = self.modulus
        highest = self.highest
        back = SKEW_MS if highest is not None else self.first_reach_ms
        spans = [(now_ms - back, now_ms + SKEW_MS)]
        expected = now_ms
        if highest is not None:
            reach = AHEAD_WRAPS * m
            spans.append((highest - reach + 1, highest + reach))
            expected = max(expected, highest + 1)
            if 0 < now_ms - highest <= STREAM_GAP_MS:
                spans.append((highest + 1, now_ms))
        floor = highest - self.window + 1 if highest is not None else None
        found = set()
        for low, high in spans:
            if floor is not None:
                low = max(low, floor)
            fv = low + (counter - low) % m
            while fv <= high:
                if not self.seen(fv):
                    found.add(fv)
                fv += m
        return sorted(found, key=lambda fv: (abs(fv - expected), fv))

    def accept(self, fv: int, data: bytes | None = None) -> None:
        """`fv` verified (or was sent by this node): never again."""
        highest = self.highest
        if highest is None or fv > highest:
            shift = fv - highest if highest is not None else self.window
            kept = (self._seen << shift) & ((1 << self.window) - 1) if shift < self.window else 0
            self._seen = kept | 1
            self.highest = fv
        else:
            self._seen |= 1 << (highest - fv)
        self.latest = data


class AuthLog:
    """The lines of one message's failures: the first at once, then the count at most every
    `AUTH_LOG_EVERY_S` while they go on (a rogue sender floods; the log must not), and
    `flush` says how many came after the last line."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._line = RepeatedLine(log, AUTH_LOG_EVERY_S)

    @property
    def total(self) -> int:
        return self._line.total

    def failure(self, level: int, text: str) -> None:
        self._line.emit(self._clock(), level, text)

    def flush(self) -> bool:
        return self._line.flush(self._clock())


class SecOCSession:
    """One node's authentication: its key (None: off) and its freshness, per message.

    A `Codec` given a session (`Codec.with_session`) fills the MAC of every secured frame it
    encodes and verifies it in `decode_checked`; one session per node, since the freshness
    is the node's own. After each `verify`, `source` names the slot's node that verified the
    frame (None when it failed) and `repeat` says whether it was the latest accepted frame
    again, byte for byte.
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
        self._rx: dict[tuple[int, str], RxFreshness] = {}
        self._logs: dict[int, AuthLog] = {}
        self.rejected: dict[str, int] = {}  # secured message → frames rejected
        self.source: str | None = None  # the last verify's slot (module doc)
        self.repeat = False  # the last verify's frame was the latest accepted again
        self.cmacs = 0  # CMACs computed by verify: what frames cost this node

    @property
    def authenticated(self) -> bool:
        return self._auth is not None

    def _now_ms(self) -> int:
        return int(self._clock() / FV_UNIT_S)

    def protect(self, layout: SecuredLayout, data: bytearray, counter: int) -> None:
        """Write the MAC of `data` (its counter `counter`) into its MAC field, in this
        node's slot (`SecuredLayout.slot_of`)."""
        if self._auth is None:
            return  # the codec's frame carries the unauthenticated CRC already
        tx = self._tx.get(layout.frame_id)
        if tx is None:
            tx = self._tx[layout.frame_id] = TxFreshness(layout.counter_bits)
        fv = tx.next(counter, self._now_ms())
        slot, data_id = layout.slot_of(self.node)
        tag = self._auth.tag(data_id, layout.authentic(data), fv, layout.mac_bytes)
        data[layout.mac_byte : layout.mac_byte + layout.mac_bytes] = tag
        # What this node sent is as good as accepted: a copy of it played back later is
        # stale to this node too, so only a second sender's newer frame verifies here (a
        # duplicate node id, firmware.runtime.receive), never a replay of its own.
        rx = self._rx_freshness(layout, slot)
        if not rx.seen(fv):
            rx.accept(fv)  # no bytes: a copy of this node's frame is no repeat to it

    def _rx_freshness(self, layout: SecuredLayout, slot: str) -> RxFreshness:
        key = (layout.frame_id, slot)
        rx = self._rx.get(key)
        if rx is None:
            # A stream's first frame, in its sender's own slot, may have been held while its
            # node started (`STREAM_GAP_MS`); a sporadic message's, or a substitute's slot,
            # which waits idle for a takeover, gets no such reach: it would only add
            # candidates for every forged frame until then.
            stream = layout.periodic and slot == layout.sender
            reach = STREAM_GAP_MS if stream else SKEW_MS
            rx = self._rx[key] = RxFreshness(layout.counter_bits, first_reach_ms=reach)
        return rx

    def verify(
        self, layout: SecuredLayout, data: bytes, counter: int, stamp: float | None = None
    ) -> bool:
        """True when `data`'s MAC verifies in one of the message's slots with an FV not
        accepted before (which is then accepted) or `data` is the latest accepted frame
        again (`repeat`); False, counted and logged, otherwise. `source`: the slot's node.
        `stamp`: the frame's bus time stamp [s], which anchors the FV window when it is
        plausible (`MAX_BACKLOG_S`)."""
        auth = self._auth
        assert auth is not None, "verify() needs a key; without one the codec checks the CRC"
        self.source = None
        self.repeat = False
        data = bytes(data)
        field = data[layout.mac_byte : layout.mac_byte + layout.mac_bytes]
        authentic = layout.authentic(data)
        wall = now = self._clock()
        if stamp is not None and 0.0 <= wall - stamp <= MAX_BACKLOG_S:
            now = stamp
        now_ms = int(now / FV_UNIT_S)
        slots = layout.slots or ((layout.sender, layout.frame_id),)
        for slot, _ in slots:
            rx = self._rx.get((layout.frame_id, slot))
            if rx is not None and rx.latest == data:
                self.source, self.repeat = slot, True
                return True
        # The DBC sender's slot first (the usual sender), then the substitutes', each with
        # its own window: a frame that verifies nowhere costs every slot's candidates.
        for slot, data_id in slots:
            rx = self._rx_freshness(layout, slot)
            for fv in rx.candidates(counter, now_ms):
                self.cmacs += 1
                tag = auth.tag(data_id, authentic, fv, layout.mac_bytes)
                if hmac.compare_digest(tag, field):
                    rx.accept(fv, data)
                    self.source = slot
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

    def replayed(self, layout: SecuredLayout) -> None:
        """A receiver refused the latest accepted frame again (`repeat`): in real time no
        sender repeats a frame byte for byte, so it is a replay; counted and logged as a
        failure."""
        self.rejected[layout.name] = self.rejected.get(layout.name, 0) + 1
        text = (
            f"{layout.name} from {self.source or layout.sender} came again byte for byte: a "
            "replay of its latest frame, rejected"
        )
        self._log(layout).failure(logging.WARNING, self._about(layout, text))

    def crc_failed(self, layout: SecuredLayout) -> None:
        """Authentication off, and a secured frame failed its CRC: perhaps a MAC."""
        self.rejected[layout.name] = self.rejected.get(layout.name, 0) + 1
        text = (
            f"{layout.name} from {layout.sender} fails the CRC of authentication off: does "
            "its sender authenticate? This node runs with --no-auth"
        )
        self._log(layout).failure(logging.WARNING, self._about(layout, text))

    def flush_logs(self) -> None:
        """Log how many failures came after each message's last line (at the node's stop,
        or whenever a summary is due)."""
        for entry in self._logs.values():
            entry.flush()

    def _log(self, layout: SecuredLayout) -> AuthLog:
        entry = self._logs.get(layout.frame_id)
        if entry is None:
            entry = self._logs[layout.frame_id] = AuthLog(self._clock)
        return entry

    def _about(self, layout: SecuredLayout, text: str) -> str:
        return f"Node({self.node}): {text}"
