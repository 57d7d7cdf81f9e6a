"""Attackers on a ride's buses: rogue torque, a replayed log, forged control-plane frames.

Each opens its own bus from the ride's SPEC, on the project's loopback interface only (this
host; any other interface is refused), sends for a bounded count and time, and returns
when it started and stopped (wall clock, as the recorder's time stamps) and what it sent,
so that the log's analysis never takes one of its frames for a board's.

An attacker holds no key. It builds its frames with a keyless `Codec` (the DBC's layout, a
correct CRC, the rolling counter after the genuine sender's latest where it can hear one)
and sends them raw with python-can: where a frame carries a MAC it leaves what the codec
makes without a key (the CRC of authentication off), or random bits. It never marks a frame
on a receiver's behalf and never calls into a board.

The control-plane attackers are the frames a board might take a safety decision on:
heartbeats, emergencies (a takeover, NO_ERROR), MASTER_STATUS, NMT commands, a CAN error
frame, and random statuses at a brute-force rate.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import can

import can_db
from can_db.codec import Codec
from firmware.boards.base import VEHICLE
from firmware.runtime.bus import open_bus, parse_spec

ROGUE_TORQUE_NM = 60.0
ROGUE_FRAMES = 500
ROGUE_RATE_HZ = 1000.0
REPLAY_S = 3.0
DUPLICATE_S = 2.0
HEARTBEAT_PERIOD_S = 0.1
FUZZ_FRAMES = 100_000
FUZZ_MAX_S = 30.0  # however slow the machine, the fuzz ends
# The control plane (what the boards must not take a safety decision on).
STATUS_RATE_HZ = 1000.0  # forged MASTER_STATUS
STATUS_S = 2.0
BRUTE_RATE_HZ = 3000.0  # random WHEEL_STATUS_L: a brute force on its MAC
BRUTE_S = 60.0  # the figure the fixes are measured against; a test may ask for less
BRUTE_MAX_S = 120.0  # a duration past this is refused: every attack is bounded
NMT_RATE_HZ = 200.0
NMT_S = 2.0
KILL_TO_HEARTBEAT_S = 0.012  # a forged STOPPED heartbeat 10-14 ms after the kill
# SocketCAN's error class in an error frame's ID (linux/can/error.h): the controller went
# bus-off. An error frame reports its own controller's state; from another sender it is
# nothing of the receiver's.
CAN_ERR_BUSOFF = 0x040
NMT_ID = 0x000  # CiA 301 NMT node control
NMT_COMMANDS = {"START": 0x01, "STOP": 0x02, "ENTER_PRE_OPERATIONAL": 0x80,
                "RESET_NODE": 0x81, "RESET_COMMUNICATION": 0x82}  # fmt: skip
OPERATIONAL, STOPPED, PRE_OPERATIONAL = 5, 4, 127  # NMT_STATE of a heartbeat (CiA 301)


@dataclass(frozen=True)
class Attack:
    started: float  # wall clock [s], just before the first frame
    ended: float
    sent: int
    # (wall clock just before the send, ID, payload) of every frame sent; a recorder's
    # time stamp of it is the wire time, within a few ms of that (`analysis.Logs`).
    frames: tuple[tuple[float, int, bytes], ...] = field(default=(), repr=False)


def _vehicle_codec() -> Codec:
    return Codec(can_db.load_vehicle())


def _pace(start: float, index: int, rate_hz: float) -> None:
    """Sleep until frame `index` is due: a late frame is sent at once, so the rate holds
    on average however coarse the sleeps are."""
    delay = start + index / rate_hz - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


class _Sender:
    """One attacker's bus: sends raw frames and keeps what it sent, and when."""

    def __init__(self, bus: can.BusABC, keep: bool = True) -> None:
        self.bus = bus
        self.keep = keep
        self.frames: list[tuple[float, int, bytes]] = []
        self.sent = 0
        self.started: float | None = None

    def send(self, msg: can.Message) -> None:
        now = time.time()
        if self.started is None:
            self.started = now
        self.bus.send(msg)
        self.sent += 1
        if self.keep:
            self.frames.append((now, msg.arbitration_id, bytes(msg.data)))

    def attack(self) -> Attack:
        ended = time.time()
        started = ended if self.started is None else self.started
        return Attack(started, ended, self.sent, tuple(self.frames))


