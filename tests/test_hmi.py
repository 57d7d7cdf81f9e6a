"""The HMI board (what the LCD shows, HMI_STATUS) and its terminal display."""

from __future__ import annotations

import io
import math

import pytest

from can_db.codec import Codec
from escooter.hmi_display import HIDE_CURSOR, SHOW_CURSOR, TTY_LINES, HmiDisplay
from firmware.boards.base import IO, VEHICLE, Frame, NmtState, Received
from firmware.boards.hmi import HmiBoard, HmiView
from firmware.design_model import PendulumParams

ESC = "\x1b"


def rx(codec: Codec, name: str, bus: str = VEHICLE, fault: str | None = None, **signals: object):
    """A frame as the runtime hands it over: encoded and decoded by the real codec, so the
    values are quantised and enumerations are numbers, as on the bus."""
    msg = codec.encode(name, {**codec.defaults(name), **signals})
    decoded = codec.decode(msg)
    assert decoded is not None
    return Received(Frame(bus, name, decoded[1]), fault=fault)


@pytest.fixture
def board() -> HmiBoard:
    b = HmiBoard()
    b.start(0.0)
    return b


def test_contract_periods_come_from_the_dbc(vehicle: Codec) -> None:
    b = HmiBoard()
    assert b.node == "HMI"
    assert b.nmt is NmtState.BOOT
    assert b.tasks() == {"HMI_STATUS": vehicle.cycle_ms("HMI_STATUS") / 1000.0}
    assert b.heartbeats() == pytest.approx(
        {"MASTER": 0.3, "WHEEL_L": 0.3, "WHEEL_R": 0.3, "MASTER_B": 0.3}
    )
    assert set(b.watches()) == {"MASTER_STATUS", "WHEEL_STATUS_L", "WHEEL_STATUS_R"}
    assert all(t >= 0.1 for t in b.watches().values())
    b.start(0.0)
    assert b.nmt is NmtState.OPERATIONAL


def test_fresh_board_shows_no_data(board: HmiBoard) -> None:
    v = board.view()
    assert v.speed_kmh is None and v.tilt_deg is None and v.master_state is None
    assert v.faults == []
    assert v.alive == {"MASTER": False, "WHEEL_L": False, "WHEEL_R": False}
    assert v.last_emcy == {} and v.button_presses == 0 and v.frames_seen == 0


def test_speed_is_radius_times_mean_wheel_speed(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=10.0), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=12.0), 0.0)
    R = PendulumParams().R
    assert board.view().speed_kmh == pytest.approx(R * 11.0 * 3.6, abs=1e-3)  # 7.92 km/h
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=-5.0), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=-5.0), 0.0)
    assert board.view().speed_kmh == pytest.approx(-R * 5.0 * 3.6, abs=1e-3)


def test_wheel_radius_is_a_parameter(vehicle: Codec) -> None:
    b = HmiBoard(PendulumParams(R=0.1))
    b.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=10.0), 0.0)
    b.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=10.0), 0.0)
    assert b.view().speed_kmh == pytest.approx(3.6, abs=1e-3)


def test_stale_wheel_status_is_dropped_from_speed(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=10.0), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=20.0), 0.0)
    board.on_timeout("WHEEL_STATUS_R", 0.2)
    v = board.view()
    assert v.speed_kmh == pytest.approx(0.2 * 10.0 * 3.6, abs=1e-3)
    assert "WHEEL_R:STATUS_TIMEOUT" in v.faults
    board.on_timeout("WHEEL_STATUS_L", 0.2)
    assert board.view().speed_kmh is None
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=20.0), 0.3)
    v = board.view()
    assert v.speed_kmh == pytest.approx(0.2 * 20.0 * 3.6, abs=1e-3)
    assert "WHEEL_R:STATUS_TIMEOUT" not in v.faults and "WHEEL_L:STATUS_TIMEOUT" in v.faults


def test_master_status_tilt_state_and_fault_bits(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(
        rx(vehicle, "MASTER_STATUS", PITCH=0.1, STATE=3, FAULT_TILT_CUTOFF=1, FAULT_WHEEL_L=1),
        0.0,
    )
    v = board.view()
    assert v.tilt_deg == pytest.approx(math.degrees(0.1), abs=0.01)
    assert v.master_state == "FAULT"
    assert v.faults == ["MASTER:TILT_CUTOFF", "MASTER:WHEEL_L"]
    # TORQUE_SATURATED is a flag, not a fault. A new state shows once two frames say it.
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2, TORQUE_SATURATED=1), 0.02)
    assert board.view().master_state == "FAULT"
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2, TORQUE_SATURATED=1), 0.04)
    v = board.view()
    assert v.master_state == "BALANCING" and v.faults == []


