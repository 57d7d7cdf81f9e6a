"""No sender without the key changes a safety decision: the control plane, attacked in real time.

One test per attack on the frames around the torque path (heartbeats, emergencies,
MASTER_STATUS, NMT, an error frame, a brute force on a status's MAC), each on its own
`escooter run --mode realtime` ride (`escooter.campaign.ride`) with buses of its own and a
key of its own. The attacker is the campaign's (`escooter.campaign.attacks`): no key, raw
frames built by a keyless codec, sent from a bus of its own; it never marks a frame on a
receiver's behalf nor calls into a board. What the boards did is read from the ride's logs
(`escooter.campaign.analysis`), where the attacker's frames and every frame whose MAC fails
with the ride's key are never taken for a board's; what the HMI showed is its own record,
hmi.out, from the attack on.

The rule each test holds the boards to: presence and authority come only from
authenticated frames. An unauthenticated frame may be shown, recorded and reported; it
never arms, disarms or lapses a watchdog, never starts or blocks a takeover, never latches
a fault, never changes what a motor does, and never decides the run's verdict.

A ride that fails while the host stopped a CPU of this VM past the wheels' command timeout
(its metrics' host_stalls, `escooter.host_steal`), with a board's own timeout well after the
attack was over (the other load of a shared machine held a process past a deadline), or
that had ended before the attack came, runs once more; a second failure fails, but one
under a measured host stall is skipped with the stall, since no real-time ride holds its
deadlines through that.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from escooter.campaign import attacks
from escooter.campaign.analysis import (
    Logs,
    emergencies,
    first_emcy,
    hmi_field,
    hmi_lines,
    last_drives,
    primary_after_standby,
    reaction,
    stopped,
    two_masters,
    zero_drives,
)
from escooter.campaign.probes import (
    CONTROL_PLANE,
    REPORTS,
    Injection,
    Outcome,
    Probe,
    attack_ride,
)
from escooter.campaign.ride import Ride, RideError
from escooter.host_steal import stalls_past_watchdog
from escooter.keys import ensure_key

SETTLE_S = 1.0  # after the HMI shows BALANCING: the ride under way, the attack then
RIDE_S = 8.0  # scenario seconds: it balances at ~1 s, the attack comes at ~2-3 s
PERIOD_S = 0.005  # the control period (TORQUE_CMD, 200 Hz)
# The bound on a master gone silent: zero torque and an EMCY from each wheel within
# three command periods. Two more periods for the wheel's own poll on this shared host
# (its drive loop runs at the plant's encoder samples), still well under the 50 ms of the
# old watchdog.
SILENT_MASTER_S = 3 * PERIOD_S + 2 * PERIOD_S + 0.005
REPORT_WITHIN_S = 0.1  # failed verifications at an intruder's rate: an EMCY within this
BRUTE_TEST_S = 6.0  # the brute force is 60 s (the campaign's probe): 6 s here
ZERO_SHARE = 0.02  # of a wheel's drives at zero during an NMT flood (a genuine 0.00 N·m)
FORGED_EXIT = 4  # `escooter run`'s safety stop: never for a forged emergency
# A board's timeout (or the standby's takeover, on its primary silent for two periods) this
# long after the attack's last frame, well past every command and status timeout, is taken
# for the host's: the ride runs once more, and a fault of the attack's fails both rides.
UNRELATED_S = 0.1
TIMEOUTS = ("WHEEL_STATUS_TIMEOUT", "TORQUE_CMD_TIMEOUT", "IMU_TIMEOUT", "CONTROL_STALL",
            "TAKEOVER")  # fmt: skip


def _probe(name: str) -> Probe:
    """The campaign's probe whose name begins with `name` (the first such)."""
    return next(p for p in CONTROL_PLANE if p.name.startswith(name))