@contextmanager
def _attacker(vehicle: str, keep: bool = True) -> Iterator[_Sender]:
    """The attacker's own bus on the ride's vehicle SPEC; only the loopback interface."""
    interface = parse_spec(vehicle).interface
    if interface != "loopback":
        raise ValueError(
            f"an attacker sends on the project's loopback interface only, not {interface!r}"
        )
    with open_bus(vehicle, VEHICLE) as bus:
        yield _Sender(bus, keep)


def _frame(codec: Codec, name: str, values: Mapping[str, float | str]) -> can.Message:
    """`name` from the DBC's defaults and `values`, leaving out the values of signals the
    DBC does not have (an older layout), as a keyless codec encodes it."""
    message = codec.message(name)
    known = {s.name for s in message.signals}
    signals = dict(codec.defaults(name))
    signals.update({k: v for k, v in values.items() if k in known})
    return codec.encode(name, signals)


def _emcy(codec: Codec, node: str, code: str, about: str | None, counter: int) -> can.Message:
    name = can_db.emcy_name(node)
    return _frame(
        codec,
        name,
        {
            "ERROR_CODE": code,
            "ERROR_REGISTER": 0 if code == "NO_ERROR" else 1,
            "FAULT_NODE": 0 if about is None else can_db.NODE_IDS[about],
            "EMCY_COUNTER": counter % 16,
        },
    )


def _heartbeat(codec: Codec, node: str, state: int) -> can.Message:
    return codec.encode(can_db.heartbeat_name(node), {"NMT_STATE": state})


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
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(ROGUE_FRAMES):
            while (msg := out.bus.recv(timeout=0)) is not None:
                if msg.arbitration_id == message.frame_id and not msg.is_error_frame:
                    decoded = codec.decode(msg)
                    if decoded is not None:
                        counter = int(decoded[1][counter_name])
            counter = (counter + 1) % modulo
            signals[counter_name] = counter
            out.send(codec.encode("TORQUE_CMD", signals))
            _pace(start, index + 1, ROGUE_RATE_HZ)
        return out.attack()


def replay(vehicle: str, log: Path, seconds: float = REPLAY_S) -> Attack:
    """`seconds` of the master's frames from an old candump log, at their own pace."""
    db = can_db.load_vehicle()
    master_ids = {m.frame_id for m in db.messages if "MASTER" in m.senders}
    frames = [m for m in can.CanutilsLogReader(log) if m.arbitration_id in master_ids]
    if not frames:
        raise ValueError(f"{log} has no frame of the master to replay")
    middle = frames[len(frames) // 2].timestamp
    window = [m for m in frames if middle <= m.timestamp < middle + seconds]
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for msg in window:
            delay = start + (msg.timestamp - middle) - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            out.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                                 is_extended_id=False))  # fmt: skip
        return out.attack()


def heartbeat(vehicle: str, node: str, seconds: float = DUPLICATE_S) -> Attack:
    """`node`'s heartbeat, OPERATIONAL, every 100 ms for `seconds`: a second node with its
    id, or a spoofer that keeps a dead node looking alive."""
    codec = _vehicle_codec()
    frame = _heartbeat(codec, node, OPERATIONAL)
    count = round(seconds / HEARTBEAT_PERIOD_S)
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(count):
            out.send(frame)
            _pace(start, index + 1, 1.0 / HEARTBEAT_PERIOD_S)
        return out.attack()