def test_one_status_saying_another_state_is_never_shown(board: HmiBoard, vehicle: Codec) -> None:
    """Under a brute force a 16-bit MAC matches now and then: one accepted forgery, between
    two genuine frames, never reaches the screen."""
    for t in (0.0, 0.02):
        board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), t)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=3, FAULT_TILT_CUTOFF=1), 0.03)
    assert board.view().master_state == "BALANCING" and board.view().faults == []
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), 0.04)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=0), 0.04)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=1, FAULT_ENCODER=1), 0.045)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=0), 0.05)
    assert board.view().master_state == "BALANCING" and board.view().faults == []


def test_wheel_fault_bits_are_shown(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", FAULT_ENCODER=1, TORQUE_LIMITED=1), 0.0)
    assert board.view().faults == ["WHEEL_R:ENCODER"]


def test_master_status_timeout_sets_master_lost(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "MASTER_STATUS", PITCH=0.05, STATE=2, FAULT_IMU_TIMEOUT=1), 0.0)
    board.on_timeout("MASTER_STATUS", 0.1)
    v = board.view()
    assert v.master_lost and v.tilt_deg is None
    assert v.master_state is None  # not the last state it was heard in: it is missing
    assert v.faults == ["MASTER:STATUS_TIMEOUT"]  # stale fault bits are not shown
    signals = board.status_frame().signals
    assert signals["FAULT_MASTER_LOST"] == 1 and signals["DISPLAY_STATE"] == 3  # FAULT
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), 0.2)
    assert not board.view().master_lost and board.view().master_state == "BALANCING"


def test_a_heartbeat_lapse_is_shown_the_state_follows_the_status(
    board: HmiBoard, vehicle: Codec
) -> None:
    board.on_frame(rx(vehicle, "HEARTBEAT_MASTER", NMT_STATE=5), 0.0)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), 0.0)
    assert board.view().master_state == "BALANCING"
    board.on_node_lost("MASTER", 0.3)  # shown, but a heartbeat proves nothing either way
    v = board.view()
    assert v.faults == ["MASTER:LOST"] and not v.master_lost and v.master_state == "BALANCING"
    board.on_timeout("MASTER_STATUS", 0.3)  # its authenticated status missing: lost
    v = board.view()
    assert v.master_lost and v.master_state is None
    assert board.status_frame().signals["DISPLAY_STATE"] == 3  # FAULT
    board.on_node_back("MASTER", 0.4)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), 0.4)
    assert board.view().master_state == "BALANCING" and board.view().faults == []


def test_a_forged_master_status_is_never_shown(board: HmiBoard, vehicle: Codec) -> None:
    """A MASTER_STATUS failing its MAC (a keyless sender's BALANCING while the master is in
    FAULT, or a TILT_CUTOFF on a healthy ride) shows as NOT_VERIFIED, never as a state."""
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=3, FAULT_TILT_CUTOFF=1), 0.0)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2, fault="auth"), 0.01)
    v = board.view()
    assert v.master_state == "FAULT" and v.unverified == {"MASTER": 1}
    assert v.faults == ["MASTER:TILT_CUTOFF", "MASTER:NOT_VERIFIED"]
    board.on_task("HMI_STATUS", 0.6)
    assert board.view().faults == ["MASTER:TILT_CUTOFF"]


def test_a_forged_no_error_clears_nothing(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="TORQUE_CMD_TIMEOUT"), 0.0)
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="NO_ERROR", fault="auth"), 0.1)
    v = board.view()
    assert v.last_emcy == {"WHEEL_L": "TORQUE_CMD_TIMEOUT"} and v.emcy_counts == {"WHEEL_L": 1}
    assert "WHEEL_L:NOT_VERIFIED" in v.faults


def test_a_boards_intrusion_report_stays_until_its_no_error(
    board: HmiBoard, vehicle: Codec
) -> None:
    board.on_frame(rx(vehicle, "EMCY_MASTER", ERROR_CODE="INTRUSION", FAULT_NODE=2), 0.0)
    assert board.view().faults == ["MASTER:INTRUSION"]
    board.on_frame(rx(vehicle, "EMCY_MASTER", ERROR_CODE="NO_ERROR"), 0.6)
    assert board.view().faults == []