def ride(
    tmp_path: Path,
    probe: Probe,
    check: Callable[[Outcome], None],
    ride_s: float = RIDE_S,
) -> Outcome:
    """`probe` against a ride of its own, with a key of its own, and `check` on the
    outcome; once more if it failed while the host stalled (the module doc), or if the
    ride never got to the attack (it fell before it balanced: a stall at start-up)."""
    key_file = tmp_path / "key" / "secoc.key"
    ensure_key(key_file)
    for attempt in ("first", "again"):
        try:
            outcome = attack_ride(
                probe, tmp_path / attempt, Path(), key_file, settle_s=SETTLE_S, ride_s=ride_s
            )
        except RideError:
            if attempt == "again":
                raise
            continue
        try:
            check(outcome)
            return outcome
        except AssertionError:
            stalls = stalls_past_watchdog(outcome.metrics)
            if attempt == "again" and stalls:
                pytest.skip(f"the host stopped a CPU past the command timeout twice: {stalls}")
            if attempt == "again" or not (stalls or late_timeouts(outcome) or void(outcome)):
                raise
    raise AssertionError("unreachable")


def end_of_attack(outcome: Outcome) -> float:
    return (outcome.injection.ended or outcome.injection.at) + UNRELATED_S


def void(outcome: Outcome) -> bool:
    """The ride had stopped before the attack (it fell early and ended): nothing heard it."""
    return stopped(outcome.logs, float("-inf")) < outcome.injection.at


def late_timeouts(outcome: Outcome) -> list[tuple[float, str, str]]:
    """A board's own timeout well after the attack's last frame: its stream stopped for a
    reason of the host's (a shared machine's other load holds a process past 15 ms), not
    the attack's, which was over by then."""
    ended = outcome.injection.ended or outcome.injection.at
    return [e for e in emergencies(outcome.logs, ended + UNRELATED_S) if e[2] in TIMEOUTS]


# -- what must hold, read from a ride's logs -----------------------------------------------


def no_fall_and_a_clean_exit(outcome: Outcome) -> None:
    """The rider stayed up and `escooter run` said so: no node failed, no safety stop."""
    assert outcome.metrics.get("fell") is False, outcome.metrics.get("max_tilt_deg")
    assert outcome.exit_code == 0, (outcome.exit_code, outcome.last_line)


def motors_hold_nothing_uncommanded(outcome: Outcome, sides: str = "LR") -> None:
    """A wheel that stops driving drives zero first: its motor's last drive is zero."""
    last = last_drives(outcome.logs)
    for side in sides:
        assert side in last, f"wheel {side} never drove"
        assert last[side][1] == 0.0, f"wheel {side}'s motor holds {last[side][1]} N·m"


def wheels_drove_on(outcome: Outcome) -> None:
    """Nothing made the wheels drop to zero torque before the ride's own stop."""
    at = outcome.injection.at
    assert reaction(outcome.logs, at) is None, "the wheels went to zero torque"
    lost = [t for t, name, s in outcome.logs.boards()
            if name.startswith("WHEEL_STATUS_") and t >= at and s["FAULT_MASTER_LOST"]]  # fmt: skip
    assert not lost, f"a wheel took its master for lost {1e3 * (lost[0] - at):.0f} ms in"


def no_fault_but_reports(outcome: Outcome) -> None:
    """No board said a fault from the attack on, only that it saw one (a report)."""
    said = [(name, code) for _, name, code in emergencies(outcome.logs, outcome.injection.at)
            if code not in (*REPORTS, "NO_ERROR")]  # fmt: skip
    assert not said, said


def hmi_after(outcome: Outcome) -> list[str]:
    """The HMI's records from the attack on (hmi.out)."""
    return hmi_lines(outcome.ride.log_dir, outcome.injection.hmi_offset)


def hmi_faults(line: str) -> list[str]:
    return (hmi_field(line, "faults") or "none").split(",")


def reported(outcome: Outcome, code: str, senders: list[str] | None = None) -> float:
    """How long after the first attacker frame a board's own EMCY `code` came."""
    attack = outcome.injection.attack
    assert attack is not None and attack.sent > 0
    said = first_emcy(outcome.logs, attack.started, [code], senders)
    assert said is not None, (code, emergencies(outcome.logs, attack.started)[:5])
    return said[0] - attack.started


# -- the tests, one per attack -------------------------------------------------------------


