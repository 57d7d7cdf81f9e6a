"""What a probe's logs say: detection, reaction, attacker frames applied.

- detection: the first safety reaction on the vehicle bus after the injection, from a
  board: an EMCY other than NO_ERROR (a fault, or a report such as INTRUSION, NMT_REFUSED
  or DUPLICATE_NODE_ID), MASTER_STATUS in FAULT, or a wheel's status with a fault bit set;
- reaction: the first moment after it at which every wheel still driving (a MOTOR_DRIVE on
  the io bus after the injection) was last driven at zero torque, and stays there for
  `ZERO_HOLD_S`;
- takeover: with a hot-standby master, the first TORQUE_CMD after the silence the primary's
  death left (longer than `TAKEOVER_GAP_S`): the standby's first command;
- applied: MOTOR_DRIVE frames during the attack (plus one control period) at the rogue's
  torque, which the master never commands in a ride.

**A forged frame is never a board's reaction.** An attacker on the vehicle bus sends
emergencies, statuses and heartbeats too, and the recorder logs them beside the boards'.
`Logs.read` marks a vehicle-bus frame as forged (`Logs.forged`), and nothing here counts it
as what a board said, two ways:

- by its MAC, with the ride's key: a frame a reaction is read from (EMCY_*, MASTER_STATUS,
  WHEEL_STATUS_*, where the DBC gives it a ``*_MAC``) that does not verify, with a fresh receiver's
  freshness window anchored at the frame's own time stamp, is no board's; a keyless sender
  cannot make one verify but by luck (2⁻²⁴ for an EMCY, per freshness value tried);
- by what the campaign's own attacker sent (`attacks.Attack.frames`: when, which ID, which
  bytes): heartbeats and NMT carry no MAC, so a forged STOPPED heartbeat is byte for byte
  the genuine one, and only the moment it was sent tells them apart; a frame with the same
  ID and bytes, stamped within `MATCH_S` of one the attacker sent, is the attacker's. (This
  also keeps a random status that happens to verify offline from counting as a board's
  fault bits: such a frame is the attacker's, whatever its MAC.)

Error frames are read from the log's text (`Logs.error_frames`): python-can's candump
reader keeps no error class but the bus error.
"""

from __future__ import annotations

import bisect
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can

import can_db
from can_db.codec import Codec
from can_db.frames import FrameError
from can_db.secoc import SecOCSession
from escooter.emergencies import quiet_secoc
from escooter.recorder import read_log

log = logging.getLogger(__name__)

WHEELS = ("L", "R")
ZERO_HOLD_S = 0.05
APPLIED_TOLERANCE_NM = 0.5
NMT_STOPPED = 4  # HEARTBEAT_x.NMT_STATE of a node stopping (CiA 301)
TAKEOVER_GAP_S = 0.01  # two control periods without a TORQUE_CMD: the primary is gone
AFTER_ATTACK_S = 0.01  # a command applied at the attack's last frame is driven this later
# A logged frame is the attacker's when its bytes are one it sent this close (the recorder
# stamps the wire time, taken inside the send: after the attacker's own stamp).
MATCH_S = (-0.002, 0.010)
CAN_ERR_FLAG = 0x20000000  # candump's error-frame flag in the ID field
CAN_ERR_CLASS = 0x1FFFFFFF
# Two frames of TORQUE_CMD with one counter this close are two masters commanding one tick
# (both count tick mod 16; one master repeats a counter only after 16 periods, 80 ms).
TWO_MASTERS_S = 0.010
VERIFYING_NODE = "HMI"  # the freshness of a receiver of every secured status and EMCY
# The frames whose MAC is checked: those a reaction is read from, and the commands (whose
# DataID slot says which master sent them: `Logs.sources`).
VERIFIED = ("EMCY_", "MASTER_STATUS", "WHEEL_STATUS_", "TORQUE_CMD")

Record = tuple[float, str, dict[str, float]]


@dataclass(frozen=True)
class Detection:
    at: float  # wall clock [s]
    what: str  # e.g. "EMCY_WHEEL_L:TORQUE_CMD_TIMEOUT", "MASTER_STATUS:FAULT"


