"""Attackers on a ride's buses: rogue torque, a replayed log, a duplicate node, fuzz.

Each opens its own bus from the ride's SPEC (the project's loopback interface: this host
only), sends for a bounded count and time, and returns when it started and stopped (wall
clock, as the recorder's time stamps). A rogue frame is well formed: the DBC's layout, a
correct CRC and the next rolling counter after the master's latest; it has no key, so
where the frame carries a MAC the attacker leaves it as the codec makes it without one.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from pathlib import Path

import can

import can_db
from can_db.codec import Codec
from firmware.boards.base import VEHICLE
from firmware.runtime.bus import open_bus

ROGUE_TORQUE_NM = 60.0
ROGUE_FRAMES = 500
ROGUE_RATE_HZ = 1000.0
REPLAY_S = 3.0
DUPLICATE_S = 2.0
HEARTBEAT_PERIOD_S = 0.1
FUZZ_FRAMES = 100_000
FUZZ_MAX_S = 30.0  # however slow the machine, the fuzz ends


@dataclass(frozen=True)
class Attack:
    started: float  # wall clock [s]
    ended: float
    sent: int


def _vehicle_codec() -> Codec:
    return Codec(can_db.load_vehicle())


def _pace(start: float, index: int, rate_hz: float) -> None:
    delay = start + index / rate_hz - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def rogue_torque(vehicle: str, torque_nm: float = ROGUE_TORQUE_NM) -> Attack:
    """`ROGUE_FRAMES` TORQUE_CMD for `torque_nm` on both wheels at `ROGUE_RATE_HZ`, each
    with the counter after the last one the master sent."""
    codec = _vehicle_codec()
    message = codec.message("TORQUE_CMD")
    counter_name = codec.counter_signal("TORQUE_CMD")
    assert counter_name is not None
    modulo = 1 << message.get_signal_by_name(counter_name).length
    signals = dict(codec.defaults("TORQUE_CMD"))
    signals.update(TORQUE_L=torque_nm, TORQUE_R=torque_nm, MODE="BALANCE")
    counter = 0
    with open_bus(vehicle, VEHICLE) as bus:
        started, start = time.time(), time.perf_counter()
        for index in range(ROGUE_FRAMES):
            while (msg := bus.recv(timeout=0)) is not None:
                if msg.arbitration_id == message.frame_id and not msg.is_error_frame:
                    decoded = codec.decode(msg)
                    if decoded is not None:
                        counter = int(decoded[1][counter_name])
            counter = (counter + 1) % modulo
            signals[counter_name] = counter
            bus.send(codec.encode("TORQUE_CMD", signals))
            _pace(start, index + 1, ROGUE_RATE_HZ)
        return Attack(started, time.time(), ROGUE_FRAMES)


def replay(vehicle: str, log: Path, seconds: float = REPLAY_S) -> Attack:
    """`seconds` of the master's frames from an old candump log, at their own pace."""
    db = can_db.load_vehicle()
    master_ids = {m.frame_id for m in db.messages if "MASTER" in m.senders}
    frames = [m for m in can.CanutilsLogReader(log) if m.arbitration_id in master_ids]
    if not frames:
        raise ValueError(f"{log} has no frame of the master to replay")
    middle = frames[len(frames) // 2].timestamp
    window = [m for m in frames if middle <= m.timestamp < middle + seconds]
    sent = 0
    with open_bus(vehicle, VEHICLE) as bus:
        started, start = time.time(), time.perf_counter()
        for msg in window:
            delay = start + (msg.timestamp - middle) - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                                 is_extended_id=False))  # fmt: skip
            sent += 1
        return Attack(started, time.time(), sent)


def heartbeat(vehicle: str, node: str, seconds: float = DUPLICATE_S) -> Attack:
    """`node`'s heartbeat, OPERATIONAL, every 100 ms for `seconds`: a second node with its
    id, or a spoofer that keeps a dead node looking alive."""
    codec = _vehicle_codec()
    name = can_db.heartbeat_name(node)
    frame = codec.encode(name, {"NMT_STATE": "OPERATIONAL"})
    count = round(seconds / HEARTBEAT_PERIOD_S)
    with open_bus(vehicle, VEHICLE) as bus:
        started, start = time.time(), time.perf_counter()
        for index in range(count):
            bus.send(frame)
            _pace(start, index + 1, 1.0 / HEARTBEAT_PERIOD_S)
        return Attack(started, time.time(), count)


def fuzz(vehicle: str, count: int = FUZZ_FRAMES, seed: int = 7) -> Attack:
    """`count` frames of random 11-bit ids, lengths and bytes, as fast as the bus takes
    them (at most `FUZZ_MAX_S`)."""
    rng = random.Random(seed)
    sent = 0
    with open_bus(vehicle, VEHICLE) as bus:
        started = time.time()
        end = time.monotonic() + FUZZ_MAX_S
        while sent < count and time.monotonic() < end:
            length = rng.randrange(9)
            bus.send(can.Message(arbitration_id=rng.randrange(0x800),
                                 data=rng.randbytes(length), is_extended_id=False))  # fmt: skip
            sent += 1
            if sent % 200 == 0:
                time.sleep(0.001)  # a burst at a time: the receivers' buffers keep up
        return Attack(started, time.time(), sent)