def test_nodes_never_heard_are_not_faults(board: HmiBoard) -> None:
    """Power-up: the watchdogs lapse before anything came; that is "no data", not lost."""
    for node in ("MASTER", "WHEEL_L", "WHEEL_R"):
        board.on_node_lost(node, 0.3)
    for name in ("MASTER_STATUS", "WHEEL_STATUS_L", "WHEEL_STATUS_R"):
        board.on_timeout(name, 0.1)
    v = board.view()
    assert v.faults == [] and not v.master_lost and v.master_state is None
    assert v.alive == {"MASTER": False, "WHEEL_L": False, "WHEEL_R": False}
    assert board.status_frame().signals["DISPLAY_STATE"] == 0  # INIT


def test_alive_follows_heartbeats_and_node_lost_back(board: HmiBoard, vehicle: Codec) -> None:
    for node in ("MASTER", "WHEEL_L", "WHEEL_R"):
        board.on_frame(rx(vehicle, f"HEARTBEAT_{node}", NMT_STATE=5), 0.0)
    v = board.view()
    assert v.alive == {"MASTER": True, "WHEEL_L": True, "WHEEL_R": True}
    assert v.nmt["WHEEL_L"] == "OPERATIONAL" and v.faults == []
    board.on_node_lost("WHEEL_L", 0.3)
    v = board.view()
    assert v.alive == {"MASTER": True, "WHEEL_L": False, "WHEEL_R": True}
    # Only heartbeats were ever heard of it: nothing authenticated says it exists.
    assert v.faults == [] and not v.master_lost
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=1.0), 0.31)
    assert board.view().faults == ["WHEEL_L:LOST"]
    board.on_node_lost("MASTER", 0.3)
    assert not board.view().master_lost  # a heartbeat never decides that
    board.on_node_back("WHEEL_L", 0.4)
    board.on_node_back("MASTER", 0.4)
    v = board.view()
    assert all(v.alive.values()) and v.faults == [] and not v.master_lost


def test_an_orderly_stop_is_no_fault(board: HmiBoard, vehicle: Codec) -> None:
    """The end of a ride: the plant stops ticking, a wheel says STOPPED and goes silent;
    the master's last authenticated status says STOPPED."""
    board.on_frame(Received(Frame(IO, "PLANT_TICK", {"TICK_LOW": 1})), 0.0)
    board.on_frame(rx(vehicle, "HEARTBEAT_WHEEL_R", NMT_STATE=5), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=3.0), 0.0)
    board.on_frame(rx(vehicle, "HEARTBEAT_WHEEL_R", NMT_STATE=4), 0.05)
    v = board.view()
    assert v.alive["WHEEL_R"] and v.nmt["WHEEL_R"] == "STOPPED" and v.faults == []
    board.on_timeout("WHEEL_STATUS_R", 0.1)
    board.on_node_lost("WHEEL_R", 0.35)
    v = board.view()
    assert v.faults == [] and not v.alive["WHEEL_R"]
    board.on_frame(rx(vehicle, "HEARTBEAT_MASTER", NMT_STATE=5), 0.0)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2), 0.0)
    board.on_frame(rx(vehicle, "HEARTBEAT_MASTER", NMT_STATE=4), 0.4)
    assert board.view().master_state == "BALANCING"  # what a heartbeat says is not shown
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=4), 0.4)
    board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=4), 0.4)  # its stop frames
    board.on_timeout("MASTER_STATUS", 0.6)
    v = board.view()
    assert v.master_state == "STOPPED" and not v.master_lost and v.faults == []
    assert board.status_frame().signals["DISPLAY_STATE"] == 4  # STOPPED


def test_a_wheel_fault_is_shown_while_active_and_kept_in_the_history(
    board: HmiBoard, vehicle: Codec
) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=1), 0.0)
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="TORQUE_CMD_TIMEOUT"), 0.0)
    assert board.view().faults == ["WHEEL_L:CMD_TIMEOUT"]
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="NO_ERROR", ERROR_REGISTER=0), 0.1)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=0), 0.1)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", FAULT_CMD_TIMEOUT=0), 0.105)
    v = board.view()
    assert v.faults == []
    assert v.last_emcy == {"WHEEL_L": "NO_ERROR"} and v.emcy_counts == {"WHEEL_L": 1}


