"""Detection and reaction times of the wheels' command watchdog, measured on the bus.

Runs `escooter run --mode realtime --scenario ride` (five processes on the loopback
fallback, private ports), stops the master with SIGSTOP for `--stall` seconds once it
balances, and reads the recorder's vehicle.log and io.log (candump -L time stamps):

- the master's silence on the bus: the last TORQUE_CMD before the wheels' emergency to
  the first after it;
- detection: EMCY TORQUE_CMD_TIMEOUT of a wheel − the last TORQUE_CMD before it (the
  watchdog is `COMMAND_TIMEOUT_PERIODS` control periods, 15 ms at 200 Hz), with the node
  its FAULT_NODE names;
- zero torque: the first MOTOR_DRIVE of that wheel at zero − the last TORQUE_CMD, and how
  many drives of that wheel were not zero between the emergency and the first command back
  (none: a wheel holds no torque nobody commands);
- clear: the wheel's next emergency (NO_ERROR) − the first TORQUE_CMD after the stall;
- the emergency frames of the whole run (a normal ride, `--stall 0`, has none), the fault
  lists the HMI showed, how the run ended (exit code, fall, max tilt), the host's stalls
  past the watchdog (a CPU the hypervisor took away), and, for a ride that ends in order,
  the last WHEEL_STATUS DRIVE_MODE of each wheel and the last MASTER_STATUS STATE.

A fall is an outcome, not an error of the script: without a standby master a stall leaves
the scooter at zero torque until the master is back, and that may drop the rider. The
script exits 1 when a run could not be measured, or when a normal ride (`--stall 0`) had
an emergency frame or fell.

    .venv/bin/python scripts/fault_times.py [--stall 0.15] [--runs 3] [--duration 4]
                                            [--keep DIR]
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can_db
from can_db.codec import Codec
from escooter.campaign.ride import Ride, RideError
from escooter.exit_codes import EXIT_FELL, EXIT_OK, EXIT_SAFETY_STOP
from escooter.recorder import read_log
from firmware.boards.wheel import COMMAND_TIMEOUT_S

WHEELS = ("L", "R")
Frames = Sequence[tuple[float, str, dict[str, float]]]


@dataclass
class Outcome:
    code: int
    last_line: str
    metrics: dict[str, Any]


def one_run(log_dir: Path, duration_s: float, stall_s: float) -> Outcome:
    ride = Ride(log_dir, duration_s)
    try:
        ride.start()
        if stall_s > 0:
            ride.wait_balancing()
            time.sleep(0.5)
            ride.signal("master", signal.SIGSTOP)
            time.sleep(stall_s)
            ride.signal("master", signal.SIGCONT)
        code, last_line = ride.finish()
    except RideError as error:
        raise SystemExit(str(error)) from error
    finally:
        ride.stop()
    return Outcome(code, last_line, ride.metrics())


def _choices(codec: Codec, message: str, signal_name: str) -> dict[int, str]:
    choices = codec.message(message).get_signal_by_name(signal_name).choices or {}
    return {int(raw): str(name) for raw, name in choices.items()}


def _hmi_faults(log_dir: Path) -> list[str]:
    """The HMI's fault lists, each once, in the order they first showed."""
    try:
        lines = (log_dir / "hmi.out").read_text().splitlines()
    except OSError:
        return []
    shown: list[str] = []
    for line in lines:
        if " faults=" in line:
            faults = line.split(" faults=")[1].split()[0]
            if faults not in shown:
                shown.append(faults)
    return shown


