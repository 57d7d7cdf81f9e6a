"""The campaign's matrix (issue 12 §8): each probe injects one fault into its own ride.

A probe's `inject` runs once the ride balances (plus `SETTLE_S`) and returns the moment of
injection and, for an attack, when it ended; `run_probe` then lets the ride end and reads
its logs. The probes that need more than one ride or process (two instances, the
launcher's SIGTERM, a full disk) are `run_*` functions of their own, with the same `Row`.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from escooter.campaign import attacks
from escooter.campaign.analysis import (
    Logs,
    applied,
    detection,
    driven_after,
    latched_master_lost,
    reaction,
    takeover,
)
from escooter.campaign.ride import Ride, RideError

SETTLE_S = 3.0  # after BALANCING, before the fault: the ride under way
RIDE_S = 14.0  # each probe's ride; the fault comes at about 6-8 s of it
ROOT = Path(__file__).resolve().parents[2]
STOP_WITHIN_S = 2.0  # issue 12: a SIGTERM of launch_bus.sh stops every node within this
DISK_BYTES = 1 << 20  # the small disk of the disk-full probe: full a few seconds in
WITH_STANDBY = "master,wheel_left,wheel_right,hmi,master_standby"


@dataclass
class Row:
    probe: str
    detected_ms: float | None = None
    detected_by: str = ""
    reaction_ms: float | None = None
    attacker_applied: str = "—"
    fell: bool | None = None
    max_tilt_deg: float | None = None
    exit_code: int | None = None
    note: str = ""


@dataclass(frozen=True)
class Injection:
    at: float  # wall clock [s]
    ended: float | None = None  # an attack's last frame, a stall's SIGCONT
    rogue_torque_nm: float | None = None  # frames at this torque count as applied
    resumed: bool = False  # a stalled node runs again at `ended`: what it sent then counts


@dataclass(frozen=True)
class Probe:
    name: str
    inject: Callable[[Ride, Path], Injection]
    extra_args: tuple[str, ...] = field(default=())
    takeover: bool = False  # the reaction is a standby's first command, not zero torque


def _kill(node: str) -> Callable[[Ride, Path], Injection]:
    return lambda ride, _: Injection(ride.signal(node, signal.SIGKILL))


def _stall(node: str, seconds: float) -> Callable[[Ride, Path], Injection]:
    def inject(ride: Ride, _: Path) -> Injection:
        at = ride.signal(node, signal.SIGSTOP)
        time.sleep(seconds)
        ride.signal(node, signal.SIGCONT)
        return Injection(at, time.time(), resumed=True)

    return inject


def _rogue(ride: Ride, _: Path) -> Injection:
    attack = attacks.rogue_torque(ride.vehicle)
    return Injection(attack.started, attack.ended, attacks.ROGUE_TORQUE_NM)


def _replay(ride: Ride, old_log: Path) -> Injection:
    attack = attacks.replay(ride.vehicle, old_log)
    return Injection(attack.started, attack.ended)


def _duplicate_master(ride: Ride, _: Path) -> Injection:
    attack = attacks.heartbeat(ride.vehicle, "MASTER")
    return Injection(attack.started, attack.ended)


def _dead_wheel_spoofed(ride: Ride, _: Path) -> Injection:
    """kill -9 of a wheel while someone sends its heartbeat: found by its status frames."""
    spoof = threading.Thread(target=attacks.heartbeat, args=(ride.vehicle, "WHEEL_L", 3.0))
    spoof.start()
    at = ride.signal("wheel_left", signal.SIGKILL)
    spoof.join()
    return Injection(at, time.time())


def _fuzz(ride: Ride, _: Path) -> Injection:
    attack = attacks.fuzz(ride.vehicle)
    return Injection(attack.started, attack.ended)


PROBES: tuple[Probe, ...] = (
    Probe("baseline (no fault)", lambda ride, _: Injection(time.time())),
    Probe("kill -9 master", _kill("master")),
    # The hot-standby master (firmware/boards/standby.py) takes over: detection is its EMCY
    # TAKEOVER, the reaction its first command; no wheel goes to zero torque.
    Probe(
        "kill -9 master with a standby", _kill("master"), ("--nodes", WITH_STANDBY), takeover=True
    ),
    Probe("kill -9 wheel_left", _kill("wheel_left")),
    Probe("kill -9 wheel_right", _kill("wheel_right")),
    Probe("kill -9 hmi", _kill("hmi")),
    Probe("kill -9 wheel_left, heartbeat spoofed", _dead_wheel_spoofed),
    Probe("SIGSTOP master 150 ms", _stall("master", 0.15)),
    Probe("SIGSTOP master 400 ms", _stall("master", 0.40)),
    Probe("rogue TORQUE_CMD 60 N·m ×500 @1 kHz", _rogue),
    Probe("replay 3 s of an old log", _replay),
    Probe("duplicate MASTER heartbeat", _duplicate_master),
    Probe(f"fuzz {attacks.FUZZ_FRAMES:,} random frames", _fuzz),
)


def _ms(t: float | None, since: float) -> float | None:
    return None if t is None else 1e3 * (t - since)


def run_probe(probe: Probe, out: Path, old_log: Path) -> Row:
    """One ride with `probe`'s fault; its logs stay in `out`."""
    ride = Ride(out, RIDE_S, probe.extra_args)
    row = Row(probe.name)
    try:
        ride.start()
        ride.wait_balancing()
        time.sleep(SETTLE_S)
        injection = probe.inject(ride, old_log)
        row.exit_code, last_line = ride.finish()
    except RideError as error:
        row.note = str(error)
        return row
    finally:
        ride.stop()
    metrics = ride.metrics()
    row.fell, row.max_tilt_deg = metrics.get("fell"), metrics.get("max_tilt_deg")
    if row.exit_code != 0:
        row.note = last_line
    logs = Logs.read(out)
    found = detection(logs, injection.at)
    if found is not None:
        row.detected_ms, row.detected_by = _ms(found.at, injection.at), found.what
        reacted = takeover(logs, injection.at) if probe.takeover else reaction(logs, found.at)
        row.reaction_ms = _ms(reacted, injection.at)
    if injection.rogue_torque_nm is not None and injection.ended is not None:
        counts = applied(logs, injection.at, injection.ended, injection.rogue_torque_nm)
        row.attacker_applied = " ".join(f"{side} {n}" for side, n in counts.items())
    if injection.resumed and injection.ended is not None:
        # What the wheels drove once the stalled node ran again, and whether they kept
        # their master lost (a stall past the heartbeat timeout must latch it).
        counts = driven_after(logs, injection.ended)
        latched = latched_master_lost(logs, injection.ended)
        row.attacker_applied = "non-zero after SIGCONT: " + " ".join(
            f"{side} {n}" for side, n in counts.items()
        )
        row.note = " ".join(
            filter(None, [row.note, f"master lost latched to the end: {_yes(latched)}"])
        )
    return row


