"""The loopback bus's wire: the datagram format, and the kernel filter that reads it.

A datagram is one CAN frame or a burst of up to `MAX_BURST_FRAMES`, each a fixed header
(`HEADER`) then its data bytes. The offsets are fixed so that a classic BPF program on
the receiving socket (`kernel_filter`, ``SO_ATTACH_FILTER``) can read each frame's ID,
flags, sender and length, and drop in the kernel what no acceptance filter takes and the
echo of the bus's own frames, before they wake the process
(`firmware.runtime.loopback.LoopbackMulticastBus.set_filters`).
"""

from __future__ import annotations

import struct

import can

FORMAT_VERSION = 3
#: A datagram is one frame or a burst of them, each this header then its data bytes. Fixed
#: offsets, so that the kernel's filter can read the ID, the sender and the length of each
#: (see `kernel_filter`). The data length is not the DLC: a remote frame has a DLC and no
#: data.
HEADER = struct.Struct("!BBBBIQd")  # version, flags, dlc, data length, ID, sender, time
VERSION_AT, FLAGS_AT, LENGTH_AT, ID_AT, SENDER_AT = 0, 1, 3, 4, 8
#: Frames per datagram at most: what the kernel's filter looks at (a longer `send_burst`
#: goes out in several datagrams).
MAX_BURST_FRAMES = 8
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 0x01, 0x02, 0x04
FLAG_FD, FLAG_BRS, FLAG_ESI = 0x08, 0x10, 0x20


# Classic BPF (linux/filter.h): the opcodes used, and where the datagram starts. A UDP
# socket's filter sees the packet from the UDP header (8 bytes) on. The loads are indexed
# (BPF_IND: at X + k), X holding where the frame at hand starts.
_BPF_LD_W, _BPF_LD_B, _BPF_LD_LEN = 0x40, 0x50, 0x80  # BPF_LD|BPF_W|BPF_IND, B|IND, W|LEN
_BPF_LDX_IMM, _BPF_TAX = 0x01, 0x07  # X = k; X = A
_BPF_ADD, _BPF_ADD_X, _BPF_AND = 0x04, 0x0C, 0x54  # A += k, A += X, A &= k
_BPF_JEQ, _BPF_JSET, _BPF_JGT_X, _BPF_RET = 0x15, 0x45, 0x2D, 0x06  # JMP ..|K, JGT|X; RET|K
_UDP_HEADER = 8
_ACCEPT, _DROP = 0xFFFF_FFFF, 0


def kernel_filter(
    filters: can.typechecking.CanFilters | None, own_sender: int | None
) -> list[tuple[int, int, int, int]]:
    """The BPF program that does in the kernel what `BusABC._matches_filters` does in Python,
    and drops the echo of `own_sender`'s frames: a datagram passes when one of its frames
    would (the bus filters the others in Python). Datagrams that are not frames of this
    format pass, for `_decode` to count and report; error frames pass, as python-can's
    filters do not apply to them on SocketCAN either."""
    prog = [
        (_BPF_LDX_IMM, 0, 0, _UDP_HEADER),
        (_BPF_LD_B, 0, 0, VERSION_AT),
        (_BPF_JEQ, 1, 0, FORMAT_VERSION),
        (_BPF_RET, 0, 0, _ACCEPT),
    ]
    if own_sender is not None:  # one sender per datagram: its first frame says who
        prog += [
            (_BPF_LD_W, 0, 0, SENDER_AT),
            (_BPF_JEQ, 0, 3, own_sender >> 32),
            (_BPF_LD_W, 0, 0, SENDER_AT + 4),
            (_BPF_JEQ, 0, 1, own_sender & 0xFFFF_FFFF),
            (_BPF_RET, 0, 0, _DROP),
        ]
    if not filters:
        return [*prog, (_BPF_RET, 0, 0, _ACCEPT)]
    for _ in range(MAX_BURST_FRAMES):  # unrolled: classic BPF jumps forward only
        prog += [
            (_BPF_LD_B, 0, 0, FLAGS_AT),
            (_BPF_JSET, 0, 1, FLAG_ERROR),
            (_BPF_RET, 0, 0, _ACCEPT),
        ]
        for f in filters:
            mask = int(f["can_mask"]) & 0x1FFF_FFFF
            match = [
                (_BPF_LD_W, 0, 0, ID_AT),
                (_BPF_AND, 0, 0, mask),
                (_BPF_JEQ, 0, 0, int(f["can_id"]) & mask),  # jf: to the next filter, below
            ]
            if "extended" in f:
                wanted = FLAG_EXTENDED if f["extended"] else 0
                match += [
                    (_BPF_LD_B, 0, 0, FLAGS_AT),
                    (_BPF_AND, 0, 0, FLAG_EXTENDED),
                    (_BPF_JEQ, 0, 1, wanted),
                ]
            match.append((_BPF_RET, 0, 0, _ACCEPT))
            op, jt, _, k = match[2]
            match[2] = (op, jt, len(match) - 3, k)
            prog += match
        # No filter took this frame: X moves past it, and the datagram is dropped unless
        # another frame follows.
        prog += [
            (_BPF_LD_B, 0, 0, LENGTH_AT),
            (_BPF_ADD, 0, 0, HEADER.size),
            (_BPF_ADD_X, 0, 0, 0),
            (_BPF_TAX, 0, 0, 0),
            (_BPF_LD_LEN, 0, 0, 0),
            (_BPF_JGT_X, 1, 0, 0),
            (_BPF_RET, 0, 0, _DROP),
        ]
    return [*prog, (_BPF_RET, 0, 0, _ACCEPT)]  # longer than unrolled: Python filters it