def test_emcy_code_by_name_per_node(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="TORQUE_CMD_TIMEOUT"), 0.0)
    board.on_frame(rx(vehicle, "EMCY_MASTER", ERROR_CODE="HEARTBEAT_LOST", FAULT_NODE=2), 0.0)
    assert board.view().last_emcy == {"WHEEL_L": "TORQUE_CMD_TIMEOUT", "MASTER": "HEARTBEAT_LOST"}
    board.on_frame(rx(vehicle, "EMCY_WHEEL_L", ERROR_CODE="NO_ERROR"), 0.1)
    assert board.view().last_emcy["WHEEL_L"] == "NO_ERROR"


def test_button_presses_counted_on_rising_edges(board: HmiBoard, io_codec: Codec) -> None:
    levels = [0, 1, 1, 1, 0, 0, 1, 0, 1, 1]  # three presses, one held over several frames
    for level in levels:
        board.on_frame(rx(io_codec, "HMI_BUTTON", bus=IO, BUTTON=level), 0.0)
    v = board.view()
    assert v.button_presses == 3 and v.button_pressed
    assert v.frames_seen == len(levels)


def test_bad_frames_are_counted_not_shown(board: HmiBoard, vehicle: Codec) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", fault="crc", WHEEL_SPEED=30.0), 0.0)
    board.on_frame(Received(Frame(VEHICLE, "MASTER_STATUS", {}), fault="length"), 0.0)
    v = board.view()
    assert v.speed_kmh is None and v.master_state is None
    assert v.frames_seen == 2 and v.bad_frames == 2


def test_hmi_status_signals_and_encoding(board: HmiBoard, vehicle: Codec, io_codec: Codec) -> None:
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=10.0), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=10.0), 0.0)
    board.on_frame(rx(vehicle, "MASTER_STATUS", PITCH=-0.05, STATE=2), 0.0)
    for _ in range(17):  # 17 presses: the frame carries 17 mod 16 = 1
        board.on_frame(rx(io_codec, "HMI_BUTTON", bus=IO, BUTTON=1), 0.0)
        board.on_frame(rx(io_codec, "HMI_BUTTON", bus=IO, BUTTON=0), 0.0)
    board.on_frame(rx(io_codec, "HMI_BUTTON", bus=IO, BUTTON=1), 0.0)  # the 18th, held
    frames = board.on_task("HMI_STATUS", 0.1)
    assert len(frames) == 1
    frame = frames[0]
    assert (frame.bus, frame.name) == (VEHICLE, "HMI_STATUS")
    assert set(frame.signals) == {s.name for s in vehicle.message("HMI_STATUS").signals}
    name, decoded = vehicle.decode(vehicle.encode("HMI_STATUS", frame.signals))
    msg = vehicle.encode("HMI_STATUS", frame.signals)
    assert vehicle.check("HMI_STATUS", bytes(msg.data)) is None
    assert name == "HMI_STATUS"
    assert decoded["SPEED_KMH"] == pytest.approx(7.2, abs=0.051)
    assert decoded["TILT_DEG"] == pytest.approx(math.degrees(-0.05), abs=0.051)
    assert decoded["DISPLAY_STATE"] == 2  # BALANCING
    assert decoded["BUTTON"] == 1 and decoded["FAULT_MASTER_LOST"] == 0
    assert decoded["BUTTON_PRESSES"] == 18 % 16
    assert board.view().button_presses == 18


def test_hmi_status_before_any_data_and_out_of_range(vehicle: Codec) -> None:
    b = HmiBoard()
    assert b.on_task("HMI_STATUS", 0.1) == []  # BOOT: no process data before start
    b.start(0.0)
    signals = b.on_task("HMI_STATUS", 0.1)[0].signals
    assert signals["SPEED_KMH"] == 0 and signals["DISPLAY_STATE"] == 0  # INIT
    vehicle.encode("HMI_STATUS", signals)
    # A pitch of 3.2 rad is 183°: beyond TILT_DEG's ±180, saturated rather than unsendable.
    b.on_frame(rx(vehicle, "MASTER_STATUS", PITCH=3.2, STATE=3), 0.2)
    signals = b.on_task("HMI_STATUS", 0.2)[0].signals
    assert signals["TILT_DEG"] == 180.0
    vehicle.encode("HMI_STATUS", signals)
    b.stop(0.3)
    assert b.on_task("HMI_STATUS", 0.3) == []