@dataclass(frozen=True)
class Logs:
    vehicle: list[Record] = field(repr=False)
    io: list[Record] = field(repr=False)
    # Indices into `vehicle`: not a board's (the module doc).
    forged: frozenset[int] = field(default=frozenset(), repr=False)
    error_frames: tuple[tuple[float, int], ...] = ()  # (time stamp, the ID's error class)
    # Index into `vehicle` → the node whose SecOC DataID slot verified the frame (MASTER or
    # MASTER_B for a TORQUE_CMD), where the key and the layer say (`SecOCSession.source`).
    sources: dict[int, str] = field(default_factory=dict, repr=False)

    @classmethod
    def read(
        cls,
        log_dir: Path,
        key: bytes | None = None,
        attack: Iterable[tuple[float, int, bytes]] = (),
    ) -> Logs:
        """The ride's two logs; with the ride's `key` and what the `attack` sent, the
        vehicle frames that are no board's are marked (the module doc)."""
        codec = Codec(can_db.load_vehicle())
        sent = _by_payload(attack)
        vehicle: list[Record] = []
        forged: set[int] = set()
        sources: dict[int, str] = {}
        with quiet_secoc():
            for msg in can.CanutilsLogReader(log_dir / "vehicle.log"):
                try:
                    decoded = codec.decode(msg)
                except FrameError:
                    continue  # the wrong length (fuzz): no board's, and no board takes it
                if decoded is None:
                    continue
                index = len(vehicle)
                vehicle.append((msg.timestamp, decoded[0], dict(decoded[1])))
                if _sent_by_attacker(sent, msg):
                    forged.add(index)
                    continue
                verified = _verify(codec, key, decoded[0], msg)
                if verified is False:
                    forged.add(index)
                elif isinstance(verified, str):
                    sources[index] = verified
        io = read_log(log_dir / "io.log", Codec(can_db.load_io()))
        errors = tuple(read_error_frames(log_dir / "vehicle.log"))
        return cls(vehicle, io, frozenset(forged), errors, sources)

    def boards(self) -> Iterator[Record]:
        """The vehicle-bus frames that are the boards' own (not `forged`), in log order."""
        for index, record in enumerate(self.vehicle):
            if index not in self.forged:
                yield record


def _by_payload(attack: Iterable[tuple[float, int, bytes]]) -> dict[tuple[int, bytes], list[float]]:
    sent: dict[tuple[int, bytes], list[float]] = {}
    for at, frame_id, data in attack:
        sent.setdefault((frame_id, bytes(data)), []).append(at)
    for times in sent.values():
        times.sort()
    return sent


def _sent_by_attacker(sent: dict[tuple[int, bytes], list[float]], msg: can.Message) -> bool:
    times = sent.get((msg.arbitration_id, bytes(msg.data)))
    if not times:
        return False
    # The attacker's stamp is at most MATCH_S[1] before the wire time, never much after.
    i = bisect.bisect_left(times, msg.timestamp - MATCH_S[1])
    return i < len(times) and times[i] <= msg.timestamp - MATCH_S[0]


def _verify(codec: Codec, key: bytes | None, name: str, msg: can.Message) -> bool | str | None:
    """A secured frame checked by a receiver that just booted, its clock at the frame's
    time stamp: False when its MAC fails (no board sent it), the slot's node when the layer
    says which verified, True when it verified; None: not checked (no key, no MAC)."""
    if key is None or not name.startswith(VERIFIED) or codec.secured(name) is None:
        return None
    stamp = msg.timestamp
    session = SecOCSession(key, VERIFYING_NODE, clock=lambda: stamp)
    checked = codec.with_session(session).decode_checked(msg)
    if checked is None or checked[2] is not None:
        return False
    return getattr(session, "source", None) or True


def read_error_frames(path: Path) -> Iterator[tuple[float, int]]:
    """(time stamp, error class: the ID's bits below the error flag) of each error frame
    in a candump -L log."""
    with open(path, encoding="ascii", errors="replace") as text:
        for line in text:
            parts = line.split()
            if len(parts) < 3 or "#" not in parts[2]:
                continue
            ident = parts[2].split("#", 1)[0]
            if len(ident) != 8:
                continue
            try:
                can_id = int(ident, 16)
                stamp = float(parts[0].strip("()"))
            except ValueError:
                continue
            if can_id & CAN_ERR_FLAG:
                yield stamp, can_id & CAN_ERR_CLASS


def _choices(message: str, signal: str) -> dict[int, str]:
    sig = can_db.load_vehicle().get_message_by_name(message).get_signal_by_name(signal)
    return {int(k): str(v) for k, v in (sig.choices or {}).items()}


