"""The fault campaign: its log analysis on made-up logs, and one probe end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

import can_db
from can_db.codec import Codec
from can_db.secoc import SecOCSession
from escooter.campaign.analysis import (
    Logs,
    applied,
    detection,
    driven_after,
    hmi_field,
    hmi_lines,
    last_drives,
    latched_master_lost,
    reaction,
    read_error_frames,
    stopped,
    takeover,
    two_masters,
    zero_drives,
)
from escooter.campaign.probes import Row
from escooter.campaign.report import select, table

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 0x8250  # the DBC's TORQUE_CMD_TIMEOUT
FAULT = 3  # MASTER_STATUS.STATE FAULT


def drive(t: float, side: str, torque: float) -> tuple[float, str, dict[str, float]]:
    return (t, f"MOTOR_DRIVE_{side}", {"DRIVE_TORQUE": torque, "TICK_LOW": 0})


def test_detection_is_the_first_safety_frame_after_the_injection() -> None:
    logs = Logs(
        vehicle=[
            (0.9, "EMCY_WHEEL_L", {"ERROR_CODE": TIMEOUT}),  # before: not this fault's
            (1.01, "EMCY_WHEEL_R", {"ERROR_CODE": 0}),  # NO_ERROR is no detection
            (1.02, "MASTER_STATUS", {"STATE": 2}),
            (1.05, "EMCY_WHEEL_L", {"ERROR_CODE": TIMEOUT}),
            (1.06, "MASTER_STATUS", {"STATE": FAULT}),
        ],
        io=[],
    )
    found = detection(logs, after=1.0)
    assert found is not None and found.at == 1.05
    assert found.what == "EMCY_WHEEL_L:TORQUE_CMD_TIMEOUT"
    fault_only = Logs(vehicle=logs.vehicle[-1:], io=[])
    assert detection(fault_only, after=1.0).what == "MASTER_STATUS:FAULT"
    assert detection(logs, after=2.0) is None


def test_reaction_waits_for_every_live_wheel_at_zero_to_stay() -> None:
    io = [
        drive(1.00, "L", 5.0), drive(1.00, "R", 5.0),
        drive(1.01, "L", 0.0), drive(1.01, "R", 3.0),  # R still driving
        drive(1.02, "L", 0.0), drive(1.02, "R", 0.0),  # both at zero from here
        drive(1.03, "L", 2.0), drive(1.03, "R", 0.0),  # a blip: not yet
        *[drive(1.04 + 0.005 * k, s, 0.0) for k in range(12) for s in "LR"],
    ]  # fmt: skip
    assert reaction(Logs([], io), after=0.99) == pytest.approx(1.04)  # after the blip
    # A dead wheel sends nothing: the live one alone decides.
    left_only = [drive(1.00, "L", 5.0), *[drive(1.01 + 0.005 * k, "L", 0.0) for k in range(12)]]
    assert reaction(Logs([], left_only), after=0.99) == pytest.approx(1.01)


def test_the_rides_orderly_stop_is_no_reaction() -> None:
    """An attack rejected: the wheels drive on, and only the stop brings them to zero."""
    io = [drive(1.0 + 0.005 * k, s, 0.0 if k >= 40 else 3.0) for k in range(60) for s in "LR"]
    stop = [(1.2, "HEARTBEAT_MASTER", {"NMT_STATE": 4})]  # STOPPED: the launcher's stop
    assert reaction(Logs(stop, io), after=1.0) is None
    assert reaction(Logs([], io), after=1.0) == pytest.approx(1.2)  # without it: a zero


def test_takeover_is_the_first_command_after_the_primarys_silence() -> None:
    cmd = {"TORQUE_L": 1.0}
    primary = [(1.0 + 0.005 * k, "TORQUE_CMD", cmd) for k in range(5)]  # the last at 1.02
    standby = [(1.041 + 0.005 * k, "TORQUE_CMD", cmd) for k in range(5)]
    vehicle = [*primary, (1.03, "HEARTBEAT", {}), *standby]
    # Killed at 1.018: the primary's last frame, stamped after, is no takeover.
    assert takeover(Logs(vehicle, []), after=1.018) == pytest.approx(1.041)
    assert takeover(Logs(primary, []), after=1.0) is None  # nobody took over


def test_applied_counts_drives_at_the_rogue_torque_within_the_attack() -> None:
    io = [drive(1.0, "L", 60.0), drive(1.1, "R", 59.8), drive(1.2, "L", 12.0),
          drive(3.0, "L", 60.0)]  # fmt: skip
    assert applied(Logs([], io), 0.9, 2.0, 60.0) == {"L": 1, "R": 1}


def test_probes_are_chosen_by_a_word_and_a_wrong_word_is_refused() -> None:
    assert select(["sigstop"]) == ["SIGSTOP master 150 ms", "SIGSTOP master 400 ms"]
    assert select(["kill -9 master"]) == ["kill -9 master"]  # a whole name: that one
    assert "kill -9 master with a standby" in select(["master"])
    with pytest.raises(ValueError, match="no probe matches 'nosuch'"):
        select(["nosuch"])
    text = table([Row("kill -9 master", 51.2, "EMCY_WHEEL_L:X", 55.0, fell=True, exit_code=0)])
    assert text.splitlines()[2].startswith("| kill -9 master | 51.2 | EMCY_WHEEL_L:X | 55.0 |")


@pytest.mark.slow
def test_killing_the_master_is_detected_by_the_wheels_watchdog_on_the_bus(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "campaign", "--only", "kill -9 master", "--json",
         "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(result.stdout)
    assert row["probe"] == "kill -9 master"
    # The wheels' command watchdog (50 ms) or a faster safety layer; never unnoticed.
    assert row["detected_ms"] is not None and 0 < row["detected_ms"] < 120, row
    assert row["reaction_ms"] is not None and row["reaction_ms"] < 150, row
    assert (tmp_path / "kill-9-master" / "vehicle.log").stat().st_size > 0


def test_after_a_stall_non_zero_drives_are_counted_and_the_latch_is_read() -> None:
    io = [drive(1.0, "L", 4.0), drive(2.0, "L", 0.0), drive(2.1, "R", 3.0), drive(2.2, "L", 1.0)]
    assert driven_after(Logs([], io), after=1.5) == {"L": 1, "R": 1}
    status = [(2.0 + k, f"WHEEL_STATUS_{s}", {"FAULT_MASTER_LOST": 1.0}) for k in range(3)
              for s in "LR"]  # fmt: skip
    assert latched_master_lost(Logs(status, []), after=1.5) is True
    cleared = [*status, (5.5, "WHEEL_STATUS_L", {"FAULT_MASTER_LOST": 0.0})]
    assert latched_master_lost(Logs(cleared, []), after=1.5) is False
    assert latched_master_lost(Logs(status, []), after=9.0) is None


def test_every_chosen_probe_has_its_row_even_one_that_names_itself_otherwise(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from escooter.campaign import report

    said = Row("disk full (1 MiB log dir)", note="its own words")
    monkeypatch.setattr(report, "SPECIAL", {"disk full": lambda out: said})
    assert report.run_campaign(["disk full"], tmp_path, progress=False) == [said]
    saved = (tmp_path / report.ROWS_FILE).read_text().splitlines()
    assert [json.loads(line)["probe"] for line in saved] == [said.probe]


# -- the control plane: forged frames are never a board's reaction --------------------------


def _write_log(path: Path, frames: list[can.Message]) -> None:
    from escooter.recorder import candump_line

    path.write_text("".join(candump_line(m, "vcan0") for m in frames))


def test_a_forged_emergency_is_no_detection_but_a_genuine_one_is(tmp_path: Path) -> None:
    """The log holds a board's EMCY (its MAC verifies with the ride's key) and a keyless
    sender's (it does not): only the board's is detected. A forged STOPPED heartbeat, byte
    for byte the genuine one, is known by what the attacker sent, and is no ride's stop."""
    key = bytes(range(16))
    plain = Codec(can_db.load_vehicle())
    t0 = 1_800_000_000.0
    board = plain.with_session(SecOCSession(key, "MASTER", clock=lambda: t0 + 0.02))
    emcy = {"ERROR_CODE": "WHEEL_STATUS_TIMEOUT", "ERROR_REGISTER": 1, "FAULT_NODE": 3}
    forged = plain.encode("EMCY_HMI", {**plain.defaults("EMCY_HMI"), **emcy})
    forged.timestamp = t0 + 0.01
    genuine = board.encode("EMCY_MASTER", {**plain.defaults("EMCY_MASTER"), **emcy})
    genuine.timestamp = t0 + 0.02
    stop = plain.encode("HEARTBEAT_MASTER", {"NMT_STATE": 4})
    stop.timestamp = t0 + 0.005
    _write_log(tmp_path / "vehicle.log", [stop, forged, genuine])
    _write_log(tmp_path / "io.log", [])
    attack = [(t0 + 0.004, stop.arbitration_id, bytes(stop.data))]
    logs = Logs.read(tmp_path, key, attack)
    assert logs.forged == {0, 1}
    found = detection(logs, t0)
    assert found is not None and found.at == genuine.timestamp
    assert found.what == "EMCY_MASTER:WHEEL_STATUS_TIMEOUT"
    assert stopped(logs, t0) == float("inf")  # the forged STOPPED is no stop
    # Without the key only the attacker's own frames are known: the forged EMCY counts.
    assert detection(Logs.read(tmp_path, None, attack), t0).at == forged.timestamp


