"""Detection and reaction times of issue 12's faults (§1, §3, §4, §5), measured on the bus.

Runs `escooter run --mode realtime --scenario ride` (five processes on the loopback
fallback, private ports), injects one fault 0.5 s after the HMI shows BALANCING, and reads
the recorder's vehicle.log and io.log (candump -L time stamps, the same clock as the
injection's `time.time()`):

- ``kill-wheel``: kill -9 of WHEEL_L. Detection: the master's EMCY WHEEL_STATUS_TIMEOUT −
  the dead wheel's last WHEEL_STATUS; reaction: the first MOTOR_DRIVE_R (the live wheel)
  at zero torque − the same; and the same from the kill itself.
- ``spoof``: the same for WHEEL_R with a forged 1-byte HEARTBEAT_WHEEL_R every 100 ms
  from the moment of the kill: the master must still find it by its status frames.
- ``stall``: SIGSTOP of the master for 0.4 s. Detection: the wheels' EMCY HEARTBEAT_LOST
  − the master's last heartbeat before the stop; the master's EMCY CONTROL_STALL − the
  SIGCONT; TORQUE_CMD frames in the 20 ms after the SIGCONT (a burst would be many); the
  wheels' non-zero MOTOR_DRIVE after the SIGCONT (stale commands applied: must be none);
  whether FAULT_MASTER_LOST stays set (latched) to the end.
- ``rogue``: a second TORQUE_CMD sender, 60 N·m at 200 Hz, CRC right, its own counter.
  Detection: each wheel's EMCY BAD_FRAME − the first rogue frame; drives at the rogue's
  60 N·m while it sends (its torque applied).
- ``dup-master``: a second MASTER heartbeat (saying STOPPED, 100 ms). Detection: each
  wheel's EMCY DUPLICATE_NODE_ID − the first forged heartbeat.

    .venv/bin/python scripts/safety_times.py kill-wheel spoof stall rogue dup-master [--runs 2]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

import can_db
from can_db.codec import Codec
from escooter.recorder import read_log
from firmware.runtime.loopback import free_ports

ROOT = Path(__file__).resolve().parents[1]
VEHICLE_GROUP, IO_GROUP = "239.74.67.81", "239.74.67.82"
VEH = Codec(can_db.load_vehicle())
IO_CODEC = Codec(can_db.load_io())
Frames = list[tuple[float, str, dict[str, float]]]


def children(launcher: int) -> dict[str, int]:
    """The launcher's nodes by kind (`master`, `wheel_left`, …)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = [a.decode() for a in (entry / "cmdline").read_bytes().split(b"\0")]
        except OSError:
            continue
        if ppid == launcher and "node" in argv:
            args = argv[argv.index("node") + 1 :]
            side = f"_{args[args.index('--side') + 1]}" if "--side" in args else ""
            found[args[0] + side] = int(entry.name)
    return found


class Sender:
    """Another sender on the vehicle bus: `frame()` → a frame to send, every `period_s`."""

    def __init__(self, port: int, frame: Callable[[], can.Message], period_s: float) -> None:
        self.bus = can.Bus(interface="loopback", channel=VEHICLE_GROUP, port=port)
        self.frame, self.period_s = frame, period_s
        self.first: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.bus.send(self.frame())
            self.first = self.first or time.time()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def counter_frames(name: str, signals: dict[str, float]) -> Callable[[], can.Message]:
    state = {"counter": 7}
    counter = VEH.counter_signal(name)

    def make() -> can.Message:
        values = dict(signals)
        if counter:
            values[counter] = state["counter"] % 16
            state["counter"] += 1
        return VEH.encode(name, values)

    return make