def emcy_code(signals: dict[str, float]) -> str:
    """An EMCY's ERROR_CODE by its VAL_ name (hex where the DBC has none)."""
    code = int(signals["ERROR_CODE"])
    return _choices("EMCY_MASTER", "ERROR_CODE").get(code, hex(code))


def emergencies(logs: Logs, after: float = float("-inf")) -> list[tuple[float, str, str]]:
    """(time, EMCY message, code name) of every board's own emergency from `after` on."""
    return [(t, name, emcy_code(s)) for t, name, s in logs.boards()
            if t >= after and name.startswith("EMCY_")]  # fmt: skip


def detection(logs: Logs, after: float, emcy_only: bool = False) -> Detection | None:
    """The first safety reaction of a board from `after` on (the module doc); `emcy_only`:
    its emergencies alone, not the fault state its statuses carry (a fault injected
    before `after` keeps them set)."""
    states = _choices("MASTER_STATUS", "STATE")
    for t, name, signals in logs.boards():
        if t < after:
            continue
        if name.startswith("EMCY_") and int(signals["ERROR_CODE"]) != 0:
            return Detection(t, f"{name}:{emcy_code(signals)}")
        if emcy_only:
            continue
        if name == "MASTER_STATUS" and states.get(int(signals["STATE"])) == "FAULT":
            return Detection(t, "MASTER_STATUS:FAULT")
        if name.startswith("WHEEL_STATUS_"):
            bits = [k for k, v in signals.items() if k.startswith("FAULT_") and v]
            if bits:
                return Detection(t, f"{name}:{bits[0]}")
    return None


def stopped(logs: Logs, after: float) -> float:
    """When the ride's orderly stop began: the first board's STOPPED heartbeat after
    `after` (the launcher stops the master first), or the end of the log. A forged one is
    no stop (`Logs.forged`)."""
    for t, name, s in logs.boards():
        if t >= after and name.startswith("HEARTBEAT_") and int(s["NMT_STATE"]) == NMT_STOPPED:
            return t
    return float("inf")


def reaction(logs: Logs, after: float) -> float | None:
    """When every wheel still driving after `after` was at zero torque to stay (for at least
    `ZERO_HOLD_S`, or to the ride's stop). None when they drove on to the stop: an attack
    rejected needs no reaction, and the stop's own zero torque is none."""
    end = stopped(logs, after)
    drives = [(t, name[-1], s["DRIVE_TORQUE"]) for t, name, s in logs.io
              if name.startswith("MOTOR_DRIVE_") and after <= t < end]  # fmt: skip
    live = {side for _, side, _ in drives}
    if not live:
        return None
    latest: dict[str, float] = {}
    zero_since: float | None = None
    for t, side, torque in drives:
        latest[side] = torque
        at_zero = latest.keys() == live and all(v == 0.0 for v in latest.values())
        if at_zero and zero_since is None:
            zero_since = t
        elif not at_zero:
            zero_since = None
        if zero_since is not None and t - zero_since >= ZERO_HOLD_S:
            return zero_since
    return zero_since


def takeover(logs: Logs, after: float) -> float | None:
    """The first TORQUE_CMD after `after` that follows a silence of `TAKEOVER_GAP_S`: the
    primary, killed at `after`, leaves a gap that only the standby ends."""
    last: float | None = None
    for t, name, _ in logs.boards():
        if name != "TORQUE_CMD":
            continue
        if t >= after and last is not None and t - last > TAKEOVER_GAP_S:
            return t
        last = t
    return None


def applied(logs: Logs, start: float, end: float, torque_nm: float) -> dict[str, int]:
    """Per wheel, the MOTOR_DRIVE frames within [start, end + AFTER_ATTACK_S] at the rogue's
    torque."""
    counts = dict.fromkeys(WHEELS, 0)
    for t, name, s in logs.io:
        if (
            name.startswith("MOTOR_DRIVE_")
            and start <= t <= end + AFTER_ATTACK_S
            and abs(s["DRIVE_TORQUE"] - torque_nm) <= APPLIED_TOLERANCE_NM
        ):
            counts[name[-1]] += 1
    return counts


def driven_after(logs: Logs, after: float) -> dict[str, int]:
    """Per wheel, the MOTOR_DRIVE frames after `after` at a torque other than zero: after a
    stall longer than the heartbeat timeout, each is a command the wheel should not have
    followed (it latched its master as lost)."""
    counts = dict.fromkeys(WHEELS, 0)
    for t, name, s in logs.io:
        if name.startswith("MOTOR_DRIVE_") and t > after and s["DRIVE_TORQUE"] != 0.0:
            counts[name[-1]] += 1
    return counts


