"""The fault campaign: its log analysis on made-up logs, and one probe end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from escooter.campaign.analysis import (
    Logs,
    applied,
    detection,
    driven_after,
    latched_master_lost,
    reaction,
    takeover,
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