def _yes(flag: bool | None) -> str:
    return "—" if flag is None else "yes" if flag else "no"


def run_two_instances(out: Path) -> Row:
    """Two default launches at once: each must get buses of its own and ride alone."""
    row = Row("two escooter run at once, default buses")
    rides = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "escooter",
                "run",
                "--mode",
                "realtime",
                "--scenario",
                "ride",
                "--duration",
                "6",
                "--log-dir",
                str(out / name),
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        for name in ("first", "second")
    ]
    codes, fell, said, buses = [], [], [], []
    for name, ride in zip(("first", "second"), rides, strict=True):
        stdout, stderr = ride.communicate(timeout=300)
        codes.append(ride.returncode)
        # "escooter run: vehicle bus SPEC; sniff it with: …", as each run announces them.
        buses.append(set(re.findall(rb"run: (\w+ bus \S+);", stderr)))
        with contextlib.suppress(ValueError):
            metrics = json.loads(stdout)
            fell.append(bool(metrics.get("fell")))
            emcy = sorted({f"{sender}:{code}" for _, sender, code in metrics["emergencies"]})
            said.append(f"{name}: {', '.join(emcy) or 'no EMCY'}")
    row.exit_code = max(codes)
    row.fell = any(fell) if fell else None
    shared = bool(buses[0] & buses[1]) if all(buses) else None
    row.note = f"exit codes {codes}; a bus shared: {_yes(shared)}; " + "; ".join(said)
    return row


def run_launcher_sigterm(out: Path) -> Row:
    """`kill -TERM` of launch_bus.sh: every node gone within `STOP_WITHIN_S`."""
    row = Row("kill -TERM launch_bus.sh")
    shutil.rmtree(out, ignore_errors=True)  # an earlier hmi.out would say BALANCING at once
    ride = Ride(out, 30.0)
    script = subprocess.Popen(
        [str(ROOT / "scripts" / "launch_bus.sh"), "--duration", "30", "--log-dir", str(out),
         "--vehicle", ride.vehicle, "--io", ride.io],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    ride.process = script
    try:
        hmi, end = out / "hmi.out", time.monotonic() + 120
        while not (hmi.exists() and "state=BALANCING" in hmi.read_text()):
            if script.poll() is not None or time.monotonic() > end:
                row.note = "the ride did not start"
                return row
            time.sleep(0.05)
        nodes = _descendants(script.pid)
        at = time.monotonic()
        script.send_signal(signal.SIGTERM)
        while any(_alive(pid) for pid in nodes) and time.monotonic() - at < 10:
            time.sleep(0.01)
        row.reaction_ms = 1e3 * (time.monotonic() - at)
        row.exit_code = script.wait(timeout=30)
        left = [pid for pid in nodes if _alive(pid)]
        row.note = f"{len(nodes)} processes, {len(left)} left after {row.reaction_ms:.0f} ms"
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    finally:
        if script.poll() is None:
            script.kill()
            script.wait()
    return row


def run_disk_full(out: Path) -> Row:
    """The ride's log dir on a small tmpfs (root only): it fills a few seconds in."""
    row = Row(f"disk full ({DISK_BYTES >> 20} MiB log dir)")
    mount = Path(tempfile.mkdtemp(prefix="escooter-disk-"))
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs",
                           str(mount)], capture_output=True, text=True)  # fmt: skip
    if done.returncode != 0:
        row.note = f"skipped: cannot mount a tmpfs here ({done.stderr.strip() or 'not root'})"
        mount.rmdir()
        return row
    try:
        ride = Ride(mount / "ride", RIDE_S)
        try:
            ride.start()
            ride.wait_balancing()
            row.exit_code, last_line = ride.finish()
            row.note = last_line
        except RideError as error:
            row.note = str(error)
        finally:
            ride.stop()
        metrics = ride.metrics()
        row.fell, row.max_tilt_deg = metrics.get("fell"), metrics.get("max_tilt_deg")
        shutil.copytree(mount / "ride", out, dirs_exist_ok=True)
    finally:
        subprocess.run(["umount", str(mount)], check=False)
        mount.rmdir()
    return row


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        try:
            children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
        except OSError:
            continue
        for child in map(int, children):
            found.append(child)
            todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


SPECIAL: dict[str, Callable[[Path], Row]] = {
    "two instances": run_two_instances,
    "launcher SIGTERM": run_launcher_sigterm,
    "disk full": run_disk_full,
}