def report(log_dir: Path, outcome: Outcome) -> tuple[bool, int]:
    """Print what the run's logs say; whether a wheel's watchdog fired, and how many
    emergency frames the run had."""
    vcodec = Codec(can_db.load_vehicle())
    vehicle: Frames = read_log(log_dir / "vehicle.log", vcodec)
    io: Frames = read_log(log_dir / "io.log", Codec(can_db.load_io()))
    codes = _choices(vcodec, "EMCY_WHEEL_L", "ERROR_CODE")
    nodes = {int(v): k for k, v in can_db.NODE_IDS.items()}
    emcy = [
        (t, n, codes.get(int(s["ERROR_CODE"]), str(s["ERROR_CODE"])), int(s["FAULT_NODE"]))
        for t, n, s in vehicle
        if n.startswith("EMCY_")
    ]
    print(f"  emergency frames: {len(emcy)} " + " ".join(f"{n}:{c}" for _, n, c, _ in emcy))
    m = outcome.metrics
    stalls = [s for s in m.get("host_stalls") or [] if s[2] >= 1e3 * COMMAND_TIMEOUT_S]
    print(
        f"  outcome: exit {outcome.code}, fell {m.get('fell')}, max tilt "
        f"{m.get('max_tilt_deg', float('nan')):.2f} deg; host stalls >= "
        f"{1e3 * COMMAND_TIMEOUT_S:.0f} ms: {stalls or 'none'}"
    )
    print(f"  HMI faults shown: {' | '.join(_hmi_faults(log_dir)) or 'no HMI line'}")
    commands = [t for t, n, _ in vehicle if n == "TORQUE_CMD"]
    fired_any = False
    for side in WHEELS:
        fired = [
            (t, about)
            for t, n, c, about in emcy
            if n == f"EMCY_WHEEL_{side}" and c == "TORQUE_CMD_TIMEOUT"
        ]
        if not fired:
            continue
        fired_any = True
        fired_at, about = fired[0]
        last = max(t for t in commands if t < fired_at)
        resumed = min((t for t in commands if t > fired_at), default=None)
        drives = [(t, s["DRIVE_TORQUE"]) for t, n, s in io if n == f"MOTOR_DRIVE_{side}"]
        zero = next((t for t, d in drives if t > last and d == 0.0), None)
        held = sum(
            1 for t, d in drives if fired_at <= t and (resumed is None or t < resumed) and d != 0.0
        )
        cleared = next(
            (t for t, n, _, _ in emcy if n == f"EMCY_WHEEL_{side}" and t > fired_at), None
        )
        silence = f"{1e3 * (resumed - last):.1f} ms" if resumed is not None else "to the end"
        zero_text = f"{1e3 * (zero - last):.1f} ms" if zero is not None else "never"
        cleared_text = (
            f"{1e3 * (cleared - resumed):.1f} ms"
            if cleared is not None and resumed is not None
            else "never"
        )
        print(
            f"  WHEEL_{side}: master silent {silence} on the bus; detection "
            f"{1e3 * (fired_at - last):.1f} ms (FAULT_NODE {nodes.get(about, about)}), "
            f"zero torque {zero_text} after the last command, {held} non-zero drives until "
            f"the first command back, cleared {cleared_text} after it"
        )
    if outcome.code in (EXIT_OK, EXIT_SAFETY_STOP):
        modes = _choices(vcodec, "WHEEL_STATUS_L", "DRIVE_MODE")
        states = _choices(vcodec, "MASTER_STATUS", "STATE")
        last_modes = {
            side: [
                modes.get(int(s["DRIVE_MODE"]), str(s["DRIVE_MODE"]))
                for _, n, s in vehicle
                if n == f"WHEEL_STATUS_{side}"
            ][-2:]
            for side in WHEELS
        }
        last_states = [
            states.get(int(s["STATE"]), str(s["STATE"]))
            for _, n, s in vehicle
            if n == "MASTER_STATUS"
        ][-2:]
        print(
            "  at the end: "
            + ", ".join(f"WHEEL_STATUS_{k} DRIVE_MODE {'/'.join(v)}" for k, v in last_modes.items())
            + f", MASTER_STATUS STATE {'/'.join(last_states)}"
        )
    return fired_any, len(emcy)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stall", type=float, default=0.15, help="master stall [s]; 0: none")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--duration", type=float, default=4.0, help="ride length [s]")
    parser.add_argument("--keep", type=Path, help="keep each run's logs in DIR/run-N")
    args = parser.parse_args()
    failed = False
    for index in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="fault_times.") as tmp:
            log_dir = Path(tmp) if args.keep is None else args.keep / f"run-{index + 1}"
            outcome = one_run(log_dir, args.duration, args.stall)
            print(f"run {index + 1}: ride {args.duration:g} s, master stalled {args.stall:g} s")
            expected = (EXIT_OK, EXIT_SAFETY_STOP, EXIT_FELL) if args.stall > 0 else (EXIT_OK,)
            if outcome.code not in expected:
                print(f"  escooter run ended {outcome.code}: {outcome.last_line}")
                failed = True
            try:
                fired, emergencies = report(log_dir, outcome)
            except (OSError, ValueError) as error:
                print(f"  the run's logs could not be read: {error}")
                failed = True
                continue
            if args.stall > 0 and not fired:
                print("  no TORQUE_CMD_TIMEOUT: the stall was not seen as one")
            if args.stall <= 0 and emergencies:
                failed = True  # a normal ride has none
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
