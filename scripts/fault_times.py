"""Detection and reaction times of the wheels' command watchdog, measured on the bus.

Runs `escooter run --mode realtime --scenario ride` (five processes on the loopback
fallback, private ports), stops the master with SIGSTOP for `--stall` seconds once it
balances, and reads the recorder's vehicle.log and io.log (candump -L time stamps):

- detection: EMCY TORQUE_CMD_TIMEOUT of a wheel − the last TORQUE_CMD before it;
- reaction: the first MOTOR_DRIVE of that wheel at zero torque − the last TORQUE_CMD;
- clear: the wheel's EMCY NO_ERROR − the first TORQUE_CMD after the stall;
- and the emergency frames of the whole run, which a normal ride (`--stall 0`) has none of.

    .venv/bin/python scripts/fault_times.py [--stall 0.15] [--runs 3] [--duration 4]
"""

from __future__ import annotations

import argparse
import signal
import tempfile
import time
from pathlib import Path

import can_db
from can_db.codec import Codec
from escooter.campaign.ride import Ride, RideError
from escooter.exit_codes import EXIT_OK, EXIT_SAFETY_STOP
from escooter.recorder import read_log

WHEELS = ("L", "R")


def one_run(log_dir: Path, duration_s: float, stall_s: float) -> None:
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
    # A stall is a fault the wheels must stop for: EXIT_SAFETY_STOP is the right outcome.
    if code not in (EXIT_OK, EXIT_SAFETY_STOP):
        raise SystemExit(f"escooter run failed ({code}): {last_line}")


def report(log_dir: Path) -> None:
    vehicle = read_log(log_dir / "vehicle.log", Codec(can_db.load_vehicle()))
    io = read_log(log_dir / "io.log", Codec(can_db.load_io()))
    codes = {
        int(raw): str(name)
        for raw, name in Codec(can_db.load_vehicle())
        .message("EMCY_WHEEL_L")
        .get_signal_by_name("ERROR_CODE")
        .choices.items()
    }
    emcy = [(t, n, codes.get(int(s["ERROR_CODE"]), s["ERROR_CODE"])) for t, n, s in vehicle
            if n.startswith("EMCY_")]  # fmt: skip
    print(f"  emergency frames: {len(emcy)} " + " ".join(f"{n}:{c}" for _, n, c in emcy))
    commands = [t for t, n, _ in vehicle if n == "TORQUE_CMD"]
    for side in WHEELS:
        fired = [t for t, n, c in emcy if n == f"EMCY_WHEEL_{side}" and c == "TORQUE_CMD_TIMEOUT"]
        if not fired:
            continue
        last = max(t for t in commands if t < fired[0])
        zero = next(
            t for t, n, s in io
            if n == f"MOTOR_DRIVE_{side}" and t > last and s["DRIVE_TORQUE"] == 0.0
        )  # fmt: skip
        resumed = min(t for t in commands if t > fired[0])
        cleared = next(t for t, n, c in emcy if n == f"EMCY_WHEEL_{side}" and t > fired[0])
        print(
            f"  WHEEL_{side}: detection {1e3 * (fired[0] - last):.1f} ms, "
            f"zero torque {1e3 * (zero - last):.1f} ms after the last command, "
            f"cleared {1e3 * (cleared - resumed):.1f} ms after the first command back"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stall", type=float, default=0.15, help="master stall [s]; 0: none")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--duration", type=float, default=4.0, help="ride length [s]")
    args = parser.parse_args()
    for index in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="fault_times.") as tmp:
            one_run(Path(tmp), args.duration, args.stall)
            print(f"run {index + 1}: ride {args.duration:g} s, master stalled {args.stall:g} s")
            report(Path(tmp))


if __name__ == "__main__":
    main()