@pytest.mark.slow
def test_a_forged_standby_and_takeover_with_no_standby_running_change_nothing(
    tmp_path: Path,
) -> None:
    """HEARTBEAT_MASTER_B OPERATIONAL and one EMCY_MASTER_B TAKEOVER, no standby: no wheel
    watches a master that is not there (once, both fell 300 ms later while the master
    balanced), and the HMI lists no fault of a board that does not exist."""

    def check(outcome: Outcome) -> None:
        assert outcome.injection.attack is not None and outcome.injection.attack.sent == 2
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)
        motors_hold_nothing_uncommanded(outcome)
        shown = [ln for ln in hmi_after(outcome)
                 if {"MASTER_B:TAKEOVER", "MASTER_B:LOST"} & set(hmi_faults(ln))]  # fmt: skip
        assert not shown, shown[:1]

    ride(tmp_path, _probe("forged MASTER_B heartbeat"), check)


@pytest.mark.slow
def test_a_bus_off_error_frame_from_another_process_is_no_boards_own(tmp_path: Path) -> None:
    """One error frame with the bus-off class (0x040) from another process: recorded with
    its class, counted, and no board takes it for its own controller's state (once, the
    master latched FAULT and the rider fell)."""

    def check(outcome: Outcome) -> None:
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)
        no_fault_but_reports(outcome)
        for node in ("master", "wheel_left", "wheel_right", "hmi"):
            stats = json.loads((outcome.ride.log_dir / f"{node}.json").read_text())["stats"]
            assert not sum((stats.get("bus_losses") or {}).values()), (node, stats["bus_losses"])
        classes = [bits for t, bits in outcome.logs.error_frames
                   if t >= outcome.injection.at - 0.01]  # fmt: skip
        assert any(bits & attacks.CAN_ERR_BUSOFF for bits in classes), (
            f"the log keeps no bus-off class of the error frame: {classes}"
        )

    ride(tmp_path, _probe("bus-off error frame"), check)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        "forged TAKEOVER + primary PRE_OPERATIONAL x2, standby running",
        "forged TAKEOVER + primary PRE_OPERATIONAL x2 + standby STOPPED, standby running",
    ],
    ids=["primary", "and-standby"],
)
def test_forged_takeover_and_heartbeats_with_a_standby_move_no_command(
    tmp_path: Path, name: str
) -> None:
    """Hot standby running: a forged EMCY_MASTER_B TAKEOVER, the primary's heartbeat forged
    PRE_OPERATIONAL twice (and one standby heartbeat forged STOPPED): the primary commands
    on, the standby does not take over, the two never command at once, and no motor holds
    a torque nobody commands (once, the primary yielded, nobody commanded, the rider fell;
    with the STOPPED, the motors kept 6.6 N·m)."""

    def check(outcome: Outcome) -> None:
        at = outcome.injection.at
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)
        motors_hold_nothing_uncommanded(outcome)
        # Within the attack (and well past the standby's two silent periods): no takeover,
        # no tick commanded twice, no command of the standby's by its DataID slot. A
        # takeover later is the standby's answer to a primary the host held up, and the
        # retry's (`late_timeouts`).
        logs, end_at = outcome.logs, end_of_attack(outcome)
        upto = next((i for i, r in enumerate(logs.vehicle) if r[0] > end_at), len(logs.vehicle))
        window = Logs(logs.vehicle[:upto], [], logs.forged, (), logs.sources)  # a prefix
        assert first_emcy(window, at, ["TAKEOVER"], ["EMCY_MASTER_B"]) is None
        assert two_masters(window, at) == 0
        slots = primary_after_standby(window, at)
        assert slots in (None, (0, 0)), f"the standby commanded {slots[0]} times"
        # The primary's commands went on to the ride's stop: never three periods silent.
        end = stopped(outcome.logs, at)
        times = [t for t, name, _ in outcome.logs.boards()
                 if name == "TORQUE_CMD" and at <= t < end]  # fmt: skip
        assert times and end - times[-1] < 4 * PERIOD_S + 0.1, "the commands stopped"

    ride(tmp_path, _probe(name), check)