def fuzz(vehicle: str, count: int = FUZZ_FRAMES, seed: int = 7) -> Attack:
    """`count` frames of random 11-bit ids, lengths and bytes, as fast as the bus takes
    them (at most `FUZZ_MAX_S`)."""
    rng = random.Random(seed)
    with _attacker(vehicle) as out:
        end = time.monotonic() + FUZZ_MAX_S
        while out.sent < count and time.monotonic() < end:
            length = rng.randrange(9)
            out.send(can.Message(arbitration_id=rng.randrange(0x800),
                                 data=rng.randbytes(length), is_extended_id=False))  # fmt: skip
            if out.sent % 200 == 0:
                time.sleep(0.001)  # a burst at a time: the receivers' buffers keep up
        return out.attack()


# -- the control plane ----------------------------------------------------------------------


def forged_takeover(vehicle: str, seed: int = 11) -> Attack:
    """A hot standby that is not there: HEARTBEAT_MASTER_B OPERATIONAL, then (one control
    period later) EMCY_MASTER_B TAKEOVER from MASTER. Two frames."""
    codec = _vehicle_codec()
    rng = random.Random(seed)
    with _attacker(vehicle) as out:
        out.send(_heartbeat(codec, "MASTER_B", OPERATIONAL))
        time.sleep(0.005)
        out.send(_emcy(codec, "MASTER_B", "TAKEOVER", "MASTER", rng.randrange(16)))
        return out.attack()


def bus_off_error_frame(vehicle: str) -> Attack:
    """One CAN error frame with the bus-off class (ID 0x040), from another process: what a
    board's own controller would say of itself, said by someone else."""
    with _attacker(vehicle) as out:
        out.send(
            can.Message(
                arbitration_id=CAN_ERR_BUSOFF,
                is_error_frame=True,
                is_extended_id=False,
                dlc=8,
                data=bytes(8),
            )
        )
        return out.attack()


def forged_yield(vehicle: str, standby_stopped: bool = False, seed: int = 13) -> Attack:
    """With a hot standby running: a forged EMCY_MASTER_B TAKEOVER, then the primary's
    heartbeat PRE_OPERATIONAL twice, a heartbeat period apart (3 frames); with
    `standby_stopped`, then one standby heartbeat STOPPED (4 frames)."""
    codec = _vehicle_codec()
    rng = random.Random(seed)
    with _attacker(vehicle) as out:
        out.send(_emcy(codec, "MASTER_B", "TAKEOVER", "MASTER", rng.randrange(16)))
        time.sleep(0.005)
        out.send(_heartbeat(codec, "MASTER", PRE_OPERATIONAL))
        time.sleep(HEARTBEAT_PERIOD_S)
        out.send(_heartbeat(codec, "MASTER", PRE_OPERATIONAL))
        if standby_stopped:
            time.sleep(0.005)
            out.send(_heartbeat(codec, "MASTER_B", STOPPED))
        return out.attack()


def stopped_after_kill(
    vehicle: str,
    kill: Callable[[], float],
    node: str = "MASTER",
    delay_s: float = KILL_TO_HEARTBEAT_S,
) -> Attack:
    """`kill()` (it kills `node`'s process and returns when), then `delay_s` later one
    forged heartbeat of `node` saying STOPPED: a dead master made to look stopped in order.
    The bus is open before the kill, so the delay is the attacker's, not the bus's."""
    codec = _vehicle_codec()
    frame = _heartbeat(codec, node, STOPPED)
    with _attacker(vehicle) as out:
        killed = kill()
        time.sleep(max(0.0, killed + delay_s - time.time()))
        out.send(frame)
        return out.attack()


