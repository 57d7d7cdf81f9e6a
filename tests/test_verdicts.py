"""A run's verdict comes from what the boards said, authenticated: a frame on an EMCY ID
whose MAC does not verify is recorded as suspicious and never makes, or clears, a safety
stop. The forged frames are sent as a keyless attacker would: well-formed, with the CRC of
authentication off (or random bytes) in the MAC field."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

import can_db
from can_db.codec import Codec
from can_db.secoc import SecOCSession
from escooter.emergencies import judge_emergencies
from escooter.recorder import latched_faults

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(16))
T0 = 1_800_000_000.0  # a wall-clock time stamp, as a bus gives


class Board:
    """A board's EMCY sender with the key: its frames as a board's codec makes them, at
    the clock time the test gives, stamped as the bus would."""

    def __init__(self, node: str, message: str) -> None:
        self.now = T0
        session = SecOCSession(KEY, node, clock=lambda: self.now)
        self.codec = Codec(can_db.load_vehicle()).with_session(session)
        self.message = message
        self.counter = 0

    def emcy(self, at: float, code: str) -> can.Message:
        self.now = at
        values = {**self.codec.defaults(self.message), "ERROR_CODE": code}
        values["EMCY_COUNTER"] = self.counter
        self.counter = (self.counter + 1) % 16
        msg = self.codec.encode(self.message, values)
        msg.timestamp = at
        return msg


def forged(message: str, at: float, code: str, counter: int = 0) -> can.Message:
    """A keyless sender's frame: the DBC's layout, the CRC of authentication off."""
    plain = Codec(can_db.load_vehicle())
    values = {**plain.defaults(message), "ERROR_CODE": code, "EMCY_COUNTER": counter}
    msg = plain.encode(message, values)
    msg.timestamp = at
    return msg


def random_mac(msg: can.Message, rng: random.Random) -> can.Message:
    data = bytearray(msg.data)
    data[5:8] = rng.randbytes(3)  # EMCY_MAC, bits 40..63
    return can.Message(
        arbitration_id=msg.arbitration_id, data=data, is_extended_id=False, timestamp=msg.timestamp
    )


def test_a_forged_fault_is_suspicious_and_stops_nothing() -> None:
    rng = random.Random(20)
    frames = [
        forged("EMCY_HMI", T0 + 1.0, "GENERIC_ERROR"),
        random_mac(forged("EMCY_MASTER", T0 + 1.1, "TILT_CUTOFF", counter=5), rng),
    ]
    judged = judge_emergencies(frames, KEY)
    assert judged.genuine == [] and latched_faults(judged.genuine) == {}
    assert [(m, c, why) for _, m, c, why in judged.suspicious] == [
        ("EMCY_HMI", "GENERIC_ERROR", "auth"),
        ("EMCY_MASTER", "TILT_CUTOFF", "auth"),
    ]


def test_a_genuine_fault_stays_latched_through_a_forged_clear() -> None:
    wheel = Board("WHEEL_L", "EMCY_WHEEL_L")
    frames = [
        wheel.emcy(T0 + 1.0, "TORQUE_CMD_TIMEOUT"),
        forged("EMCY_WHEEL_L", T0 + 1.2, "NO_ERROR", counter=1),
    ]
    judged = judge_emergencies(frames, KEY)
    assert latched_faults(judged.genuine) == {"EMCY_WHEEL_L": "TORQUE_CMD_TIMEOUT"}
    assert [c for _, _, c, _ in judged.suspicious] == ["NO_ERROR"]


def test_a_genuine_fault_replayed_after_its_clear_is_refused() -> None:
    wheel = Board("WHEEL_R", "EMCY_WHEEL_R")
    fault = wheel.emcy(T0 + 1.0, "TORQUE_CMD_TIMEOUT")
    clear = wheel.emcy(T0 + 1.02, "NO_ERROR")
    replay = can.Message(
        arbitration_id=fault.arbitration_id,
        data=fault.data,
        is_extended_id=False,
        timestamp=T0 + 1.3,  # within the freshness window's age, after the clear
    )
    judged = judge_emergencies([fault, clear, replay], KEY)
    assert latched_faults(judged.genuine) == {}
    assert [(c, why) for _, _, c, why in judged.suspicious] == [("TORQUE_CMD_TIMEOUT", "auth")]


def test_a_boards_latest_frame_again_is_a_replay_in_real_time_a_resend_in_lock_step() -> None:
    wheel = Board("WHEEL_L", "EMCY_WHEEL_L")
    fault = wheel.emcy(T0 + 1.0, "TORQUE_CMD_TIMEOUT")
    again = can.Message(
        arbitration_id=fault.arbitration_id,
        data=fault.data,
        is_extended_id=False,
        timestamp=T0 + 1.005,
    )
    realtime = judge_emergencies([fault, again], KEY)
    assert [why for *_, why in realtime.suspicious] == ["replay"]
    lockstep = judge_emergencies([fault, again], KEY, realtime=False)
    assert lockstep.suspicious == [] and len(lockstep.genuine) == 2


def test_without_a_key_only_the_crc_sorts_the_frames() -> None:
    hmi = Board("HMI", "EMCY_HMI")
    hmi.counter = 3
    keyed = hmi.emcy(T0 + 2.0, "GENERIC_ERROR")  # its MAC fails the CRC, as 255 in 256 do
    frames = [keyed, forged("EMCY_WHEEL_L", T0 + 1.1, "TORQUE_CMD_TIMEOUT")]
    judged = judge_emergencies(frames, None)
    assert not judged.authenticated
    assert latched_faults(judged.genuine) == {"EMCY_WHEEL_L": "TORQUE_CMD_TIMEOUT"}
    assert [(c, why) for _, _, c, why in judged.suspicious] == [("GENERIC_ERROR", "crc")]


# -- a real `escooter run` ------------------------------------------------------------------

FORGED = 20  # frames the attacker sends, 10 ms apart


@pytest.mark.slow
def test_a_forged_emcy_never_turns_a_healthy_ride_into_a_safety_stop(tmp_path: Path) -> None:
    """`escooter run` of `balance` in lock-step (deterministic whatever the host's load),
    with its own per-user key; a bus object of the test's, holding no key, sends forged
    EMCY_HMI GENERIC_ERROR frames while it balances. The run exits 0, names the frames as
    suspicious on stderr and in the metrics, and latches no fault."""
    from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

    vehicle_port, io_port = free_ports(2)
    group = "239.74.67.93"
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config")}
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "lockstep", "--scenario", "balance",
         "--duration", "6", "--log-dir", str(tmp_path / "run"), "--json",
         "--vehicle", f"loopback:{group},port={vehicle_port}",
         "--io", f"loopback:239.74.67.94,port={io_port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    bus = LoopbackMulticastBus(channel=group, port=vehicle_port)
    rng = random.Random(7)
    sent = 0
    try:
        plain = Codec(can_db.load_vehicle())
        end = time.monotonic() + 240  # five processes start slowly on a loaded machine
        balancing = 0
        while balancing < 5 and run.poll() is None:
            assert time.monotonic() < end, "the ride never got to BALANCING"
            msg = bus.recv(0.05)
            if msg is not None and plain.name_of(msg) == "MASTER_STATUS":
                balancing += plain.decode(msg)[1]["STATE"] == 2
        while sent < FORGED and run.poll() is None:
            frame = forged("EMCY_HMI", time.time(), "GENERIC_ERROR", counter=sent % 16)
            bus.send(frame if sent % 2 == 0 else random_mac(frame, rng))
            sent += 1
            time.sleep(0.01)
        out, err = run.communicate(timeout=240)
    finally:
        bus.shutdown()
        if run.poll() is None:
            run.kill()
            run.wait()
    assert sent > 0, "the ride ended before the attack"
    metrics = json.loads(out)
    stderr = err.decode()
    assert metrics["plant_finished"] and not metrics["fell"], stderr
    assert metrics["latched_faults"] == {}, (metrics["latched_faults"], stderr)
    assert run.returncode == 0, stderr
    # All that the recorder heard before the ride ended (the rest came after it).
    claimed = [e[1:] for e in metrics["unauthenticated_emergencies"]]
    assert 0 < len(claimed) <= sent
    assert claimed == [["EMCY_HMI", "GENERIC_ERROR", "auth"]] * len(claimed)
    assert all(e[1] != "EMCY_HMI" for e in metrics["emergencies"])
    assert f"{len(claimed)} frame(s) on EMCY IDs were no board's word" in stderr