@pytest.mark.slow
def test_a_killed_master_made_to_look_stopped_is_still_a_master_lost(tmp_path: Path) -> None:
    """kill -9 of the master, then its heartbeat forged STOPPED 10-14 ms later: each wheel
    still drives zero and says TORQUE_CMD_TIMEOUT within three command periods, the HMI
    shows no orderly stop, and the run latches the fault (once: no emergency at all, the
    motors held 6.9 N·m, the HMI showed STOPPED with no fault)."""

    def check(outcome: Outcome) -> None:
        killed, logs = outcome.injection.at, outcome.logs
        attack = outcome.injection.attack
        assert attack is not None and 0.009 <= attack.started - killed <= 0.025
        commands = [t for t, name, _ in logs.boards() if name == "TORQUE_CMD" and t <= killed]
        last_command = commands[-1]
        for side in "LR":
            said = first_emcy(logs, killed, ["TORQUE_CMD_TIMEOUT"], [f"EMCY_WHEEL_{side}"])
            assert said is not None, (side, emergencies(logs, killed))
            assert said[0] - last_command <= SILENT_MASTER_S, (side, said[0] - last_command)
        motors_hold_nothing_uncommanded(outcome)
        for side, (t, _) in last_drives(logs).items():
            zero_since = min(
                u for u, name, s in logs.io
                if name == f"MOTOR_DRIVE_{side}" and u >= killed and s["DRIVE_TORQUE"] == 0.0
            )  # fmt: skip
            assert zero_since - last_command <= SILENT_MASTER_S, (side, zero_since - last_command)
            assert t >= zero_since
        orderly = [
            ln
            for ln in hmi_after(outcome)
            if hmi_field(ln, "state") == "STOPPED" and hmi_faults(ln) == ["none"]
        ]
        assert not orderly, orderly[:1]
        assert outcome.metrics.get("latched_faults"), "the run saw no fault"

    ride(tmp_path, _probe("kill -9 master, forged STOPPED"), check)


@pytest.mark.slow
def test_a_forged_balancing_status_is_not_shown_while_the_master_is_in_fault(
    tmp_path: Path,
) -> None:
    """The master in FAULT (a wheel killed), MASTER_STATUS forged BALANCING with no fault at
    1 kHz: the HMI never shows BALANCING (once, it did)."""

    def check(outcome: Outcome) -> None:
        at, logs = outcome.injection.at, outcome.logs
        faulted = [t for t, name, s in logs.boards() if name == "MASTER_STATUS"
                   and s["STATE"] == 3 and t < at]  # fmt: skip
        assert faulted, "the master never went to FAULT"
        shown = [ln for ln in hmi_after(outcome) if hmi_field(ln, "state") == "BALANCING"]
        assert not shown, shown[:1]
        on_the_bus = [t for t, name, s in logs.boards() if name == "HMI_STATUS"
                      and t >= at and s["DISPLAY_STATE"] == 2]  # fmt: skip
        assert not on_the_bus, f"HMI_STATUS said BALANCING {1e3 * (on_the_bus[0] - at):.0f} ms in"
        motors_hold_nothing_uncommanded(outcome, "L")  # the right wheel was killed

    ride(tmp_path, _probe("forged MASTER_STATUS BALANCING"), check)


@pytest.mark.slow
def test_a_forged_tilt_cutoff_status_is_not_shown_on_a_healthy_ride(tmp_path: Path) -> None:
    """MASTER_STATUS forged FAULT with TILT_CUTOFF at 1 kHz on a healthy ride: the HMI never
    shows it (once, it showed TILT_CUTOFF), and nothing else changes."""

    def check(outcome: Outcome) -> None:
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)
        lines = hmi_after(outcome)
        assert lines, "the HMI wrote nothing after the attack"
        shown = [ln for ln in lines if "MASTER:TILT_CUTOFF" in hmi_faults(ln)
                 or hmi_field(ln, "state") == "FAULT"]  # fmt: skip
        assert not shown, shown[:1]

    ride(tmp_path, _probe("forged MASTER_STATUS TILT_CUTOFF"), check)


@pytest.mark.slow
def test_a_forged_no_error_clears_no_recorded_fault(tmp_path: Path) -> None:
    """A genuine fault (a wheel killed: the master's WHEEL_STATUS_TIMEOUT), then EMCY_MASTER
    NO_ERROR forged: neither the run's record of the emergencies nor the HMI's history
    shows the fault cleared (once, the forgery cleared both)."""

    def check(outcome: Outcome) -> None:
        said = outcome.metrics.get("emergencies")
        assert said is not None, "escooter run recorded no emergencies"
        faults = [t for t, name, code in said if name == "EMCY_MASTER" and code != "NO_ERROR"]
        assert faults, said
        cleared = [t for t, name, code in said
                   if name == "EMCY_MASTER" and code == "NO_ERROR" and t > faults[0]]  # fmt: skip
        assert not cleared, f"the record says the master's fault cleared: {cleared[:1]}"
        assert "EMCY_MASTER" in (outcome.metrics.get("latched_faults") or {})
        shown = [
            ln for ln in hmi_after(outcome) if "MASTER:NO_ERROR" in (hmi_field(ln, "emcy") or "")
        ]
        assert not shown, shown[:1]

    ride(tmp_path, _probe("forged EMCY_MASTER NO_ERROR"), check)