# -- display ---------------------------------------------------------------------------


class FakeTty(io.StringIO):
    encoding = "utf-8"

    def isatty(self) -> bool:
        return True


def sample_view(**changes: object) -> HmiView:
    base = {
        "speed_kmh": 12.3,
        "tilt_deg": 1.5,
        "master_state": "BALANCING",
        "faults": [],
        "alive": {"MASTER": True, "WHEEL_L": True, "WHEEL_R": False},
        "last_emcy": {"WHEEL_R": "HEARTBEAT_LOST"},
        "emcy_counts": {"WHEEL_R": 2},
        "nmt": {"MASTER": "OPERATIONAL", "WHEEL_L": "STOPPED"},
        "button_presses": 2,
        "frames_seen": 100,
    }
    return HmiView(**{**base, **changes})


def test_tty_redraws_in_place_within_the_block() -> None:
    stream = FakeTty()
    display = HmiDisplay(stream, min_interval_s=0.0)
    assert display.is_tty
    for i in range(100):
        display.show(sample_view(speed_kmh=i * 0.3, faults=["X"] * (i % 3)), now=i * 0.1)
    out = stream.getvalue()
    assert out.startswith(HIDE_CURSOR)
    up = f"{ESC}[{TTY_LINES}A"
    assert out.count(up) == 99
    assert TTY_LINES <= 8
    # Every draw writes TTY_LINES newlines and every redraw first moves up as many: the
    # block never grows, so the screen never scrolls.
    assert out.count("\n") == 100 * TTY_LINES
    assert out.count("\n") - TTY_LINES * out.count(up) == TTY_LINES
    last = out.rsplit(up, 1)[1]
    assert "●" in last and "○" in last and "BALANCING" in last and "km/h" in last


def test_tty_close_restores_cursor_and_keeps_last_frame() -> None:
    stream = FakeTty()
    display = HmiDisplay(stream, min_interval_s=0.1)
    display.show(sample_view(master_state="BALANCING"), now=0.0)
    display.show(sample_view(master_state="FAULT"), now=0.05)  # too soon: kept pending
    assert "FAULT" not in stream.getvalue()
    display.close()
    out = stream.getvalue()
    assert out.endswith(SHOW_CURSOR)
    assert "FAULT" in out.rsplit(f"{ESC}[{TTY_LINES}A", 1)[1]
    display.close()  # idempotent
    assert stream.getvalue() == out


def test_tty_rate_limited() -> None:
    stream = FakeTty()
    display = HmiDisplay(stream, min_interval_s=0.1)
    for i in range(100):
        display.show(sample_view(), now=i * 0.01)  # 1 s at 100 Hz
    assert stream.getvalue().count(HIDE_CURSOR) == 1
    assert stream.getvalue().count(f"{ESC}[{TTY_LINES}A") == 9  # draws at 0, 0.1, … 0.9


def test_tty_lines_cut_to_terminal_width(monkeypatch: pytest.MonkeyPatch) -> None:
    stream = FakeTty()
    display = HmiDisplay(stream, min_interval_s=0.0)
    monkeypatch.setattr(display, "_columns", lambda: 30)
    display.show(sample_view(faults=["MASTER:TILT_CUTOFF"] * 10), now=0.0)
    for line in stream.getvalue().split("\n")[:-1]:
        text = line.rsplit(f"{ESC}[2K", 1)[1]
        assert len(text) <= 29


def test_plain_mode_no_escapes_and_rate_limited() -> None:
    stream = io.StringIO()
    display = HmiDisplay(stream)
    assert not display.is_tty  # StringIO is no terminal
    for i in range(100):  # 10 s at 10 Hz, nothing changing
        display.show(sample_view(speed_kmh=i * 0.1), now=i * 0.1)
    display.close()
    out = stream.getvalue()
    assert ESC not in out
    lines = out.splitlines()
    assert 10 <= len(lines) <= 11  # one a second, plus the last one at close
    assert "state=BALANCING" in lines[0] and "speed=+0.0km/h" in lines[0]


