"""Authenticated frames (can_db.secoc, escooter.keys; docs/security.md).

First the layer alone: MAC, freshness, the lines it logs. Then whole rides in lock-step on
in-process buses, every node with its own session as `escooter node` builds it, attacked
from a bus object of the run's own: the issue's rogue probe (500 well-formed TORQUE_CMD of
60 N·m at 1 kHz), a replay of the run's own earlier frames, a board with another key, and
authentication off. The real-time probes on the loopback fallback (an `escooter run` with
a rogue process and python -m can.player) are at the end, `slow`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

import can_db
from can_db.codec import Codec
from can_db.secoc import STREAM_GAP_MS, SecOCSession
from escooter.bench import make_boards, run_lockstep
from escooter.host_steal import stalls_past_watchdog
from escooter.keys import KeyFileError, Security, default_key_file, ensure_key, read_key
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.clock import Mode
from firmware.runtime.node import Node
from firmware.runtime.scheduler import LockstepScheduler, inproc_buses
from plant.scenario import builtin, with_overrides
from plant.trajectory import COLUMNS

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(16))
OTHER_KEY = bytes(range(1, 17))
PERIOD_S = 0.005


class FakeClock:
    def __init__(self, t: float = 1_800_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def command(codec: Codec, counter: int, torque: float = 5.0) -> can.Message:
    values = {"TORQUE_L": torque, "TORQUE_R": -torque, "MODE": 1, "TORQUE_CMD_COUNTER": counter}
    return codec.encode("TORQUE_CMD", values)


@pytest.fixture
def plain() -> Codec:
    return Codec(can_db.load_vehicle())


def pair(plain: Codec, clock: FakeClock, rx_key: bytes = KEY) -> tuple[Codec, Codec]:
    master = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    wheel = plain.with_session(SecOCSession(rx_key, "WHEEL_L", clock))
    return master, wheel


# -- the layer ------------------------------------------------------------------------------


def test_a_stream_of_commands_verifies_and_decodes_as_without_a_mac(plain: Codec) -> None:
    clock = FakeClock()
    master, wheel = pair(plain, clock)
    crc_faults = 0
    for tick in range(40):
        frame = command(master, tick % 16, torque=tick / 4)
        assert frame.dlc == 8
        name, values, fault = wheel.decode_checked(frame)
        assert fault is None, tick
        assert values["TORQUE_L"] == tick / 4 and values["TORQUE_CMD_COUNTER"] == tick % 16
        # Without the key the same bytes fail the CRC of authentication off (but for the
        # MACs whose first byte happens to equal it: 1 in 256).
        crc_faults += plain.decode_checked(frame)[2] == "crc"
        clock.t += PERIOD_S
    assert crc_faults >= 36


def test_a_sender_faster_than_its_clock_still_verifies(plain: Codec) -> None:
    """A lock-step run faster than real time: the FV runs ahead of the wall clock by the
    counter alone, and the receiver follows it from the last FV it accepted."""
    clock = FakeClock()
    master, wheel = pair(plain, clock)
    for tick in range(3000):  # 15 s of commands in 30 ms of the clock
        assert wheel.decode_checked(command(master, tick % 16))[2] is None, tick
        clock.t += 0.00001


def test_frames_lost_from_a_burst_ahead_of_the_clock_do_not_break_the_stream(
    plain: Codec,
) -> None:
    """A wheel that stalled sends a backlog of 40 ticks' status within a millisecond: its
    FV runs 40 ahead of its clock. A receiver that loses 12 of them still verifies the next."""
    clock = FakeClock()
    wheel = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    master = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    values = {**plain.defaults("WHEEL_STATUS_L")}
    for tick in range(60):
        values["WHEEL_STATUS_COUNTER"] = tick % 16
        frame = wheel.encode("WHEEL_STATUS_L", values)
        clock.t += 0.00002
        if 20 <= tick < 32:
            continue  # lost on the way
        assert master.decode_checked(frame)[2] is None, tick


def test_a_backlog_read_late_verifies_by_its_bus_time_stamps(plain: Codec) -> None:
    """A receiver that stalls reads 3 s of frames at once: each frame's bus time stamp,
    not the late clock, anchors its freshness (without it, they are stale)."""
    clock = FakeClock()
    master, wheel = pair(plain, clock)
    late = plain.with_session(SecOCSession(KEY, "HMI", clock))
    backlog = []
    for tick in range(600):
        frame = command(master, tick % 16)
        frame.timestamp = clock.t
        backlog.append(frame)
        clock.t += PERIOD_S
    clock.t += 0.1
    assert all(wheel.decode_checked(f)[2] is None for f in backlog)
    for frame in backlog[:100]:
        frame.timestamp = 0.0  # a stamp on another clock: the receiver's own anchors
    assert [late.decode_checked(f)[2] for f in backlog[:100]] == ["auth"] * 100


def test_forged_replayed_and_stale_frames_are_rejected(plain: Codec) -> None:
    clock = FakeClock()
    master, wheel = pair(plain, clock)
    sent = []
    for tick in range(20):
        sent.append(command(master, tick % 16))
        assert wheel.decode_checked(sent[-1])[2] is None
        clock.t += PERIOD_S
    # A rogue without the key: well-formed, the right counter, the CRC of auth off.
    assert wheel.decode_checked(command(plain, 20 % 16, torque=60.0)) == ("TORQUE_CMD", {}, "auth")
    # One bit of the payload changed under a good MAC.
    bent = bytearray(command(master, 20 % 16).data)
    bent[1] ^= 0x40
    forged = can.Message(arbitration_id=0x110, data=bent, is_extended_id=False)
    assert wheel.decode_checked(forged)[2] == "auth"
    clock.t += PERIOD_S
    # The run's own frames played back: every one older than the last accepted.
    for frame in sent[:-1]:
        assert wheel.decode_checked(frame)[2] == "auth", frame
    # The latest one again is a repeat of what was applied (the E2E check says "repeated").
    assert wheel.decode_checked(sent[-1])[2] is None
    # A frame older than STREAM_GAP_MS, to a receiver that has seen nothing yet (an old run's
    # log played into a new run): stale.
    fresh = plain.with_session(SecOCSession(KEY, "WHEEL_R", clock))
    clock.t += 2 * STREAM_GAP_MS / 1000
    assert fresh.decode_checked(sent[5])[2] == "auth"
    # And the stream goes on.
    assert wheel.decode_checked(command(master, 21 % 16))[2] is None
    assert wheel.session is not None and wheel.session.rejected == {"TORQUE_CMD": 21}


def test_a_nodes_own_frames_played_back_fail_but_a_second_senders_verify(plain: Codec) -> None:
    """What a node sent counts as accepted by it: the copy of its own frame played back is
    stale to it (a replay is no duplicate node), a newer frame of a second sender with the
    key verifies (a duplicate id, proven)."""
    clock = FakeClock()
    master, _ = pair(plain, clock)
    sent = []
    for tick in range(10):
        sent.append(command(master, tick % 16))
        clock.t += PERIOD_S
    for frame in sent[:-1]:
        assert master.decode_checked(frame)[2] == "auth", frame
    twin = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    clock.t += PERIOD_S
    assert master.decode_checked(command(twin, 10))[2] is None


def test_a_wrong_key_is_named_and_logged_once_then_counted(
    plain: Codec, caplog: pytest.LogCaptureFixture
) -> None:
    clock = FakeClock()
    master, wheel = pair(plain, clock, rx_key=OTHER_KEY)
    with caplog.at_level(logging.WARNING, logger="can_db.secoc"):
        for tick in range(10):
            assert wheel.decode_checked(command(master, tick))[2] == "auth"
            clock.t += PERIOD_S
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1, lines
    assert lines[0].startswith(
        "Node(WHEEL_L): authentication failed for TORQUE_CMD from MASTER: keys differ?"
    )


def test_authentication_off_on_one_side_is_said_on_the_other(
    plain: Codec, caplog: pytest.LogCaptureFixture
) -> None:
    clock = FakeClock()
    off = plain.with_session(SecOCSession(None, "MASTER", clock))
    on = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    frame = command(off, 3)
    assert bytes(frame.data) == bytes(command(plain, 3).data)  # off: the plain codec's bytes
    with caplog.at_level(logging.WARNING, logger="can_db.secoc"):
        assert on.decode_checked(frame)[2] == "auth"
        wheel_off = plain.with_session(SecOCSession(None, "WHEEL_R", clock))
        assert wheel_off.decode_checked(command(on, 4))[2] == "crc"
        assert wheel_off.decode_checked(frame)[2] is None
    lines = [r.getMessage() for r in caplog.records]
    assert "TORQUE_CMD from MASTER carries no MAC, only the CRC of authentication off" in lines[0]
    assert "fails the CRC of authentication off: does its sender authenticate?" in lines[1]


def test_a_brute_force_changes_one_sample_per_forgery_and_never_locks_the_stream_out(
    plain: Codec,
) -> None:
    """A keyless sender floods random WHEEL_STATUS_L frames (random MAC, its counter random
    or the genuine stream's next) at 3 kHz between the genuine statuses at 200 Hz: 200,000
    forged frames. Every genuine frame is accepted, but one whose freshness value a forgery
    took just before it (the forgery stood in for that one sample); each forgery accepted is
    accepted once. A window that only moves forward failed this: an accepted forgery's FV
    ahead of the clock made the next genuine statuses stale."""
    import random

    rng = random.Random(20)
    clock = FakeClock()
    wheel = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    master = SecOCSession(KEY, "MASTER", clock)
    layout = plain.secured("WHEEL_STATUS_L")
    assert layout is not None
    values = dict(plain.defaults("WHEEL_STATUS_L"))
    forged_per_period = 15  # 3 kHz against 200 Hz
    accepted: list[bytes] = []
    took_its_place = refused = tick = 0
    while tick * forged_per_period < 200_000:
        counter = tick % 16
        values["WHEEL_STATUS_COUNTER"] = counter
        genuine = bytes(wheel.encode("WHEEL_STATUS_L", values).data)
        forged_same_counter = False
        for k in range(forged_per_period):
            data = bytearray(rng.randbytes(8))
            fake = counter if k % 2 else rng.randrange(16)
            data[5] = (data[5] & 0xF0) | fake
            stamp = clock.t - 0.005 + (k + 1) * 0.005 / (forged_per_period + 1)
            if master.verify(layout, bytes(data), fake, stamp):
                accepted.append(bytes(data))
                forged_same_counter |= fake == counter
        if not master.verify(layout, genuine, counter, clock.t):
            refused += 1
            took_its_place += forged_same_counter
        else:
            # The forgeries accepted so far, played back: none is accepted twice.
            for old in accepted[-3:]:
                assert not master.verify(layout, old, old[5] & 0x0F, clock.t), old.hex()
        clock.t += PERIOD_S
        tick += 1
    assert len(accepted) >= 3  # the odds: about 3 candidates a frame, 2^16 MACs
    assert refused == took_its_place, (refused, took_its_place, len(accepted))
    assert refused <= len(accepted)


def test_a_burst_of_emergencies_in_one_millisecond_verifies_at_a_receiver_booted_late(
    plain: Codec,
) -> None:
    """EMCY frames are sporadic, their counter +1 a frame: five within a millisecond get
    five freshness values, and a receiver started after they were sent (it has accepted
    nothing of that message) verifies each, once; the compiled codec covers them."""
    clock = FakeClock()
    master = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    assert plain.plan("EMCY_MASTER") is not None and plain.secured("EMCY_MASTER") is not None
    values = {**plain.defaults("EMCY_MASTER"), "ERROR_CODE": "BAD_FRAME", "FAULT_DETAIL": "AUTH"}
    burst = []
    for counter in range(5):
        burst.append(master.encode("EMCY_MASTER", {**values, "EMCY_COUNTER": (9 + counter) % 16}))
        burst[-1].timestamp = clock.t
        clock.t += 0.0002
    assert len({bytes(f.data[5:]) for f in burst}) == 5
    clock.t += 0.010
    wheel = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    for frame in burst:
        name, got, fault = wheel.decode_checked(frame)
        assert (name, fault) == ("EMCY_MASTER", None)
        assert got["ERROR_CODE"] == 33296 and got["FAULT_DETAIL"] == 9
        assert wheel.session is not None and wheel.session.source == "MASTER"
    assert [wheel.decode_checked(f)[2] for f in burst[:-1]] == ["auth"] * 4


def test_a_forged_emergency_fails_with_auth(plain: Codec) -> None:
    clock = FakeClock()
    hmi = plain.with_session(SecOCSession(KEY, "HMI", clock))
    values = {**plain.defaults("EMCY_WHEEL_L"), "ERROR_CODE": "NO_ERROR", "EMCY_COUNTER": 3}
    forged = plain.encode("EMCY_WHEEL_L", values)  # no key: the CRC of authentication off
    assert hmi.decode_checked(forged) == ("EMCY_WHEEL_L", {}, "auth")
    bent = bytearray(
        plain.with_session(SecOCSession(KEY, "WHEEL_L", clock)).encode("EMCY_WHEEL_L", values).data
    )
    bent[0] ^= 1  # another error code under a good MAC
    msg = can.Message(arbitration_id=0x082, data=bent, is_extended_id=False)
    assert hmi.decode_checked(msg) == ("EMCY_WHEEL_L", {}, "auth")


def test_the_standby_macs_the_masters_messages_in_a_slot_of_its_own(plain: Codec) -> None:
    """MASTER_B, after its takeover, sends TORQUE_CMD and MASTER_STATUS with MASTER's IDs
    in its own DataID slot: a wheel verifies either and says whose it was; MASTER's MACs are
    those of DataID = CAN ID, as before slots existed; a standby frame replayed fails."""
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    clock = FakeClock()
    master = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    standby = plain.with_session(SecOCSession(KEY, "MASTER_B", clock))
    wheel = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    session = wheel.session
    assert session is not None
    first = command(master, 0)
    # The reference CMAC over the CAN ID, the authentic bytes and the FV (the clock in ms
    # moved to the counter's low bits): MASTER's MAC is what it was.
    fv = int(clock.t * 1000) - 7
    fv += (0 - fv) % 16
    mac = cmac.CMAC(algorithms.AES(KEY))
    mac.update(b"\x01\x10" + bytes(first.data[:5]) + fv.to_bytes(8, "big"))
    assert bytes(first.data[5:]) == mac.finalize()[:3]
    assert wheel.decode_checked(first)[2] is None and session.source == "MASTER"
    clock.t += PERIOD_S
    taken = command(standby, 1)
    assert bytes(taken.data[5:]) != bytes(
        command(plain.with_session(SecOCSession(KEY, "MASTER", FakeClock(clock.t))), 1).data[5:]
    )
    assert wheel.decode_checked(taken)[2] is None and session.source == "MASTER_B"
    clock.t += PERIOD_S
    assert wheel.decode_checked(command(standby, 2))[2] is None and session.source == "MASTER_B"
    assert wheel.decode_checked(taken)[2] == "auth" and session.source is None
    status = {**plain.defaults("MASTER_STATUS"), "STATE": 2, "MASTER_STATUS_COUNTER": 4}
    hmi = plain.with_session(SecOCSession(KEY, "HMI", clock))
    assert hmi.decode_checked(standby.encode("MASTER_STATUS", status))[2] is None
    assert hmi.session is not None and hmi.session.source == "MASTER_B"
    # Emergencies are each node's own: the standby's are EMCY_MASTER_B, one slot.
    assert [n for n, _ in plain.secured("EMCY_MASTER").slots] == ["MASTER"]


# -- keys -----------------------------------------------------------------------------------


def test_the_per_user_key_is_made_once_private_and_found_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    path = default_key_file()
    assert path == tmp_path / "escooter" / "secoc.key"
    first = Security.from_options()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert Security.from_options().key == first.key == ensure_key(path) == read_key(path)
    assert Security.from_options(path).key == first.key
    assert Security.from_options(no_auth=True).key is None


def test_unusable_key_files_are_refused_with_the_fix(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="does not exist"):
        read_key(tmp_path / "none.key")
    loose = tmp_path / "loose.key"
    loose.write_text(KEY.hex())
    loose.chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        read_key(loose)
    short = tmp_path / "short.key"
    short.write_text("abcd")
    short.chmod(0o600)
    with pytest.raises(KeyFileError, match="32 hex digits"):
        read_key(short)
    with pytest.raises(KeyFileError, match="contradict"):
        Security.from_options(short, no_auth=True)


# -- rides in lock-step ---------------------------------------------------------------------

RIDE_S = 3.0
ATTACK_TICK = 300  # t = 1.5 s: balancing, well after the calibration


@dataclass
class Ride:
    """The five nodes of `ride` on in-process buses, each with its own `Security`, and a
    bus object of the attacker's and one of the sniffer's on the same channels."""

    security: dict[str, Security]
    duration_s: float = RIDE_S
    nodes: dict[str, Node] = field(init=False)
    log: list[tuple[int, str, dict]] = field(default_factory=list)  # (tick, name, signals)

    def __post_init__(self) -> None:
        scenario = with_overrides(builtin("ride"), duration_s=self.duration_s)
        self.boards = make_boards(scenario, Mode.LOCKSTEP)
        buses = inproc_buses()
        self.nodes = {
            board.node: Node(
                board,
                buses(),
                Mode.LOCKSTEP,
                codecs=self.security.get(board.node, Security.off()).codecs(board.node),
            )
            for board in self.boards.in_order()
        }
        self.attacker = buses([VEHICLE])[VEHICLE]
        self.sniffer = buses()
        self.codecs = {VEHICLE: Codec(can_db.load_vehicle()), IO: Codec(can_db.load_io())}
        self.scheduler = LockstepScheduler(list(self.nodes.values()))
        self.scheduler.start()
        self.recorded: list[can.Message] = []

    @property
    def tick(self) -> int:
        return self.boards.plant.tick

    def advance_to(self, tick: int) -> None:
        plant = self.boards.plant
        while plant.tick < tick and not plant.finished:
            assert self.scheduler.step() > 0, f"stalled at tick {plant.tick}"
        self._sniff()

    def _sniff(self) -> None:
        for role, bus in self.sniffer.items():
            while (msg := bus.recv(0)) is not None:
                if role == VEHICLE:
                    self.recorded.append(msg)
                name = self.codecs[role].name_of(msg)
                if name is not None and self.codecs[role].check(name, bytes(msg.data)) != "length":
                    decoded = self.codecs[role].decode(msg)
                    self.log.append((self.tick, name, decoded[1] if decoded else {}))

    def finish(self) -> None:
        plant = self.boards.plant
        while not plant.finished:
            self.advance_to(plant.tick + 50)
        self.scheduler.stop()
        self._sniff()

    def drives(self) -> list[float]:
        return [s["DRIVE_TORQUE"] for _, n, s in self.log if n.startswith("MOTOR_DRIVE_")]

    def first(self, tick: int, test) -> int | None:
        """The tick of the first logged frame at or after `tick` that passes `test`."""
        return next((t for t, n, s in self.log if t >= tick and test(n, s)), None)


def everyone(key: bytes) -> dict[str, Security]:
    return {n: Security(key, "test") for n in (*can_db.NODE_IDS, "PLANT")}


@pytest.fixture(scope="module")
def reference():
    """The ride as `escooter sim` runs it, without authentication."""
    trajectory, _, _ = run_lockstep(with_overrides(builtin("ride"), duration_s=RIDE_S))
    return trajectory


def same_ride(a, b) -> bool:
    return len(a) > 0 and a.rows == b.rows


# What the plant records of the master's status frames (MASTER_STATUS, MASTER_YAW,
# MASTER_ADAPT): display data without a MAC, which a replay changes on the recording and
# the HMI but in no board's control.
BROADCASTS = {"theta_est", "theta_dot_est", "delta_est", "delta_dot_est", "delta_ref",
              "delta_dot_ref", "ghat", "tauhat", "hhat"}  # fmt: skip


def same_physics(a, b) -> bool:
    """Float for float the same ride, the master's broadcasts aside."""
    keep = [i for i, name in enumerate(COLUMNS) if name not in BROADCASTS]
    return (
        len(a) > 0
        and len(a.rows) == len(b.rows)
        and all(
            [r[i] for i in keep] == [q[i] for i in keep]
            for r, q in zip(a.rows, b.rows, strict=True)
        )
    )


def test_an_authenticated_ride_equals_the_sim_float_for_float(reference) -> None:
    ride = Ride(everyone(KEY))
    ride.finish()
    plant = ride.boards.plant
    assert not plant.plant.fell
    assert same_ride(plant.trajectory, reference)
    for node in ride.nodes.values():
        assert not any(
            reason == "auth" for faults in node.stats.bad.values() for reason in faults
        ), node


@pytest.fixture(scope="module")
def rogue_ride() -> tuple[Ride, list[str]]:
    """The issue's probe: 500 well-formed TORQUE_CMD for 60 N·m at 1 kHz (5 a period), the
    counter each tick's own and the CRC of authentication off, from t = 1.5 s."""
    ride = Ride(everyone(KEY))
    rogue = Codec(can_db.load_vehicle())
    ride.advance_to(ATTACK_TICK)
    handler = _Lines()
    secoc_log = logging.getLogger("can_db.secoc")
    secoc_log.addHandler(handler)
    try:
        for k in range(100):
            for _ in range(5):
                ride.attacker.send(command(rogue, (ride.tick + 1) % 16, torque=60.0))
            ride.advance_to(ATTACK_TICK + k + 1)
        ride.finish()
    finally:
        secoc_log.removeHandler(handler)
    return ride, handler.lines


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_the_rogue_probe_is_never_applied_and_reported_within_20_ms(rogue_ride) -> None:
    ride, lines = rogue_ride
    assert max(abs(t) for t in ride.drives()) < 30.0  # the ride's own torques; never 60
    for side in ("WHEEL_L", "WHEEL_R"):
        assert ride.nodes[side].stats.bad["TORQUE_CMD"]["auth"] == 500
        flagged = ride.first(
            ATTACK_TICK,
            lambda n, s, side=side: n == f"WHEEL_STATUS_{side[-1]}" and s["FAULT_CMD_BAD"] == 1,
        )
        assert flagged is not None and (flagged - ATTACK_TICK) * PERIOD_S <= 0.020, flagged
        assert any(
            line.startswith(f"Node({side}): TORQUE_CMD from MASTER carries no MAC")
            for line in lines
        ), lines
    # One line per receiver at once, then counts at most every second: not 500 lines.
    assert len(lines) <= 3 * 3, lines


def test_the_rogue_probe_does_not_make_the_ride_fall(rogue_ride, reference) -> None:
    ride, _ = rogue_ride
    assert not ride.boards.plant.plant.fell
    # Not one rogue frame changed the ride: float for float the unattacked one.
    assert same_ride(ride.boards.plant.trajectory, reference)


@pytest.fixture(scope="module")
def replay_ride() -> Ride:
    """The run's own TORQUE_CMD and WHEEL_STATUS_L/R of t = 1.0 … 1.5 s, played back at
    their own rate from t = 1.5 s."""
    ride = Ride(everyone(KEY))
    ride.advance_to(ATTACK_TICK - 100)
    start = len(ride.recorded)
    ride.advance_to(ATTACK_TICK)
    old = [m for m in ride.recorded[start:] if m.arbitration_id in (0x110, 0x120, 0x121)]
    assert len(old) == 300  # 100 periods of TORQUE_CMD and both wheels' status
    for k in range(0, len(old), 3):
        for msg in old[k : k + 3]:
            ride.attacker.send(msg)
        ride.advance_to(ATTACK_TICK + k // 3 + 1)
    ride.finish()
    return ride


def test_the_runs_own_frames_replayed_are_rejected(replay_ride: Ride) -> None:
    ride = replay_ride
    for side in ("WHEEL_L", "WHEEL_R"):
        assert ride.nodes[side].stats.bad["TORQUE_CMD"]["auth"] == 100
    assert ride.nodes["MASTER"].stats.bad["WHEEL_STATUS_L"]["auth"] == 100
    assert ride.nodes["MASTER"].stats.bad["WHEEL_STATUS_R"]["auth"] == 100


def test_a_replay_does_not_make_the_ride_fall(replay_ride: Ride, reference) -> None:
    assert not replay_ride.boards.plant.plant.fell
    assert same_ride(replay_ride.boards.plant.trajectory, reference)


@pytest.fixture(scope="module")
def whole_log_replay() -> Ride:
    """Every frame of the vehicle bus of t = 1.0 … 1.5 s (heartbeats, statuses, positions,
    commands: what can.player plays from a candump) played back from t = 1.5 s, and short
    frames on the secured IDs (a fuzzer's)."""
    ride = Ride(everyone(KEY))
    ride.advance_to(ATTACK_TICK - 100)
    start = len(ride.recorded)
    ride.advance_to(ATTACK_TICK)
    old = ride.recorded[start:]
    per_tick = -(-len(old) // 100)
    for k in range(100):
        for msg in old[k * per_tick : (k + 1) * per_tick]:
            ride.attacker.send(msg)
        for frame_id in (0x110, 0x120, 0x121):
            ride.attacker.send(can.Message(arbitration_id=frame_id, data=bytes(3),
                                           is_extended_id=False))  # fmt: skip
        ride.advance_to(ATTACK_TICK + k + 1)
    ride.finish()
    return ride


def test_a_whole_log_replayed_is_reported_once_and_changes_nothing(
    whole_log_replay: Ride, reference
) -> None:
    """Its heartbeats carry no MAC, so with SecOC on they prove no second node: each
    driving board says so once (DUPLICATE_NODE_ID, AUTH) and acts on none of it, and the
    short frames fail SecOC below E2E: float for float the unattacked ride (but what the
    plant records of the master's unauthenticated broadcasts, which the old ones
    interleave)."""
    ride = whole_log_replay
    assert not ride.boards.plant.plant.fell
    assert same_physics(ride.boards.plant.trajectory, reference)
    emcy = can_db.load_vehicle().get_message_by_name("EMCY_MASTER")
    codes = {str(v): int(k) for k, v in emcy.get_signal_by_name("ERROR_CODE").choices.items()}
    details = emcy.get_signal_by_name("FAULT_DETAIL").choices
    boards = ride.boards
    for board, firmware in (("MASTER", boards.master), ("WHEEL_L", boards.wheel_left),
                            ("WHEEL_R", boards.wheel_right)):  # fmt: skip
        said = [str(details[s["FAULT_DETAIL"]]) for _, n, s in ride.log
                if n == f"EMCY_{board}"
                and s["ERROR_CODE"] == codes["DUPLICATE_NODE_ID"]]  # fmt: skip
        assert said and set(said) == {"AUTH"}, (board, said)
        assert not firmware.duplicates  # reported, not acted on
    # This board's own secured frames played back fail their MAC: no duplicate either.
    assert ride.nodes["WHEEL_L"].stats.bad["WHEEL_STATUS_L"]["auth"] > 0
    assert ride.nodes["MASTER"].stats.bad["TORQUE_CMD"]["auth"] > 0


def test_a_board_with_another_key_is_refused_and_both_sides_say_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    security = everyone(KEY)
    security["WHEEL_L"] = Security(OTHER_KEY, "test")
    with caplog.at_level(logging.WARNING, logger="can_db.secoc"):
        ride = Ride(security, duration_s=1.0)
        # In lock-step the master waits for the status it cannot verify: the loop stops,
        # as a multi-process run would re-send ticks into the same refusal.
        while ride.scheduler.step() > 0 and ride.tick < 200:
            pass
        ride.scheduler.stop()
        ride._sniff()
    lines = [r.getMessage() for r in caplog.records]
    assert any(
        line.startswith(
            "Node(WHEEL_L): authentication failed for TORQUE_CMD from MASTER: keys differ? "
            "Both sides need the same --secoc-key file"
        )
        for line in lines
    ), lines
    assert any(
        line.startswith(
            "Node(MASTER): authentication failed for WHEEL_STATUS_L from WHEEL_L: keys differ?"
        )
        for line in lines
    ), lines
    # The left wheel never drove a command of the master's.
    left = [s["DRIVE_TORQUE"] for _, n, s in ride.log if n == "MOTOR_DRIVE_L"]
    assert left and all(t == 0.0 for t in left)


def test_authentication_off_rides_as_the_sim_and_warns(
    reference, caplog: pytest.LogCaptureFixture
) -> None:
    off = Security.off()
    with caplog.at_level(logging.WARNING, logger="escooter.keys"):
        off.announce("master")
    assert "authentication OFF (--no-auth)" in caplog.text
    ride = Ride({})  # every node off
    ride.finish()
    assert same_ride(ride.boards.plant.trajectory, reference)


# -- the real-time probes on the loopback fallback ------------------------------------------

# Long enough for the attack after the ride balances: the replay's 3 s are recorded first,
# then python -m can.player takes seconds to start on a loaded machine.
REALTIME_RIDE_S = {"rogue": 8.0, "replay": 16.0}
ROGUE_FRAMES = 500
RUNNER_NAMES = {"MASTER": "master", "WHEEL_L": "wheel_left", "WHEEL_R": "wheel_right"}


@dataclass
class RealtimeAttack:
    log_dir: Path
    rogue_sent: int = 0
    old: list[tuple[int, bytes]] = field(default_factory=list)  # what can.player played
    status: int = 0
    metrics: dict = field(default_factory=dict)  # what `escooter run --json` printed
    attacked: bool = False  # the ride balanced, and the attack was made

    def frames(self) -> list[can.Message]:
        return list(can.CanutilsLogReader(self.log_dir / "vehicle.log"))

    def stats(self, node: str) -> dict:
        return json.loads((self.log_dir / f"{node}.json").read_text())["stats"]


def _stopped_at(frames: list[can.Message]) -> dict[str, float]:
    """When each board stopped (its STOPPED heartbeat): what came later, it never heard."""
    return {
        node: min(
            (m.timestamp for m in frames if m.arbitration_id == 0x700 + node_id and m.data[0] == 4),
            default=math.inf,
        )
        for node, node_id in can_db.NODE_IDS.items()
    }


def _sniff_until(bus: can.BusABC, until: float) -> list[can.Message]:
    out = []
    while time.time() < until:
        msg = bus.recv(0.05)
        if msg is not None:
            out.append(msg)
    return out


def _attacked_ride(base: Path, attack: str) -> RealtimeAttack:
    """`escooter run --mode realtime` of `ride` with its default, per-user key (a fresh
    one, made by the run), attacked 0.5 s after it balances: "rogue", 500 well-formed
    TORQUE_CMD for 60 N·m at 1 kHz from a bus object of the test's, each with the counter
    of the master's next command and the CRC of authentication off; or "replay", 3 s of the
    ride's own vehicle bus, recorded from then on, played back with ``python -m can.player``.
    One attack a ride: while the E2E supervision makes a ride fall of either, the other
    would find it over."""
    from escooter.recorder import candump_line
    from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

    base.mkdir(parents=True, exist_ok=True)
    log_dir = base / "run"
    vehicle_port, io_port = free_ports(2)
    group = "239.74.67.91"
    env = {**os.environ, "XDG_CONFIG_HOME": str(base / "config")}
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(REALTIME_RIDE_S[attack]), "--log-dir", str(log_dir), "--json",
         "--vehicle", f"loopback:{group},port={vehicle_port}",
         "--io", f"loopback:239.74.67.92,port={io_port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    result = RealtimeAttack(log_dir)
    bus = LoopbackMulticastBus(channel=group, port=vehicle_port)
    try:
        end = time.monotonic() + 240  # five processes start slowly on a loaded machine
        plain = Codec(can_db.load_vehicle())
        balancing = 0  # MASTER_STATUS frames saying so, from the bus itself (the HMI, at a
        while balancing < 10 and run.poll() is None:  # lower priority, may draw it seconds
            assert time.monotonic() < end, "the ride never got to BALANCING"  # late)
            msg = bus.recv(0.05)
            if msg is not None and plain.name_of(msg) == "MASTER_STATUS":
                balancing += plain.decode(msg)[1]["STATE"] == 2
        result.attacked = balancing >= 10  # or the ride ended first (a host stall at start)
        if result.attacked and attack == "replay":
            old = _sniff_until(bus, time.time() + 3.0)
            replay = base / "old.log"
            replay.write_text("".join(candump_line(m, "vcan0") + "\n" for m in old))
            result.old = [(m.arbitration_id, bytes(m.data)) for m in old]
            player = subprocess.run(
                [sys.executable, "-m", "can.player", "-i", "loopback", "-c", group,
                 "--bus-kwargs", f"port={vehicle_port}", "--", str(replay)],
                cwd=ROOT, capture_output=True, timeout=60,
            )  # fmt: skip
            assert player.returncode == 0, player.stderr.decode()
        elif result.attacked:
            _sniff_until(bus, time.time() + 0.5)
            rogue = Codec(can_db.load_vehicle())
            counter = 0
            next_at = time.monotonic()
            while result.rogue_sent < ROGUE_FRAMES:
                while (msg := bus.recv(0)) is not None:
                    if msg.arbitration_id == 0x110:
                        counter = (msg.data[4] >> 4) & 0xF
                bus.send(command(rogue, (counter + 1) % 16, torque=60.0))
                result.rogue_sent += 1
                next_at += 0.001
                time.sleep(max(0.0, next_at - time.monotonic()))
        out, err = run.communicate(timeout=120)
        result.status = run.returncode
        result.metrics = json.loads(out)
        (base / "run.err").write_bytes(err)
    finally:
        bus.shutdown()
        if run.poll() is None:
            run.kill()
            run.wait()
    return result


def _attacked_ride_on_a_steady_host(base: Path, attack: str) -> RealtimeAttack:
    """`_attacked_ride`, once more if the first ride did not end well while the host
    stopped a CPU of this VM past the wheels' command timeout (its metrics' host_stalls,
    escooter/host_steal.py): the wheels then go safe as they must, whatever the attack.
    The second ride counts, however it goes."""
    for attempt in ("first", "again"):
        result = _attacked_ride(base / attempt, attack)
        if result.status == 0 or not stalls_past_watchdog(result.metrics):
            break
    assert result.attacked, ("the ride ended before it balanced", result.metrics)
    return result


@pytest.fixture(scope="module")
def realtime_rogue(tmp_path_factory: pytest.TempPathFactory) -> RealtimeAttack:
    return _attacked_ride_on_a_steady_host(tmp_path_factory.mktemp("realtime_rogue"), "rogue")


@pytest.fixture(scope="module")
def realtime_replay(tmp_path_factory: pytest.TempPathFactory) -> RealtimeAttack:
    return _attacked_ride_on_a_steady_host(tmp_path_factory.mktemp("realtime_replay"), "replay")


@pytest.mark.slow
def test_realtime_rogue_is_never_applied_and_reported_within_20_ms(
    realtime_rogue: RealtimeAttack,
) -> None:
    plain = Codec(can_db.load_vehicle())
    frames = realtime_rogue.frames()
    # What the recorder heard of the rogue: 60 N·m under the CRC of authentication off
    # (a genuine frame's MAC passes that CRC once in 256, but never asks for 60 N·m).
    rogue = [
        m
        for m in frames
        if m.arbitration_id == 0x110
        and plain.check("TORQUE_CMD", m.data) is None
        and plain.decode(m)[1]["TORQUE_L"] == 60.0
    ]
    assert len(rogue) >= 0.9 * ROGUE_FRAMES
    first = rogue[0].timestamp
    stopped = _stopped_at(frames)
    io_codec = Codec(can_db.load_io())
    io = [m for m in can.CanutilsLogReader(realtime_rogue.log_dir / "io.log")]
    for side, asked in (("L", 60.0), ("R", -60.0)):
        # Never applied: no motor drive of the rogue's torque (the genuine commands of a
        # ride, or of a fall, turn both wheels the same way).
        drives = [
            io_codec.decode(m)[1]["DRIVE_TORQUE"]
            for m in io
            if io_codec.name_of(m) == f"MOTOR_DRIVE_{side}" and m.timestamp >= first
        ]
        assert drives and asked not in drives
        # Reported: the next status frames say FAULT_CMD_BAD, within 20 ms of the first.
        flagged = [
            m.timestamp
            for m in frames
            if plain.name_of(m) == f"WHEEL_STATUS_{side}"
            and m.timestamp >= first
            and m.data[4] & 0x02
        ]
        assert flagged and flagged[0] - first <= 0.020, (side, flagged[:1], first)
        # Every rogue frame the recorder heard while the wheel ran, rejected (the loopback
        # fallback may lose a few of a 1 kHz burst on the way to a wheel).
        heard = [m for m in rogue if m.timestamp < stopped[f"WHEEL_{side}"]]
        bad = realtime_rogue.stats(RUNNER_NAMES[f"WHEEL_{side}"])["bad"]
        assert bad["TORQUE_CMD"]["auth"] >= 0.9 * len(heard), (bad, len(heard))


@pytest.mark.slow
def test_realtime_replay_is_rejected(realtime_replay: RealtimeAttack) -> None:
    frames = realtime_replay.frames()
    stopped = _stopped_at(frames)
    # The replayed frames the recorder heard: second copies of the old log's frames.
    old = set(realtime_replay.old)
    seen: dict[tuple[int, bytes], int] = {}
    replayed: list[can.Message] = []
    for m in frames:
        key = (m.arbitration_id, bytes(m.data))
        if key in old:
            seen[key] = seen.get(key, 0) + 1
            if seen[key] > 1:
                replayed.append(m)
    for node, name, frame_id in (
        ("WHEEL_L", "TORQUE_CMD", 0x110),
        ("WHEEL_R", "TORQUE_CMD", 0x110),
        ("MASTER", "WHEEL_STATUS_L", 0x120),
        ("MASTER", "WHEEL_STATUS_R", 0x121),
    ):
        heard = [
            m for m in replayed if m.arbitration_id == frame_id and m.timestamp < stopped[node]
        ]
        assert len(heard) > 20, (node, name, "the replay never reached the ride")
        bad = realtime_replay.stats(RUNNER_NAMES[node])["bad"]
        # Every one rejected (the loopback fallback may lose a few on the way to a node).
        assert bad[name]["auth"] >= 0.9 * len(heard), (node, bad, len(heard))


@pytest.mark.slow
def test_a_realtime_rogue_does_not_make_the_ride_fall(realtime_rogue: RealtimeAttack) -> None:
    """Forged commands fail their MAC below the E2E check (AUTOSAR's layering): they never
    make the genuine stream INVALID, so the wheels ride on; the attack's emergency clears."""
    metrics = realtime_rogue.metrics
    assert metrics["fell"] is False and realtime_rogue.status == 0, metrics["host_stalls"]


@pytest.mark.slow
def test_a_replayed_log_is_reported_as_an_impostor_and_the_ride_goes_on(
    realtime_replay: RealtimeAttack,
) -> None:
    """An old log carries the boards' heartbeats too, which no key protects. With SecOC on
    they prove no second node (issue 12 §4 against §2): each driving board says so once, an
    emergency DUPLICATE_NODE_ID with the detail AUTH, acts on none of it, and the ride goes
    on (docs/security.md)."""
    plain = Codec(can_db.load_vehicle())
    emcy = plain.message("EMCY_MASTER")
    codes = emcy.get_signal_by_name("ERROR_CODE").choices
    details = emcy.get_signal_by_name("FAULT_DETAIL").choices
    old = set(realtime_replay.old)
    said = set()
    for m in realtime_replay.frames():
        name = plain.name_of(m) or ""
        if name.startswith("EMCY_") and (m.arbitration_id, bytes(m.data)) not in old:
            signals = plain.decode(m)[1]
            said.add((name, str(codes[int(signals["ERROR_CODE"])]),
                      str(details[int(signals["FAULT_DETAIL"])])))  # fmt: skip
    for board in ("EMCY_MASTER", "EMCY_WHEEL_L", "EMCY_WHEEL_R"):
        assert (board, "DUPLICATE_NODE_ID", "AUTH") in said, said
    metrics = realtime_replay.metrics
    assert metrics["fell"] is False and realtime_replay.status == 0, metrics["host_stalls"]


def test_a_second_board_with_the_key_is_proven_by_three_frames_not_one(plain: Codec) -> None:
    """One frame of this board's own id that verifies may be a replayed frame whose 16-bit
    MAC matched another freshness value: a second board is proven by three within 0.1 s
    (it sends every period); a frame that fails its MAC is counted, never a duplicate."""
    from types import SimpleNamespace

    from firmware.runtime.receive import PROOF_FRAMES, Receiver
    from firmware.runtime.routing import RxEntry, message_info
    from firmware.runtime.stats import NodeStats

    clock = FakeClock()
    own = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    twin = plain.with_session(SecOCSession(KEY, "WHEEL_L", clock))
    name = "WHEEL_STATUS_L"
    info = message_info(own, name, "WHEEL_L")
    entry = RxEntry(VEHICLE, name, own, info, (VEHICLE, name), own=True, tick=False)
    route = SimpleNamespace(rx={own.message(name).frame_id: entry})
    stats = NodeStats()
    receiver = Receiver(stats, node="WHEEL_L")
    values = {s: 0 for s in info.required}

    def frame(codec: Codec, counter: int) -> can.Message:
        msg = codec.encode(name, {**values, "WHEEL_STATUS_COUNTER": counter})
        msg.is_rx = True  # another sender's
        return msg

    sent = [frame(own, k) for k in range(5)]  # this board's own, on the bus
    clock.t += PERIOD_S
    assert receiver.accept(sent[0], route, now=clock.t) is None  # played back: stale
    assert stats.bad[name]["auth"] == 1 and not receiver.duplicates
    accepted = []
    for k in range(PROOF_FRAMES):
        clock.t += PERIOD_S
        accepted.append(receiver.accept(frame(twin, (5 + k) % 16), route, now=clock.t))
    assert accepted[:-1] == [None] * (PROOF_FRAMES - 1)  # one or two: not yet
    assert accepted[-1] is not None and accepted[-1].duplicate_of == "WHEEL_L"
    assert accepted[-1].proven and receiver.duplicates[name] == 1


def test_a_replay_refused_in_real_time_leaves_the_next_unsecured_frame_alone(
    plain: Codec,
) -> None:
    """The latest TORQUE_CMD again, byte for byte, is a replay in real time (refused as
    "auth"); the unsecured frame read after it (MASTER_ADAPT, no MAC) is decoded as ever:
    what the session says of its last verify speaks of the secured frame only."""
    from types import SimpleNamespace

    from firmware.runtime.receive import Receiver
    from firmware.runtime.routing import RxEntry, message_info
    from firmware.runtime.stats import NodeStats

    clock = FakeClock()
    master = plain.with_session(SecOCSession(KEY, "MASTER", clock))
    plant = plain.with_session(SecOCSession(KEY, "PLANT", clock))
    entries = {}
    for name in ("TORQUE_CMD", "MASTER_ADAPT"):
        info = message_info(plant, name, "PLANT")
        entry = RxEntry(VEHICLE, name, plant, info, (VEHICLE, name), own=False, tick=False)
        entries[plant.message(name).frame_id] = entry
    route = SimpleNamespace(rx=entries)
    receiver = Receiver(NodeStats(), node="PLANT", realtime=True, wall_time=clock)
    command = master.encode(
        "TORQUE_CMD", {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1, "TORQUE_CMD_COUNTER": 3}
    )
    command.timestamp = clock.t
    first = receiver.accept(command, route, now=clock.t)
    assert first is not None and first.fault is None and first.authenticated
    again = receiver.accept(command, route, now=clock.t)
    assert again is not None and again.fault == "auth"  # a replay
    adapt = master.encode("MASTER_ADAPT", {"GHAT": 1.0, "TAUHAT": 2.0})
    adapt.timestamp = clock.t
    accepted = receiver.accept(adapt, route, now=clock.t)
    assert accepted is not None and accepted.fault is None and not accepted.authenticated


def test_a_sender_slower_than_real_time_holding_its_frames_is_followed(plain: Codec) -> None:
    """Lock-step on a slow machine (an emulated guest): a tick every 75 ms of wall time, and
    each frame encoded, then held 30 ms before it goes out (its stamp that much past its
    FV). Every frame verifies, the first too, none twice."""
    clock = FakeClock()
    master, wheel = pair(plain, clock)
    for tick in range(40):
        msg = command(master, tick % 16)
        clock.t += 0.030  # encoded, then held before it went out (the first too)
        msg.timestamp = clock.t
        assert wheel.decode_checked(msg)[2] is None, tick
        assert wheel.decode_checked(msg)[2] is None  # the same frame again: a repeat
        clock.t += 0.045