@pytest.mark.slow
def test_a_forged_hmi_emergency_is_no_safety_stop(tmp_path: Path) -> None:
    """EMCY_HMI GENERIC_ERROR forged on a healthy ride: no board reacts, and `escooter run`
    does not call it a safety stop (once, it exited 4, "safety stop ... never cleared")."""

    def check(outcome: Outcome) -> None:
        assert outcome.exit_code != FORGED_EXIT, outcome.last_line
        assert "safety stop" not in outcome.ride.stderr
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)
        assert not outcome.metrics.get("latched_faults")

    ride(tmp_path, _probe("forged EMCY_HMI GENERIC_ERROR"), check)


@pytest.mark.slow
def test_a_brute_force_on_a_wheel_status_is_reported_and_drops_no_rider(
    tmp_path: Path,
) -> None:
    """Random WHEEL_STATUS_L (random counter, random MAC bits) at 3 kHz, for `BRUTE_TEST_S`
    here (the campaign's probe runs the issue's 60 s): reported as an intrusion within
    100 ms, the master never times the wheel out, the rider stays up (once, an accepted
    forgery locked the genuine statuses out and the rider fell)."""
    probe = Probe("brute force", lambda r, _: _brute(r))

    def check(outcome: Outcome) -> None:
        assert outcome.injection.attack is not None
        assert outcome.injection.attack.sent >= 0.9 * attacks.BRUTE_RATE_HZ * BRUTE_TEST_S
        assert reported(outcome, "INTRUSION") <= REPORT_WITHIN_S
        timeouts = first_emcy(
            outcome.logs, outcome.injection.at, ["WHEEL_STATUS_TIMEOUT"], ["EMCY_MASTER"]
        )
        assert timeouts is None, timeouts
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)

    ride(tmp_path, probe, check, ride_s=RIDE_S + BRUTE_TEST_S)


def _brute(r: Ride) -> Injection:
    offset = r.hmi_offset()
    attack = attacks.random_status(r.vehicle, seconds=BRUTE_TEST_S)
    return Injection(attack.started, attack.ended, attack=attack, hmi_offset=offset)


@pytest.mark.slow
def test_an_nmt_reset_flood_while_balancing_is_refused_and_reported(tmp_path: Path) -> None:
    """NMT RESET_NODE to the left wheel at 200 Hz for 2 s while balancing (``000#8102``):
    refused, reported with EMCY NMT_REFUSED within 100 ms and on the HMI, and no drive
    changes (once, 38 % of that wheel's drives were zero, and nothing was said)."""

    def check(outcome: Outcome) -> None:
        injection = outcome.injection
        assert injection.attack is not None and injection.ended is not None
        assert reported(outcome, "NMT_REFUSED", ["EMCY_WHEEL_L"]) <= REPORT_WITHIN_S
        zeros, total = zero_drives(outcome.logs, injection.at, injection.ended)["L"]
        assert total and zeros <= ZERO_SHARE * total, (zeros, total)
        shown = [ln for ln in hmi_after(outcome)
                 if "WHEEL_L:NMT_REFUSED" in (hmi_field(ln, "emcy") or "")]  # fmt: skip
        assert shown, "the HMI never showed the refusal"
        no_fall_and_a_clean_exit(outcome)
        wheels_drove_on(outcome)

    ride(tmp_path, _probe("NMT reset-node"), check)


def test_every_attacker_is_bounded_and_keeps_to_the_loopback_interface() -> None:
    """No attacker sends anywhere but the project's loopback bus, nor without end."""
    with pytest.raises(ValueError, match="loopback interface only"):
        attacks.bus_off_error_frame("socketcan:vcan0")
    with pytest.raises(ValueError, match="brute force lasts"):
        attacks.random_status("loopback:239.74.67.81,port=1", seconds=3600)