def test_plain_mode_writes_changes_at_once() -> None:
    stream = io.StringIO()
    display = HmiDisplay(stream, is_tty=False)
    display.show(sample_view(), now=0.0)
    display.show(sample_view(), now=0.2)  # unchanged: waits for the second
    display.show(sample_view(faults=["MASTER:TILT_CUTOFF"]), now=0.3)
    display.show(sample_view(faults=["MASTER:TILT_CUTOFF"], master_state="FAULT"), now=0.4)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3
    assert "faults=MASTER:TILT_CUTOFF" in lines[1] and "state=FAULT" in lines[2]


def test_forced_plain_on_a_tty_and_no_data_view() -> None:
    stream = FakeTty()
    display = HmiDisplay(stream, is_tty=False)
    display.show(HmiView(speed_kmh=None, tilt_deg=None, master_state=None), now=0.0)
    display.close()
    out = stream.getvalue()
    assert ESC not in out and "speed=--" in out and "state=--" in out


def test_ascii_stream_gets_ascii_markers() -> None:
    stream = io.StringIO()  # no encoding: assume ASCII
    display = HmiDisplay(stream, is_tty=True, min_interval_s=0.0)
    display.show(sample_view(speed_kmh=-3.04), now=0.0)
    out = stream.getvalue()
    assert "●" not in out and "MASTER *" in out and "WHEEL_R -" in out
    out.encode("ascii")


def test_display_shows_stopped_nodes_and_the_emcy_history_apart_from_active_faults() -> None:
    display = HmiDisplay(io.StringIO(), is_tty=False)
    lines = display.render_lines(sample_view())
    assert lines[4] == "| faults: none"
    assert "WHEEL_L * STOPPED" in lines[5] and "MASTER * " in lines[5]
    assert lines[6] == "| emcy (history): WHEEL_R HEARTBEAT_LOST x2"
    plain = display.render_plain(sample_view(), 1.0)
    assert "faults=none" in plain and "WHEEL_L:up:STOPPED" in plain
    assert "emcy=WHEEL_R:HEARTBEAT_LOST:x2" in plain


def test_a_status_is_stale_only_if_the_plant_ticked_after_it(
    board: HmiBoard, vehicle: Codec, io_codec: Codec
) -> None:
    """On the bench the wheels answer the plant's samples: when the plant's run ends the
    status stops with it, and that is no fault; while the plant ticks on, it is."""
    tick = rx(io_codec, "PLANT_TICK", bus=IO, TICK=1, TICK_PERIOD_US=5000)
    board.on_frame(tick, 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_L", WHEEL_SPEED=1.0), 0.0)
    board.on_frame(rx(vehicle, "WHEEL_STATUS_R", WHEEL_SPEED=1.0), 0.0)
    board.on_timeout("WHEEL_STATUS_L", 0.1)  # no tick since: the plant stopped
    assert board.view().faults == [] and board.view().speed_kmh is not None
    board.on_frame(tick, 0.005)
    board.on_timeout("WHEEL_STATUS_R", 0.1)  # the plant ticked on, the wheel did not
    assert board.view().faults == ["WHEEL_R:STATUS_TIMEOUT"]


def test_plain_mode_never_drops_a_short_fault() -> None:
    """A fault active for less than the redraw interval is still in the log."""
    stream = io.StringIO()
    display = HmiDisplay(stream, is_tty=False, min_interval_s=0.1)
    display.show(sample_view(), now=0.0)
    display.show(sample_view(faults=["WHEEL_L:CMD_TIMEOUT"]), now=0.05)
    display.show(sample_view(), now=0.1)
    lines = stream.getvalue().splitlines()
    assert [line.split(" faults=")[1].split()[0] for line in lines] == [
        "none",
        "WHEEL_L:CMD_TIMEOUT",
        "none",
    ]


def test_forged_statuses_at_an_intrusions_rate_are_said_on_the_bus_once(
    board: HmiBoard, vehicle: Codec
) -> None:
    out = []
    for k in range(30):  # 1 kHz of MASTER_STATUS failing their MAC
        out += board.on_frame(rx(vehicle, "MASTER_STATUS", STATE=2, fault="auth"), 0.001 * k)
    assert [(f.name, f.signals["ERROR_CODE"], f.signals["FAULT_NODE"]) for f in out] == [
        ("EMCY_HMI", "INTRUSION", 1)
    ]
    done = board.on_task("HMI_STATUS", 0.6)  # the attack over
    assert [f.signals.get("ERROR_CODE") for f in done if f.name == "EMCY_HMI"] == ["NO_ERROR"]
