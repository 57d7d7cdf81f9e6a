"""SocketCAN's error frames (linux/can/error.h): the classes in their ID, and their names.

An error frame is no frame on the wire: a CAN controller's driver makes it to tell its
host what the controller saw or became (bus-off, error-passive, a restart). python-can
hands one over as ``Message(is_error_frame=True)`` whose ``arbitration_id`` holds these
class bits (``CAN_ERR_FLAG`` itself is only in the raw ``can_id`` and in candump's log).
Whether the error frames of a given bus object describe its own controller is
`firmware.runtime.bus.error_frame_is_own`'s call, nowhere else.
"""

from __future__ import annotations

import can

CAN_ERR_FLAG = 0x2000_0000  # in a raw can_id (and candump's log): an error frame
CAN_ERR_MASK = 0x1FFF_FFFF  # the class bits' room in the ID

CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004  # controller problems: data[1] says which (warning, passive, ...)
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

_CLASS_NAMES = (
    (CAN_ERR_TX_TIMEOUT, "tx-timeout"),
    (CAN_ERR_LOSTARB, "lost-arbitration"),
    (CAN_ERR_CRTL, "controller"),
    (CAN_ERR_PROT, "protocol"),
    (CAN_ERR_TRX, "transceiver"),
    (CAN_ERR_ACK, "no-ack"),
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_BUSERROR, "bus-error"),
    (CAN_ERR_RESTARTED, "restarted"),
    (CAN_ERR_CNT, "counters"),
)


def error_classes(msg: can.Message) -> str:
    """The classes an error frame's ID carries, for a log line: ``bus-off+restarted``."""
    names = [name for bit, name in _CLASS_NAMES if msg.arbitration_id & bit]
    return "+".join(names) or "no class"


def candump_id(msg: can.Message) -> int:
    """The ID candump writes for an error frame: ``CAN_ERR_FLAG`` with its classes
    (``20000040`` for a bus-off)."""
    return CAN_ERR_FLAG | (msg.arbitration_id & CAN_ERR_MASK)
