"""What a probe's logs say: detection, reaction, attacker frames applied.

- detection: the first safety reaction on the vehicle bus after the injection: an EMCY
  other than NO_ERROR, MASTER_STATUS in FAULT, or a wheel's status with a fault bit set;
- reaction: the first moment after it at which every wheel still driving (a MOTOR_DRIVE on
  the io bus after the injection) was last driven at zero torque, and stays there for
  `ZERO_HOLD_S`;
- takeover: with a hot-standby master, the first TORQUE_CMD after the silence the primary's
  death left (longer than `TAKEOVER_GAP_S`): the standby's first command;
- applied: MOTOR_DRIVE frames during the attack (plus one control period) at the rogue's
  torque, which the master never commands in a ride.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can_db
from can_db.codec import Codec
from escooter.recorder import read_log

WHEELS = ("L", "R")
ZERO_HOLD_S = 0.05
APPLIED_TOLERANCE_NM = 0.5
NMT_STOPPED = 4  # HEARTBEAT_x.NMT_STATE of a node stopping (CiA 301)
TAKEOVER_GAP_S = 0.01  # two control periods without a TORQUE_CMD: the primary is gone
AFTER_ATTACK_S = 0.01  # a command applied at the attack's last frame is driven this later


@dataclass(frozen=True)
class Detection:
    at: float  # wall clock [s]
    what: str  # e.g. "EMCY_WHEEL_L:TORQUE_CMD_TIMEOUT", "MASTER_STATUS:FAULT"


@dataclass(frozen=True)
class Logs:
    vehicle: list[tuple[float, str, dict[str, float]]]
    io: list[tuple[float, str, dict[str, float]]]

    @classmethod
    def read(cls, log_dir: Path) -> Logs:
        return cls(
            read_log(log_dir / "vehicle.log", Codec(can_db.load_vehicle())),
            read_log(log_dir / "io.log", Codec(can_db.load_io())),
        )


def _choices(message: str, signal: str) -> dict[int, str]:
    sig = can_db.load_vehicle().get_message_by_name(message).get_signal_by_name(signal)
    return {int(k): str(v) for k, v in (sig.choices or {}).items()}


def detection(logs: Logs, after: float) -> Detection | None:
    codes = _choices("EMCY_MASTER", "ERROR_CODE")
    states = _choices("MASTER_STATUS", "STATE")
    for t, name, signals in logs.vehicle:
        if t < after:
            continue
        if name.startswith("EMCY_") and int(signals["ERROR_CODE"]) != 0:
            code = int(signals["ERROR_CODE"])
            return Detection(t, f"{name}:{codes.get(code, hex(code))}")
        if name == "MASTER_STATUS" and states.get(int(signals["STATE"])) == "FAULT":
            return Detection(t, "MASTER_STATUS:FAULT")
        if name.startswith("WHEEL_STATUS_"):
            bits = [k for k, v in signals.items() if k.startswith("FAULT_") and v]
            if bits:
                return Detection(t, f"{name}:{bits[0]}")
    return None


def stopped(logs: Logs, after: float) -> float:
    """When the ride's orderly stop began: the first STOPPED heartbeat after `after` (the
    launcher stops the master first), or the end of the log."""
    for t, name, s in logs.vehicle:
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
    recorder cannot tell the two masters' frames apart, but the primary, killed at `after`,
    leaves a gap that only the standby ends."""
    last: float | None = None
    for t, name, _ in logs.vehicle:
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
    flags = [s["FAULT_MASTER_LOST"] for t, name, s in logs.vehicle
             if name.startswith("WHEEL_STATUS_") and t > after]  # fmt: skip
    return bool(flags) and all(flags) if flags else None