def run(log_dir: Path, fault: str, duration_s: float) -> dict[str, float]:
    vehicle_port, io_port = free_ports(2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(duration_s), "--log-dir", str(log_dir),
         "--vehicle", f"loopback:{VEHICLE_GROUP},port={vehicle_port}",
         "--io", f"loopback:{IO_GROUP},port={io_port}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    marks: dict[str, float] = {}
    sender: Sender | None = None
    try:
        hmi = log_dir / "hmi.out"
        while not (hmi.exists() and "BALANCING" in hmi.read_text()):
            if proc.poll() is not None:
                raise SystemExit(f"the run ended early: {proc.stderr.read().decode()}")
            time.sleep(0.05)
        time.sleep(0.5)
        nodes = children(proc.pid)
        if "master" not in nodes:
            raise SystemExit(
                "the ride was over before the fault could be injected (a loaded machine "
                "starts the boards slowly): try a longer --duration"
            )
        if fault in ("kill-wheel", "spoof"):
            victim = "wheel_left" if fault == "kill-wheel" else "wheel_right"
            marks["kill"] = time.time()
            os.kill(nodes[victim], signal.SIGKILL)
            if fault == "spoof":
                forged = VEH.encode("HEARTBEAT_WHEEL_R", {"NMT_STATE": 5})
                sender = Sender(vehicle_port, lambda: forged, 0.1)
        elif fault == "stall":
            marks["stop"] = time.time()
            os.kill(nodes["master"], signal.SIGSTOP)
            time.sleep(0.4)
            os.kill(nodes["master"], signal.SIGCONT)
            marks["cont"] = time.time()
        elif fault == "rogue":
            rogue = {"TORQUE_L": 60.0, "TORQUE_R": 60.0, "MODE": 1}
            sender = Sender(vehicle_port, counter_frames("TORQUE_CMD", rogue), 0.005)
        elif fault == "dup-master":
            sender = Sender(vehicle_port, counter_frames("HEARTBEAT_MASTER", {"NMT_STATE": 4}), 0.1)
        time.sleep(1.0)
        if sender is not None:
            marks["first_forged"] = sender.first or 0.0
            marks["last_forged"] = time.time()
            sender.close()
            sender = None
        proc.communicate(timeout=300)
    finally:
        if sender is not None:
            sender.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return marks


def code(name: str, signals: dict[str, float], signal: str = "ERROR_CODE") -> str:
    choices = VEH.message(name).get_signal_by_name(signal).choices or {}
    value = int(signals[signal])
    return str(choices.get(value, value))


def first(frames: Frames, name: str, after: float, test=lambda s: True) -> float | None:
    return next((t for t, n, s in frames if n == name and t > after and test(s)), None)


def last(frames: Frames, name: str, before: float) -> float | None:
    stamps = [t for t, n, _ in frames if n == name and t <= before]
    return stamps[-1] if stamps else None


def ms(value: float | None) -> str:
    return "—" if value is None else f"{1e3 * value:.1f} ms"


def report(log_dir: Path, fault: str, marks: dict[str, float]) -> None:
    vehicle = read_log(log_dir / "vehicle.log", VEH)
    io = read_log(log_dir / "io.log", IO_CODEC)
    emcy = [
        (t, n, code(n, s), code(n, s, "FAULT_DETAIL"))
        for t, n, s in vehicle
        if n.startswith("EMCY_")
    ]
    print(f"  emergency frames: {[(n, c, d) for _, n, c, d in emcy]}")
    if fault in ("kill-wheel", "spoof"):
        side, live = ("L", "R") if fault == "kill-wheel" else ("R", "L")
        kill = marks["kill"]
        last_status = last(vehicle, f"WHEEL_STATUS_{side}", kill + 1.0)
        fault_at = next((t for t, n, c, _ in emcy if c == "WHEEL_STATUS_TIMEOUT"), None)
        zero = first(io, f"MOTOR_DRIVE_{live}", fault_at or kill, lambda s: s["DRIVE_TORQUE"] == 0)
        print(f"  detection (EMCY WHEEL_STATUS_TIMEOUT − last WHEEL_STATUS_{side}): "
              f"{ms(fault_at and last_status and fault_at - last_status)}; from the kill: "
              f"{ms(fault_at and fault_at - kill)}")  # fmt: skip
        print(f"  reaction (MOTOR_DRIVE_{live} 0 − last WHEEL_STATUS_{side}): "
              f"{ms(zero and last_status and zero - last_status)}; from the kill: "
              f"{ms(zero and zero - kill)}")  # fmt: skip
    elif fault == "stall":
        stop, cont = marks["stop"], marks["cont"]
        beat = last(vehicle, "HEARTBEAT_MASTER", stop)
        for side in ("L", "R"):
            lost = next(
                (t for t, n, c, _ in emcy if n == f"EMCY_WHEEL_{side}" and c == "HEARTBEAT_LOST"),
                None,
            )
            stale = [
                s["DRIVE_TORQUE"]
                for t, n, s in io
                if n == f"MOTOR_DRIVE_{side}" and t > cont and s["DRIVE_TORQUE"] != 0
            ]
            statuses = [
                s["FAULT_MASTER_LOST"]
                for t, n, s in vehicle
                if n == f"WHEEL_STATUS_{side}" and t > (lost or cont)
            ]
            detected = lost and beat and lost - beat
            latched = bool(statuses) and all(statuses)
            print(f"  WHEEL_{side}: HEARTBEAT_LOST − last master heartbeat {ms(detected)}; "
                  f"non-zero drives after SIGCONT: {len(stale)}; "
                  f"FAULT_MASTER_LOST latched to the end: {latched}")  # fmt: skip
        stall_at = next((t for t, n, c, _ in emcy if c == "CONTROL_STALL"), None)
        burst = sum(1 for t, n, _ in vehicle if n == "TORQUE_CMD" and cont < t <= cont + 0.02)
        print(
            f"  master: CONTROL_STALL − SIGCONT {ms(stall_at and stall_at - cont)}; "
            f"TORQUE_CMD in the 20 ms after SIGCONT: {burst}"
        )
    elif fault in ("rogue", "dup-master"):
        start = marks["first_forged"]
        want = "BAD_FRAME" if fault == "rogue" else "DUPLICATE_NODE_ID"
        for side in ("L", "R"):
            at = next(
                (
                    t
                    for t, n, c, _ in emcy
                    if n == f"EMCY_WHEEL_{side}" and c == want and t >= start - 0.01
                ),
                None,
            )
            line = f"  WHEEL_{side}: {want} − first forged frame {ms(at and at - start)}"
            if fault == "rogue":
                applied = sum(
                    1
                    for t, n, s in io
                    if n == f"MOTOR_DRIVE_{side}"
                    and start <= t <= marks["last_forged"] + 0.01
                    and abs(s["DRIVE_TORQUE"] - 60.0) < 0.5
                )
                zero = first(
                    io, f"MOTOR_DRIVE_{side}", at or start, lambda s: s["DRIVE_TORQUE"] == 0
                )
                line += f"; zero torque − first forged {ms(zero and zero - start)}"
                line += f"; drives at the rogue's 60 N·m: {applied}"
            print(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "faults", nargs="+", choices=["kill-wheel", "spoof", "stall", "rogue", "dup-master"]
    )
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--duration", type=float, default=8.0, help="ride length [s]")
    parser.add_argument("--keep", type=Path, help="keep each run's logs under this directory")
    args = parser.parse_args()
    for fault in args.faults:
        for index in range(args.runs):
            with tempfile.TemporaryDirectory(prefix="safety_times.") as tmp:
                log_dir = Path(tmp)
                if args.keep is not None:
                    log_dir = args.keep / f"{fault}-{index + 1}"
                    log_dir.mkdir(parents=True, exist_ok=True)
                marks = run(log_dir, fault, args.duration)
                print(f"{fault}, run {index + 1}: logs in {log_dir}")
                report(log_dir, fault, marks)


if __name__ == "__main__":
    main()
