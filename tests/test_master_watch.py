"""A wheel's view of its master (`firmware.boards.master_watch.MasterWatch`), alone: which
node's heartbeat is watched, which lapse is the master lost, and when it is back.

Frames go in as the runtime decodes them (NMT_STATE and ERROR_CODE as numbers)."""

from __future__ import annotations

from firmware.boards.base import VEHICLE, Frame, NmtState, Received
from firmware.boards.master_watch import MASTER_HEARTBEAT_TIMEOUT_S, MasterWatch
from firmware.boards.nmt_control import NMT_RESETS, command_for
from firmware.boards.redundancy import takeover_code


def heartbeat(node: str, state: NmtState, fault: str | None = None) -> Received:
    return Received(Frame(VEHICLE, f"HEARTBEAT_{node}", {"NMT_STATE": int(state)}), fault=fault)


def takeover() -> Received:
    """MASTER_B's EMCY TAKEOVER: it commands the wheels from now on."""
    signals = {"ERROR_CODE": takeover_code(), "ERROR_REGISTER": 0, "FAULT_NODE": 1}
    return Received(Frame(VEHICLE, "EMCY_MASTER_B", signals))


def operational_watch() -> MasterWatch:
    w = MasterWatch()
    assert not w.on_frame(heartbeat("MASTER", NmtState.OPERATIONAL), safe=False)
    assert w.back and w.operational and w.node == "MASTER"
    return w


def test_both_masters_heartbeats_are_watched_with_the_300_ms_timeout() -> None:
    assert MasterWatch().heartbeats() == {"MASTER": 0.3, "MASTER_B": 0.3}
    assert MASTER_HEARTBEAT_TIMEOUT_S == 0.3


def test_a_lapse_after_operational_is_the_master_lost_and_latched() -> None:
    w = operational_watch()
    assert w.lapsed("MASTER") and w.lost and not w.back
    # Its heartbeat back: the loss stays latched until a reset clears it.
    w.on_frame(heartbeat("MASTER", NmtState.OPERATIONAL), safe=True)
    assert w.lost and w.back
    w.clear()
    assert not w.lost and w.back


def test_a_master_never_heard_or_stopped_is_not_lost() -> None:
    assert not MasterWatch().lapsed("MASTER")  # CiA 301: monitored once heard
    w = operational_watch()
    # STOPPED (or pre-operational): True, the board's watchdog disarms.
    assert w.on_frame(heartbeat("MASTER", NmtState.STOPPED), safe=False)
    assert not w.operational and not w.back
    assert not w.lapsed("MASTER") and not w.lost
    # Pre-operational is not stopped: its lapse is a fault, though it is not back.
    w = operational_watch()
    assert w.on_frame(heartbeat("MASTER", NmtState.PRE_OPERATIONAL), safe=False)
    assert not w.back and w.lapsed("MASTER") and w.lost


def test_a_bad_heartbeat_changes_nothing() -> None:
    w = operational_watch()
    assert not w.on_frame(heartbeat("MASTER", NmtState.STOPPED, fault="crc"), safe=False)
    assert w.operational and w.lapsed("MASTER")


def test_before_a_takeover_only_masters_lapse_counts() -> None:
    w = operational_watch()
    w.on_frame(heartbeat("MASTER_B", NmtState.OPERATIONAL), safe=False)
    assert not w.lapsed("MASTER_B") and not w.lost and w.back
    # A standby that says it stopped is not the master stopping.
    assert not w.on_frame(heartbeat("MASTER_B", NmtState.STOPPED), safe=False)
    assert w.operational


def test_after_master_bs_takeover_masters_lapse_is_no_fault_and_master_bs_is() -> None:
    w = operational_watch()
    w.on_frame(heartbeat("MASTER_B", NmtState.OPERATIONAL), safe=False)
    assert not w.on_frame(takeover(), safe=False)
    assert w.node == "MASTER_B" and w.operational
    assert not w.lapsed("MASTER") and not w.lost  # the primary was replaced
    # MASTER's heartbeat no longer stands for the master's.
    assert not w.on_frame(heartbeat("MASTER", NmtState.STOPPED), safe=False)
    assert w.operational and w.back
    assert w.on_frame(heartbeat("MASTER_B", NmtState.STOPPED), safe=False)
    assert not w.lapsed("MASTER_B")  # stopped: its silence is no fault either
    w.on_frame(heartbeat("MASTER_B", NmtState.OPERATIONAL), safe=False)
    assert w.lapsed("MASTER_B") and w.lost and not w.back


def test_a_takeover_adopts_master_bs_last_heartbeat() -> None:
    w = operational_watch()
    w.on_frame(takeover(), safe=False)  # MASTER_B never heard: not yet monitored
    assert w.node == "MASTER_B" and not w.operational and not w.back
    assert not w.lapsed("MASTER_B") and not w.lost


def test_a_board_already_safe_ignores_a_takeover_and_a_second_one_changes_nothing() -> None:
    w = operational_watch()
    w.on_frame(heartbeat("MASTER_B", NmtState.OPERATIONAL), safe=False)
    w.on_frame(takeover(), safe=True)
    assert w.node == "MASTER" and w.lapsed("MASTER") and w.lost
    bad = Received(takeover().frame, fault="auth")
    w = operational_watch()
    w.on_frame(bad, safe=False)  # a forged takeover
    assert w.node == "MASTER"


def test_an_nmt_frame_is_for_this_node_or_all() -> None:
    reset_node = {"COMMAND": 129, "NODE_ID": 0}  # 000#8100
    assert command_for(reset_node, "WHEEL_L") == "RESET_NODE" in NMT_RESETS
    assert command_for({"COMMAND": 130, "NODE_ID": 2}, "WHEEL_L") == "RESET_COMMUNICATION"
    assert command_for({"COMMAND": 130, "NODE_ID": 2}, "WHEEL_R") is None
    assert command_for({"COMMAND": 1, "NODE_ID": 3}, "WHEEL_R") == "START"
