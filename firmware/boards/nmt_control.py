"""CiA 301's NMT node control as the DBC has it: NMT_NODE_CONTROL, ID 0, a command
specifier and the node id it is for (0 = all nodes). The HMI sends RESET_NODE to all nodes
on a 2 s press of its button (`firmware.boards.hmi`), a host tool as
`cansend vcan0 000#8100` (`escooter nmt reset`).

An NMT frame carries no MAC: anyone on the bus can send one. So a board that moves the
scooter (the master, a wheel) refuses every NMT command while the scooter balances and
reports it (EMCY NMT_REFUSED, once per flood, and NO_ERROR once the flood is over; the
refusals counted and logged with their count); at rest it acts on them as CiA 301 says
(`NmtGate`): START → OPERATIONAL, STOP → STOPPED, ENTER_PRE_OPERATIONAL →
PRE_OPERATIONAL (no process data in either), the resets → a boot-up message, then
OPERATIONAL."""

from __future__ import annotations

import logging
from collections.abc import Mapping

from can_db import NODE_IDS, emcy_name, load_vehicle
from can_db.log_repeats import RepeatedLine
from firmware.boards.attack_report import AttackReport
from firmware.boards.base import VEHICLE, Frame, NmtState, Received

log = logging.getLogger(__name__)

NMT_COMMAND = "NMT_NODE_CONTROL"
# Command specifiers by name (the DBC's), and the resets.
NMT_COMMANDS: Mapping[int, str] = {
    int(k): str(v)
    for k, v in load_vehicle()
    .get_message_by_name(NMT_COMMAND)
    .get_signal_by_name("COMMAND")
    .choices.items()
}
NMT_RESETS = frozenset({"RESET_NODE", "RESET_COMMUNICATION"})
NMT_ALL_NODES = 0
REFUSAL_LOG_EVERY_S = 1.0  # refusals after the first are logged as counts
# The emergency a board sends of a refusal: register 0 (no fault of its own), AUTH (what
# the command lacked).
REFUSAL: Mapping[str, str | int] = {
    "ERROR_CODE": "NMT_REFUSED",
    "ERROR_REGISTER": 0,
    "FAULT_NODE": 0,
    "FAULT_DETAIL": "AUTH",
}
_STATE_AFTER = {
    "START": NmtState.OPERATIONAL,
    "STOP": NmtState.STOPPED,
    "ENTER_PRE_OPERATIONAL": NmtState.PRE_OPERATIONAL,
}


def command_for(signals: Mapping[str, float], node: str) -> str | None:
    """The command (by its DBC name) of a decoded NMT frame addressed to `node` (its node
    id, or 0 = all); None when it is for another node."""
    if int(signals["NODE_ID"]) not in (NMT_ALL_NODES, NODE_IDS[node]):
        return None
    return NMT_COMMANDS.get(int(signals["COMMAND"]), str(signals["COMMAND"]))


class NmtGate:
    """One board's NMT commands: which are for it, the refusals while it balances (said
    once per flood, logged with their count), what it acted on."""

    RESETS = NMT_RESETS

    def __init__(self, node: str, attack: AttackReport) -> None:
        self.node = node
        # The board's report of the attacks on it: a refusal is said once per flood, and
        # the board's NO_ERROR follows once the flood is over.
        self._attack = attack
        self.acted = 0  # commands acted on (at rest)
        # Stopped or pre-operational by an NMT command: no process data until START or a
        # reset (CiA 301).
        self.halted = False
        self.refused = 0  # commands refused (balancing)
        self._refusals = RepeatedLine(log, REFUSAL_LOG_EVERY_S)

    def command(self, rx: Received) -> str | None:
        """The command of an NMT frame for this node; None for a bad frame or another
        node's."""
        if rx.fault is not None:
            log.warning("%s: NMT command ignored: bad frame (%s)", self.node, rx.fault)
            return None
        command = command_for(rx.frame.signals, self.node)
        if command is not None and command not in NMT_RESETS and command not in _STATE_AFTER:
            log.warning("%s: NMT command %s ignored: not a CiA 301 command", self.node, command)
            return None
        return command

    def admit(self, rx: Received, balancing: bool, now: float) -> tuple[str | None, bool]:
        """An NMT frame: (the command to act on, None if none; whether to say a refusal on
        the bus, `REFUSAL`). While the board balances every command is refused."""
        command = self.command(rx)
        if command is None:
            return None, False
        if balancing:
            return None, self.refuse(command, now)
        self.accept(command)
        return command, False

    def refusal(self) -> Frame:
        """The emergency this board sends of a refusal (`REFUSAL`)."""
        return Frame(VEHICLE, emcy_name(self.node), dict(REFUSAL))

    def refuse(self, command: str, now: float) -> bool:
        """Refuse `command` (the scooter balances). True: say it on the bus (the first of
        a flood)."""
        self.refused += 1
        first = self._attack.seen("NMT", now)
        self._refusals.emit(
            now,
            logging.WARNING,
            f"{self.node}: NMT {command} refused: the scooter is balancing and an NMT frame "
            "carries no MAC",
        )
        return first

    def accept(self, command: str) -> None:
        self.acted += 1
        self.halted = command in ("STOP", "ENTER_PRE_OPERATIONAL")
        log.info("%s: NMT %s at rest", self.node, command)

    @staticmethod
    def state_after(command: str) -> NmtState:
        """The NMT state a START, STOP or ENTER_PRE_OPERATIONAL leads to."""
        return _STATE_AFTER[command]
