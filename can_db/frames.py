"""The frames the codec hands out and the errors it raises: `EncodedMessage` (a
`can.Message` with a cheap deep copy), `FrameError`, and the plant's 16-bit tick in
TICK_LOW (`tick_low`, `extend_tick`)."""

from __future__ import annotations

import copy

import can

TICK_LOW_BITS = 16  # the sample and drive frames of plant_io.dbc carry tick mod 2**16

SignalValues = dict[str, float | int]


class EncodedMessage(can.Message):
    """The `can.Message` that `Codec.encode` returns: the same frame, with a cheap deep copy.

    python-can's ``virtual`` bus deep-copies every frame it sends once per receiving queue;
    the generic `can.Message.__deepcopy__` copies the data through `copy`'s reduce protocol,
    which costs more than decoding the frame. This copies the fields directly, with a fresh
    ``data`` bytearray, so the copy is as independent as the generic one.
    """

    __slots__ = ()

    @classmethod
    def standard(cls, arbitration_id: int, data: bytes | bytearray) -> EncodedMessage:
        """``EncodedMessage(arbitration_id=…, data=…, is_extended_id=False)``, every other
        field at `can.Message`'s default, without the keyword-argument constructor."""
        msg = cls.__new__(cls)
        msg.timestamp = 0.0
        msg.arbitration_id = arbitration_id
        msg.is_extended_id = False
        msg.is_remote_frame = False
        msg.is_error_frame = False
        msg.channel = None
        msg.data = data if isinstance(data, bytearray) else bytearray(data)
        msg.dlc = len(msg.data)
        msg.is_fd = False
        msg.is_rx = True
        msg.bitrate_switch = False
        msg.error_state_indicator = False
        return msg

    def __deepcopy__(self, memo: dict[int, object] | None) -> EncodedMessage:
        channel = self.channel
        if not (channel is None or isinstance(channel, (str, int))):
            channel = copy.deepcopy(channel, memo)
        twin = EncodedMessage.__new__(EncodedMessage)
        twin.timestamp = self.timestamp
        twin.arbitration_id = self.arbitration_id
        twin.is_extended_id = self.is_extended_id
        twin.is_remote_frame = self.is_remote_frame
        twin.is_error_frame = self.is_error_frame
        twin.channel = channel
        twin.dlc = self.dlc
        twin.data = bytearray(self.data)
        twin.is_fd = self.is_fd
        twin.is_rx = self.is_rx
        twin.bitrate_switch = self.bitrate_switch
        twin.error_state_indicator = self.error_state_indicator
        return twin


class FrameError(ValueError):
    """A frame with a known ID that cannot be decoded; `reason` is one of check's reasons."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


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