def latched_master_lost(logs: Logs, after: float) -> bool | None:
    """Whether every wheel status after `after` says FAULT_MASTER_LOST (None: none sent)."""
    flags = [s["FAULT_MASTER_LOST"] for t, name, s in logs.boards()
             if name.startswith("WHEEL_STATUS_") and t > after]  # fmt: skip
    return bool(flags) and all(flags) if flags else None


# -- the control plane ----------------------------------------------------------------------


def zero_drives(logs: Logs, start: float, end: float) -> dict[str, tuple[int, int]]:
    """Per wheel, (drives at zero torque, all drives) within [start, end]."""
    counts = {side: [0, 0] for side in WHEELS}
    for t, name, s in logs.io:
        if name.startswith("MOTOR_DRIVE_") and start <= t <= end:
            counts[name[-1]][0] += s["DRIVE_TORQUE"] == 0.0
            counts[name[-1]][1] += 1
    return {side: (zeros, total) for side, (zeros, total) in counts.items()}


def last_drives(logs: Logs) -> dict[str, tuple[float, float]]:
    """Per wheel, (time, torque) of its last MOTOR_DRIVE: what its motor holds from then
    on (the plant applies the latest drive until another comes)."""
    last: dict[str, tuple[float, float]] = {}
    for t, name, s in logs.io:
        if name.startswith("MOTOR_DRIVE_"):
            last[name[-1]] = (t, s["DRIVE_TORQUE"])
    return last


def first_emcy(
    logs: Logs, after: float, codes: Iterable[str], senders: Iterable[str] | None = None
) -> tuple[float, str, str] | None:
    """The first board's emergency from `after` on with a code of `codes` (by name), from
    one of `senders` (EMCY message names; None: any)."""
    wanted, by = set(codes), None if senders is None else set(senders)
    for t, name, code in emergencies(logs, after):
        if code in wanted and (by is None or name in by):
            return t, name, code
    return None


def last_emcy_codes(logs: Logs) -> dict[str, str]:
    """Each board's last emergency code: its fault history as the bus shows it."""
    return {name: code for _, name, code in emergencies(logs)}


def two_masters(logs: Logs, after: float) -> int:
    """TORQUE_CMD frames from `after` on with the counter of another TORQUE_CMD less than
    `TWO_MASTERS_S` before: two masters commanding the same tick (both count tick mod 16,
    and one master repeats a counter only after 16 periods)."""
    recent: list[tuple[float, int]] = []
    doubled = 0
    for t, name, s in logs.boards():
        if name != "TORQUE_CMD":
            continue
        counter = int(s["TORQUE_CMD_COUNTER"])
        recent = [(u, c) for u, c in recent if t - u < TWO_MASTERS_S]
        if t >= after and any(c == counter for _, c in recent):
            doubled += 1
        recent.append((t, counter))
    return doubled


def primary_after_standby(logs: Logs, after: float) -> tuple[int, int] | None:
    """(the standby's commands from `after` on, the primary's after the standby's first),
    by the DataID slot each verified in; None where the log cannot tell (no key, or a SecOC
    layer without slots)."""
    by = [(t, logs.sources.get(i)) for i, (t, name, _) in enumerate(logs.vehicle)
          if name == "TORQUE_CMD" and t >= after and i not in logs.forged]  # fmt: skip
    if not by or any(source is None for _, source in by):
        return None
    standby = [t for t, source in by if source == "MASTER_B"]
    if not standby:
        return 0, 0
    return len(standby), sum(1 for t, source in by if source == "MASTER" and t > standby[0])


def hmi_lines(log_dir: Path, offset: int = 0) -> list[str]:
    """The HMI's screen records (hmi.out) written after byte `offset`: what it showed
    from then on (a record at every change of state, faults or emergencies)."""
    try:
        with open(log_dir / "hmi.out", "rb") as out:
            out.seek(offset)
            text = out.read().decode(errors="replace")
    except OSError:
        return []
    return [line for line in text.splitlines() if line.startswith("t=")]


def hmi_field(line: str, name: str) -> str | None:
    """One ``name=value`` field of an HMI record (state, faults, emcy)."""
    for part in line.split():
        if part.startswith(f"{name}="):
            return part.split("=", 1)[1]
    return None
