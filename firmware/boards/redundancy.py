"""What the hot-standby master (`firmware.boards.standby`) and the boards that accept its
takeover (the wheels, the HMI) agree on: the two masters' node names and the emergency
code of a takeover. Its own module, so that the wheel and the HMI need not import the
standby (which imports the master)."""

from __future__ import annotations

import functools

import can_db

PRIMARY = "MASTER"  # the master that commands the wheels from power-up
STANDBY = "MASTER_B"  # the hot-standby master, node id 5
TAKEOVER = "TAKEOVER"  # EMCY_MASTER_B ERROR_CODE: it commands the wheels from now on
ERROR_CODE = "ERROR_CODE"


@functools.cache
def takeover_code() -> int:
    """The number of ERROR_CODE TAKEOVER in EMCY_MASTER_B (received frames carry numbers)."""
    signal = can_db.load_vehicle().get_message_by_name(can_db.emcy_name(STANDBY))
    choices = signal.get_signal_by_name(ERROR_CODE).choices or {}
    for number, name in choices.items():
        if str(name) == TAKEOVER:
            return int(number)
    raise KeyError(f"EMCY_MASTER_B.ERROR_CODE has no value {TAKEOVER!r}: the DBC changed")
