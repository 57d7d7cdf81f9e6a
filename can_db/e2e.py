"""End-to-end protection of frames: CRC-8 SAE J1850 and rolling counters (AUTOSAR E2E style).

A message is *protected* when it has a signal named ``*_CRC`` (8 bits, byte-aligned); it
also carries a ``*_COUNTER`` (rolling, 4 bits). The CRC is CRC-8 SAE J1850 (`crc8_j1850`)
over every payload byte except the CRC's own byte, in byte order 0, 1, …, DLC−1. In the
vehicle DBC the CRC is always the last byte, so the CRC covers bytes 0 … DLC−2.
`can_db.codec.Codec` fills the CRC when it encodes and checks it when it decodes.

The sender owns a `RollingCounter` per message and passes its value; the receiver owns a
`CounterCheck` per message and feeds it the decoded counter of every frame that passed
`Codec.check`.

A *secured* message has a ``*_MAC`` signal in place of the CRC (`can_db.secoc`); without
authentication its first byte carries this CRC, over the other bytes, the rest zero.
"""

from __future__ import annotations

import enum

CRC_SUFFIX = "_CRC"
COUNTER_SUFFIX = "_COUNTER"
# A secured message's MAC (`can_db.secoc`): in place of the CRC, filled by the codec too.
MAC_SUFFIX = "_MAC"
# The signals a sender never gives: the codec computes them.
FILLED_SUFFIXES = (CRC_SUFFIX, MAC_SUFFIX)


def _crc8_j1850_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _crc8_j1850_table()  # crc8_j1850's lookup table


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, not reflected, xor-out 0xFF.

    Check value: crc8_j1850(b"123456789") == 0x4B. Table-driven (one lookup per byte).
    """
    crc = 0xFF
    table = CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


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

    def follow(self, sent: int) -> None:
        """A frame went out with counter `sent` (maybe not this counter's value): the next
        one follows it."""
        self._value = (sent + 1) % self.modulus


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
