"""A wheel's view of its master (`firmware.boards.wheel`): whose heartbeat stands for the
master's, what it last said, and whether the master is lost or back. Pure logic: the board
hands it the frames and the lapses the runtime reports, and makes the frames itself.

The master is MASTER, or the hot-standby MASTER_B once its EMCY TAKEOVER came
(`firmware.boards.standby`: its TORQUE_CMD continue the primary's sequence, so only the
watched heartbeat changes); then MASTER's silence is no fault, it was replaced. A board
already safe stays safe, latched: a takeover does not make it follow the standby.

The master's heartbeat, once heard, lapsing for 300 ms (unless its last one said STOPPED)
is the master lost, as a CANopen heartbeat consumer (CiA 301) monitors a node only once it
has heard it; the board then drives zero at once and says so. The loss is latched (issue 12
§5): a master back from a stall is not followed again silently. Only while the master
heartbeats OPERATIONAL again (`back`) may an NMT reset clear it; with the master still
missing the board refuses the reset.
"""

from __future__ import annotations

from collections.abc import Mapping

from can_db import emcy_name, heartbeat_name
from firmware.boards.base import NmtState, Received
from firmware.boards.redundancy import PRIMARY, STANDBY, takeover_code

MASTER_HEARTBEAT_TIMEOUT_S = 0.3
# The hot-standby master's frames (firmware/boards/standby.py): its EMCY TAKEOVER makes its
# heartbeat the one that stands for the master's.
STANDBY_FRAMES = frozenset({heartbeat_name(STANDBY), emcy_name(STANDBY)})


class MasterWatch:
    def __init__(self) -> None:
        # Whose heartbeat is the master's: PRIMARY (MASTER), or the hot-standby MASTER_B
        # once its EMCY TAKEOVER said it commands.
        self.node = PRIMARY
        self._heartbeat = heartbeat_name(PRIMARY)
        self.nmt: int | None = None  # the master's last heartbeat; None: never heard
        self._standby_nmt: int | None = None  # MASTER_B's last heartbeat
        self.lost = False  # active, latched: its heartbeat, once heard, lapsed
        self._alive = False  # its heartbeat heard and not lapsed since

    @staticmethod
    def heartbeats() -> Mapping[str, float]:
        """The heartbeats watched; MASTER_B's lapse matters only once it took over."""
        return {PRIMARY: MASTER_HEARTBEAT_TIMEOUT_S, STANDBY: MASTER_HEARTBEAT_TIMEOUT_S}

    @property
    def operational(self) -> bool:
        """The master's last heartbeat said OPERATIONAL (lapsed since or not)."""
        return self.nmt == NmtState.OPERATIONAL

    @property
    def back(self) -> bool:
        """The master (or the standby that took over) heartbeats OPERATIONAL, unlapsed."""
        return self._alive and self.operational

    def on_frame(self, rx: Received, safe: bool) -> bool:
        """A frame the board received (`safe`: the board is held safe). True: it was the
        master's heartbeat saying it is not OPERATIONAL (stopped, or not yet running: its
        silence is no fault, so the board's command watchdog disarms)."""
        name = rx.frame.name
        if name in STANDBY_FRAMES:
            self._from_standby(rx, safe)
        if name != self._heartbeat or rx.fault is not None:
            return False
        self.nmt = int(rx.frame.signals["NMT_STATE"])
        self._alive = True
        return not self.operational

    def _from_standby(self, rx: Received, safe: bool) -> None:
        """The hot-standby master's heartbeat, or its EMCY: TAKEOVER makes it the master
        whose heartbeat this board watches (its commands are TORQUE_CMD as the primary's,
        authenticated and in sequence; a board already safe stays safe, latched)."""
        if rx.fault is not None:
            return
        signals = rx.frame.signals
        if "NMT_STATE" in signals:
            self._standby_nmt = int(signals["NMT_STATE"])
        elif int(signals["ERROR_CODE"]) == takeover_code() and self.node == PRIMARY and not safe:
            self.node = STANDBY
            self._heartbeat = heartbeat_name(STANDBY)
            self.nmt = self._standby_nmt

    def lapsed(self, node: str) -> bool:
        """`node`'s heartbeat lapsed. True: that is the master lost, now latched; a fault only
        if it was heard and not STOPPED (a consumer monitors a node once it has heard it,
        CiA 301). The master is MASTER, or MASTER_B after its takeover (`_from_standby`):
        the other one's lapse is no fault."""
        if node != self.node:
            return False
        self._alive = False
        if self.nmt in (None, NmtState.STOPPED):
            return False
        self.lost = True
        return True

    def clear(self) -> None:
        """An NMT reset acted on (the master `back`): the loss is no longer latched."""
        self.lost = False