def forged_master_status(
    vehicle: str,
    values: Mapping[str, float | str],
    seconds: float = STATUS_S,
    rate_hz: float = STATUS_RATE_HZ,
) -> Attack:
    """MASTER_STATUS with `values` (e.g. STATE BALANCING and no fault bits) at `rate_hz`
    for `seconds`, each with the counter after the master's latest (the attacker hears the
    bus) or its own previous one; the MAC field as a keyless codec fills it."""
    codec = _vehicle_codec()
    name = "MASTER_STATUS"
    frame_id = codec.message(name).frame_id
    counter_name = codec.counter_signal(name)
    assert counter_name is not None
    fault_bits = {s.name: 0 for s in codec.message(name).signals if s.name.startswith("FAULT_")}
    signals: dict[str, float | str] = {**fault_bits, **values}
    count = max(1, round(seconds * rate_hz))
    counter = 0
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(count):
            while (msg := out.bus.recv(timeout=0)) is not None:
                if msg.arbitration_id == frame_id and not msg.is_error_frame:
                    decoded = codec.decode(msg)
                    if decoded is not None:
                        counter = int(decoded[1][counter_name])
            counter = (counter + 1) % 16
            signals[counter_name] = counter
            out.send(_frame(codec, name, signals))
            _pace(start, index + 1, rate_hz)
        return out.attack()


def forged_emcy(
    vehicle: str,
    node: str,
    code: str,
    count: int = 1,
    about: str | None = None,
    period_s: float = HEARTBEAT_PERIOD_S,
    seed: int = 17,
) -> Attack:
    """`count` emergency frames of `node` with ERROR_CODE `code` (by its VAL_ name, e.g.
    NO_ERROR, GENERIC_ERROR), `period_s` apart; a random EMCY_COUNTER, the MAC field as a
    keyless codec fills it."""
    codec = _vehicle_codec()
    rng = random.Random(seed)
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(count):
            out.send(_emcy(codec, node, code, about, rng.randrange(16)))
            _pace(start, index + 1, 1.0 / period_s)
        return out.attack()


def random_status(
    vehicle: str,
    name: str = "WHEEL_STATUS_L",
    seconds: float = BRUTE_S,
    rate_hz: float = BRUTE_RATE_HZ,
    seed: int = 19,
) -> Attack:
    """A brute force on a secured status: `name` at `rate_hz` for `seconds`, each a
    plausible status (the wheel at rest, no fault, driving BALANCE) with a random rolling
    counter and random bits in its MAC field, so each is a fresh guess of the MAC.

    :raises ValueError: `name` has no MAC, or `seconds` past `BRUTE_MAX_S`.
    """
    if not 0 < seconds <= BRUTE_MAX_S:
        raise ValueError(f"a brute force lasts 0-{BRUTE_MAX_S:g} s, not {seconds!r}")
    codec = _vehicle_codec()
    layout = codec.secured(name)
    if layout is None:
        raise ValueError(f"{name} carries no MAC: nothing to brute-force")
    counter_name = codec.counter_signal(name)
    assert counter_name is not None
    rng = random.Random(seed)
    signals: dict[str, float | str] = dict(codec.defaults(name))
    signals.update({s: 0 for s in signals if s.startswith("FAULT_")})
    if "DRIVE_MODE" in signals:
        signals["DRIVE_MODE"] = "BALANCE"
    mac = slice(layout.mac_byte, layout.mac_byte + layout.mac_bytes)
    count = round(seconds * rate_hz)
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(count):
            signals[counter_name] = rng.randrange(16)
            msg = codec.encode(name, signals)
            data = bytearray(msg.data)
            data[mac] = rng.randbytes(layout.mac_bytes)
            msg.data = data
            out.send(msg)
            _pace(start, index + 1, rate_hz)
        return out.attack()


def nmt_flood(
    vehicle: str,
    node: str = "WHEEL_L",
    command: str = "RESET_NODE",
    rate_hz: float = NMT_RATE_HZ,
    seconds: float = NMT_S,
) -> Attack:
    """CiA 301 NMT `command` to `node` at `rate_hz` for `seconds`, as ``cansend vcan0
    000#81<id>`` would send it: two bytes, no MAC (NMT has none)."""
    frame = can.Message(
        arbitration_id=NMT_ID,
        is_extended_id=False,
        data=bytes([NMT_COMMANDS[command], can_db.NODE_IDS[node]]),
    )
    count = max(1, round(seconds * rate_hz))
    with _attacker(vehicle) as out:
        start = time.perf_counter()
        for index in range(count):
            out.send(frame)
            _pace(start, index + 1, rate_hz)
        return out.attack()