def test_error_frames_keep_their_class_as_the_log_has_it(tmp_path: Path) -> None:
    (tmp_path / "vehicle.log").write_text(
        "(1.000000) vcan0 20000040#0000000000000000\n"
        "(1.100000) vcan0 20000000#\n"
        "(1.200000) vcan0 110#0011223344556677\n"
    )
    assert list(read_error_frames(tmp_path / "vehicle.log")) == [(1.0, 0x040), (1.1, 0)]


def test_two_masters_at_once_are_two_commands_of_one_tick() -> None:
    def cmd(t: float, counter: int) -> tuple[float, str, dict[str, float]]:
        return (t, "TORQUE_CMD", {"TORQUE_CMD_COUNTER": counter})

    one = [cmd(1.0 + 0.005 * k, k % 16) for k in range(40)]
    assert two_masters(Logs(one, []), after=0.0) == 0
    both = sorted([*one, *(cmd(1.1 + 0.005 * k + 0.001, (20 + k) % 16) for k in range(5))])
    assert two_masters(Logs(both, []), after=0.0) == 5
    assert two_masters(Logs(both, []), after=1.2) == 0


def test_zero_and_last_drives_say_what_the_motors_hold() -> None:
    io = [drive(1.0, "L", 5.0), drive(1.005, "L", 0.0), drive(1.0, "R", 6.9), drive(1.3, "L", 0.0)]
    assert zero_drives(Logs([], io), 0.9, 1.1) == {"L": (1, 2), "R": (0, 1)}
    assert last_drives(Logs([], io)) == {"L": (1.3, 0.0), "R": (1.0, 6.9)}


def test_the_hmis_records_after_an_offset_and_their_fields(tmp_path: Path) -> None:
    first = "t=1.00s speed=+0.0km/h tilt=+0.0deg state=BALANCING faults=none emcy=none\n"
    (tmp_path / "hmi.out").write_text(first + "a log line\n" + first.replace("none", "X:Y", 1))
    lines = hmi_lines(tmp_path, offset=len(first))
    assert lines == [first.replace("none", "X:Y", 1).strip()]
    assert hmi_field(lines[0], "faults") == "X:Y" and hmi_field(lines[0], "emcy") == "none"


def test_the_control_plane_is_chosen_by_its_name_and_a_reaction_says_what_it_was() -> None:
    chosen = select(["control plane"])
    assert chosen and all(n in select(None) for n in chosen)
    assert "NMT reset-node WHEEL_L @200 Hz 2 s" in chosen and "fuzz" not in " ".join(chosen)
    text = table([Row("x", 1.5, "EMCY_WHEEL_L:NMT_REFUSED", None, reaction_by="reported")])
    assert "| 1.5 | EMCY_WHEEL_L:NMT_REFUSED | — (reported) |" in text.splitlines()[2]
