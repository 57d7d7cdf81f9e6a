"""CiA 301's NMT node control as the DBC has it: NMT_NODE_CONTROL, ID 0, a command
specifier and the node id it is for (0 = all nodes). The HMI sends RESET_NODE to all nodes
on a 2 s press of its button (`firmware.boards.hmi`), a host tool as
`cansend vcan0 000#8100` (`escooter nmt reset`); a wheel acts on the resets
(RESET_NODE, RESET_COMMUNICATION) addressed to it, `firmware.boards.wheel`."""

from __future__ import annotations

from collections.abc import Mapping

from can_db import NODE_IDS, load_vehicle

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


def command_for(signals: Mapping[str, float], node: str) -> str | None:
    """The command (by its DBC name) of a decoded NMT frame addressed to `node` (its node
    id, or 0 = all); None when it is for another node."""
    if int(signals["NODE_ID"]) not in (NMT_ALL_NODES, NODE_IDS[node]):
        return None
    return NMT_COMMANDS.get(int(signals["COMMAND"]), str(signals["COMMAND"]))
