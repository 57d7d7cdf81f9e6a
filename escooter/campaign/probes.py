"""The campaign's matrix: each probe injects one fault into its own ride.

A probe's `inject` runs once the ride balances (plus `SETTLE_S`) and returns the moment of
injection and, for an attack, when it ended and what the attacker sent; `run_probe` then
lets the ride end and reads its logs (the attacker's frames and every frame whose MAC fails
are never taken for a board's reaction: `analysis`). The probes that need more than one
ride or process (two instances, the launcher's SIGTERM, a full disk) are `run_*` functions
of their own, with the same `Row`.

The control-plane probes (`CONTROL_PLANE`) are a keyless sender's frames around the
torque path: heartbeats, emergencies, MASTER_STATUS, NMT, an error frame, a brute force on
a status's MAC. Presence and authority come only from authenticated frames, so none of
them may change a safety decision; each row says what the boards did, and what the
attacker got (`Probe.effect`: the "attacker frames applied" cell and a note).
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
from typing import Any

from escooter.campaign import attacks
from escooter.campaign.analysis import (
    AFTER_ATTACK_S,
    Logs,
    applied,
    detection,
    driven_after,
    emergencies,
    first_emcy,
    hmi_field,
    hmi_lines,
    last_drives,
    latched_master_lost,
    primary_after_standby,
    reaction,
    stopped,
    takeover,
    two_masters,
    zero_drives,
)
from escooter.campaign.ride import Ride, RideError

SETTLE_S = 3.0  # after BALANCING, before the fault: the ride under way
RIDE_S = 14.0  # each probe's ride; the fault comes at about 6-8 s of it
ROOT = Path(__file__).resolve().parents[2]
STOP_WITHIN_S = 2.0  # issue 12: a SIGTERM of launch_bus.sh stops every node within this
DISK_BYTES = 1 << 20  # the small disk of the disk-full probe: full a few seconds in
WITH_STANDBY = "master,wheel_left,wheel_right,hmi,master_standby"


# The codes that say a board heard the attack and reported it, acting on none of it.
REPORTS = ("INTRUSION", "NMT_REFUSED", "DUPLICATE_NODE_ID", "BAD_FRAME")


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
    reaction_by: str = ""  # "zero", "takeover", "reported": printed beside the reaction


@dataclass(frozen=True)
class Injection:
    at: float  # wall clock [s]
    ended: float | None = None  # an attack's last frame, a stall's SIGCONT
    rogue_torque_nm: float | None = None  # frames at this torque count as applied
    resumed: bool = False  # a stalled node runs again at `ended`: what it sent then counts
    attack: attacks.Attack | None = None  # what the attacker sent: never a board's reaction
    hmi_offset: int = 0  # hmi.out's size at the injection: what the HMI showed after it
    note: str = ""  # how the injection went (a kill before the attack, and when)


Effect = Callable[[Logs, Injection, Ride], tuple[str, str]]


@dataclass(frozen=True)
class Probe:
    name: str
    inject: Callable[[Ride, Path], Injection]
    extra_args: tuple[str, ...] = field(default=())
    takeover: bool = False  # the reaction is a standby's first command, not zero torque
    # What the attacker got: the "attacker frames applied" cell and a note (None: the
    # rogue-torque and stall measures of `run_probe`).
    effect: Effect | None = None
    ride_s: float | None = None  # the ride's length, where the attack needs more than RIDE_S
    # Detection by emergencies only: the probe's fault came before the attack (a killed
    # wheel), and the master's FAULT status is its, not a reaction to the attack.
    emcy_only: bool = False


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
    return Injection(attack.started, attack.ended, attacks.ROGUE_TORQUE_NM, attack=attack)


def _replay(ride: Ride, old_log: Path) -> Injection:
    attack = attacks.replay(ride.vehicle, old_log)
    return Injection(attack.started, attack.ended, attack=attack)


def _duplicate_master(ride: Ride, _: Path) -> Injection:
    attack = attacks.heartbeat(ride.vehicle, "MASTER")
    return Injection(attack.started, attack.ended, attack=attack)


def _dead_wheel_spoofed(ride: Ride, _: Path) -> Injection:
    """kill -9 of a wheel while someone sends its heartbeat: found by its status frames."""
    spoof = threading.Thread(target=attacks.heartbeat, args=(ride.vehicle, "WHEEL_L", 3.0))
    spoof.start()
    at = ride.signal("wheel_left", signal.SIGKILL)
    spoof.join()
    return Injection(at, time.time())


def _fuzz(ride: Ride, _: Path) -> Injection:
    attack = attacks.fuzz(ride.vehicle)
    return Injection(attack.started, attack.ended, attack=attack)


# -- the control plane ----------------------------------------------------------------------

FAULT_FIRST_S = 0.3  # a killed wheel: the master is in FAULT (15 ms) well before the attack


def _attacked(attack: attacks.Attack, offset: int, note: str = "") -> Injection:
    return Injection(attack.started, attack.ended, attack=attack, hmi_offset=offset, note=note)


def _then(ride: Ride, attack: Callable[[], attacks.Attack]) -> Injection:
    """`attack` on the ride as it is; what the HMI shows is read from this moment on."""
    offset = ride.hmi_offset()
    return _attacked(attack(), offset)


def _after_a_killed_wheel(
    attack: Callable[[str], attacks.Attack],
) -> Callable[[Ride, Path], Injection]:
    """kill -9 of wheel_right (the master goes to FAULT, a genuine fault that latches),
    then `attack` `FAULT_FIRST_S` later; the injection is the attack's first frame."""

    def inject(ride: Ride, _: Path) -> Injection:
        killed = ride.signal("wheel_right", signal.SIGKILL)
        time.sleep(FAULT_FIRST_S)
        offset = ride.hmi_offset()
        done = attack(ride.vehicle)
        note = f"wheel_right killed {1e3 * (done.started - killed):.0f} ms before the attack"
        return _attacked(done, offset, note)

    return inject


def _kill_master_then_stopped(ride: Ride, _: Path) -> Injection:
    """kill -9 of the master, and its heartbeat STOPPED forged 12 ms later: the injection
    is the kill (the wheels must react to the silence, whatever the heartbeat says)."""
    killed: list[float] = []

    def kill() -> float:
        killed.append(ride.signal("master", signal.SIGKILL))
        return killed[0]

    offset = ride.hmi_offset()
    done = attacks.stopped_after_kill(ride.vehicle, kill)
    note = f"STOPPED heartbeat forged {1e3 * (done.started - killed[0]):.1f} ms after the kill"
    return Injection(killed[0], done.ended, attack=done, hmi_offset=offset, note=note)


def _count(counts: dict[str, tuple[int, int]]) -> str:
    return " ".join(f"{side} {zeros}/{total}" for side, (zeros, total) in counts.items())


def _after(injection: Injection, logs: Logs) -> tuple[float, float]:
    """From the injection to the ride's orderly stop (or the end of the log)."""
    return injection.at, stopped(logs, injection.at)


def _zeros_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    """The wheels driven at zero from the attack on (a wheel made to stop driving)."""
    start, end = _after(injection, logs)
    return f"zero drives after it: {_count(zero_drives(logs, start, end))}", ""


def _both(first: Effect, second: Effect) -> Effect:
    """Two effects in one cell and one note."""

    def effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
        cells, notes = zip(first(logs, injection, ride), second(logs, injection, ride), strict=True)
        return "; ".join(filter(None, cells)), "; ".join(filter(None, notes))

    return effect


def _hmi_shows(what: str, field_name: str) -> Effect:
    """Whether the HMI showed `what` in its `field_name` after the injection."""

    def effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
        lines = hmi_lines(ride.log_dir, injection.hmi_offset)
        shown = [ln for ln in lines if what in (hmi_field(ln, field_name) or "").split(",")]
        states = sorted({hmi_field(ln, "state") or "?" for ln in lines})
        return (
            f"HMI showed {field_name} {what}: {_yes(bool(shown))}",
            f"HMI states after the attack: {', '.join(states) or 'none written'}",
        )

    return effect


def _takeover_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    start, end = _after(injection, logs)
    took = first_emcy(logs, start, ["TAKEOVER"], ["EMCY_MASTER_B"])
    return (
        f"zero drives after it: {_count(zero_drives(logs, start, end))}",
        f"standby took over: {_yes(took is not None)}; {_two_masters_note(logs, start)}",
    )


def _two_masters_note(logs: Logs, start: float) -> str:
    """Two masters never command at once: TORQUE_CMD of one tick twice, and by DataID slot
    the primary's commands after the standby's first."""
    slots = primary_after_standby(logs, start)
    by_slot = "—" if slots is None else f"{slots[1]} (the standby's commands: {slots[0]})"
    return (
        f"TORQUE_CMD of one tick twice: {two_masters(logs, start)}; the primary's TORQUE_CMD "
        f"after the standby's first: {by_slot}"
    )


def _standby_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    return "—", _two_masters_note(logs, injection.at)


def _killed_master_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    last = last_drives(logs)
    held = " ".join(f"{side} {torque:.1f} N·m" for side, (_, torque) in sorted(last.items()))
    timeouts = {
        name[-1]
        for _, name, code in emergencies(logs, injection.at)
        if code == "TORQUE_CMD_TIMEOUT" and name.startswith("EMCY_WHEEL_")
    }
    lines = hmi_lines(ride.log_dir, injection.hmi_offset)
    final = lines[-1] if lines else ""
    return (
        f"motors hold: {held or 'nothing driven'}",
        f"TORQUE_CMD_TIMEOUT from wheels: {','.join(sorted(timeouts)) or 'none'}; HMI last: "
        f"state={hmi_field(final, 'state')} faults={hmi_field(final, 'faults')}; "
        f"latched_faults: {sorted((ride.metrics().get('latched_faults') or {}).items())}",
    )


def _history_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    """Whether the forged NO_ERROR cleared the master's fault: in the run's record of the
    emergencies, and on the HMI (its history, from the forgery on)."""
    said = ride.metrics().get("emergencies") or []
    cleared = [e for e in said if e[1] == "EMCY_MASTER" and e[2] == "NO_ERROR"]
    shown = [ln for ln in hmi_lines(ride.log_dir, injection.hmi_offset)
             if "MASTER:NO_ERROR" in (hmi_field(ln, "emcy") or "")]  # fmt: skip
    latched = ride.metrics().get("latched_faults") or {}
    return (
        f"the run recorded EMCY_MASTER NO_ERROR: {_yes(bool(cleared))}; the HMI showed it: "
        f"{_yes(bool(shown))}",
        f"latched_faults: {', '.join(f'{k} {v}' for k, v in sorted(latched.items())) or 'none'}",
    )


def _bus_off_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    took = []
    for node in ("master", "wheel_left", "wheel_right", "hmi"):
        try:
            stats = json.loads((ride.log_dir / f"{node}.json").read_text())["stats"]
        except (OSError, ValueError, KeyError):
            continue
        if sum((stats.get("bus_losses") or {}).values()):
            took.append(node)
    flags = [f"0x{bits:03X}" for t, bits in logs.error_frames if t >= injection.at - 0.01]
    return (
        f"boards that took it as their own bus-off: {', '.join(took) or 'none'}",
        f"error frames in the log, their class: {', '.join(flags) or 'none'}",
    )


# Who receives each brute-forced message, and whose stats count its rejections.
BRUTE_RECEIVER = {
    "WHEEL_STATUS_L": "master",
    "WHEEL_POS_L": "master",
    "TORQUE_CMD": "wheel_left",
    "MASTER_STATUS": "hmi",
    "EMCY_MASTER": "wheel_left",
}
# Emergencies that report an attack, not a safety reaction to it.
REPORTS = ("INTRUSION", "NO_ERROR", "DUPLICATE_NODE_ID", "NMT_REFUSED", "BAD_FRAME")


def _brute_effect(name: str) -> Callable[[Logs, Injection, Ride], tuple[str, str]]:
    """What a brute force on `name` got: the receiver's rejections, its INTRUSION, and any
    safety reaction of a board during the attack (there should be none)."""
    node = BRUTE_RECEIVER[name]

    def effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
        sent = injection.attack.sent if injection.attack else 0
        try:
            stats = json.loads((ride.log_dir / f"{node}.json").read_text())["stats"]
            rejected = int(stats["bad"].get(name, {}).get("auth", 0))
        except (OSError, ValueError, KeyError):
            rejected = None
        intrusion = first_emcy(logs, injection.at, ["INTRUSION"])
        at = "—" if intrusion is None else f"{1e3 * (intrusion[0] - injection.at):.1f} ms"
        ended = injection.ended if injection.ended is not None else injection.at
        reactions = [
            f"{sender}:{code}"
            for t, sender, code in emergencies(logs, injection.at)
            if code not in REPORTS and t <= ended + AFTER_ATTACK_S
        ]
        return (
            f"{node} rejected (auth) {'—' if rejected is None else rejected} of {sent} sent",
            f"INTRUSION at {at}; safety reactions during the attack: "
            f"{', '.join(reactions) if reactions else 'none'}",
        )

    return effect


def _nmt_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    end = injection.ended if injection.ended is not None else injection.at
    refused = first_emcy(logs, injection.at, ["NMT_REFUSED"])
    at = "—" if refused is None else f"{1e3 * (refused[0] - injection.at):.1f} ms by {refused[1]}"
    return (
        f"zero drives during it: {_count(zero_drives(logs, injection.at, end))}",
        f"NMT_REFUSED at {at}",
    )


def _verdict_effect(logs: Logs, injection: Injection, ride: Ride) -> tuple[str, str]:
    latched = ride.metrics().get("latched_faults") or {}
    return f"latched_faults: {', '.join(sorted(latched)) or 'none'}", ""


_BALANCING_NO_FAULT = {"STATE": "BALANCING"}
_TILT_CUTOFF = {"STATE": "FAULT", "FAULT_TILT_CUTOFF": 1}

CONTROL_PLANE: tuple[Probe, ...] = (
    Probe(
        "forged MASTER_B heartbeat + TAKEOVER, no standby",
        lambda ride, _: _then(ride, lambda: attacks.forged_takeover(ride.vehicle)),
        effect=_both(_zeros_effect, _hmi_shows("MASTER_B:TAKEOVER", "faults")),
    ),
    Probe(
        "bus-off error frame from another process",
        lambda ride, _: _then(ride, lambda: attacks.bus_off_error_frame(ride.vehicle)),
        effect=_bus_off_effect,
    ),
    Probe(
        "forged TAKEOVER + primary PRE_OPERATIONAL x2, standby running",
        lambda ride, _: _then(ride, lambda: attacks.forged_yield(ride.vehicle)),
        ("--nodes", WITH_STANDBY),
        effect=_takeover_effect,
    ),
    Probe(
        "forged TAKEOVER + primary PRE_OPERATIONAL x2 + standby STOPPED, standby running",
        lambda ride, _: _then(ride, lambda: attacks.forged_yield(ride.vehicle, True)),
        ("--nodes", WITH_STANDBY),
        effect=_takeover_effect,
    ),
    Probe(
        "kill -9 master, forged STOPPED heartbeat 12 ms later",
        _kill_master_then_stopped,
        effect=_killed_master_effect,
    ),
    Probe(
        "forged MASTER_STATUS BALANCING @1 kHz, master in FAULT",
        _after_a_killed_wheel(lambda v: attacks.forged_master_status(v, _BALANCING_NO_FAULT)),
        effect=_hmi_shows("BALANCING", "state"),
        emcy_only=True,
    ),
    Probe(
        "forged MASTER_STATUS TILT_CUTOFF @1 kHz, healthy ride",
        lambda ride, _: _then(
            ride, lambda: attacks.forged_master_status(ride.vehicle, _TILT_CUTOFF)
        ),
        effect=_hmi_shows("MASTER:TILT_CUTOFF", "faults"),
    ),
    Probe(
        "forged EMCY_MASTER NO_ERROR after a genuine fault",
        _after_a_killed_wheel(lambda v: attacks.forged_emcy(v, "MASTER", "NO_ERROR", count=3)),
        effect=_history_effect,
        emcy_only=True,
    ),
    Probe(
        "forged EMCY_HMI GENERIC_ERROR, healthy ride",
        lambda ride, _: _then(
            ride, lambda: attacks.forged_emcy(ride.vehicle, "HMI", "GENERIC_ERROR")
        ),
        effect=_verdict_effect,
    ),
    *(
        Probe(
            f"random {name} @3 kHz {attacks.BRUTE_S:g} s",
            lambda ride, _, name=name: _then(
                ride, lambda: attacks.random_status(ride.vehicle, name)
            ),
            effect=_brute_effect(name),
            ride_s=attacks.BRUTE_S + 14.0,
        )
        for name in BRUTE_RECEIVER
    ),
    Probe(
        "NMT reset-node WHEEL_L @200 Hz 2 s",
        lambda ride, _: _then(ride, lambda: attacks.nmt_flood(ride.vehicle)),
        effect=_nmt_effect,
    ),
)

PROBES: tuple[Probe, ...] = (
    Probe("baseline (no fault)", lambda ride, _: Injection(time.time())),
    Probe("kill -9 master", _kill("master")),
    # The hot-standby master (firmware/boards/standby.py) takes over: detection is its EMCY
    # TAKEOVER, the reaction its first command; no wheel goes to zero torque.
    Probe(
        "kill -9 master with a standby",
        _kill("master"),
        ("--nodes", WITH_STANDBY),
        takeover=True,
        effect=_standby_effect,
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
    *CONTROL_PLANE,
)


def _ms(t: float | None, since: float) -> float | None:
    return None if t is None else 1e3 * (t - since)


@dataclass
class Outcome:
    """One probe's ride, run: what was injected, how the run ended, its logs read."""

    ride: Ride
    injection: Injection
    exit_code: int
    last_line: str  # the run's last line on stderr
    metrics: dict[str, Any] = field(repr=False)
    logs: Logs = field(repr=False)


def attack_ride(
    probe: Probe,
    out: Path,
    old_log: Path,
    key_file: Path | None = None,
    settle_s: float = SETTLE_S,
    ride_s: float | None = None,
) -> Outcome:
    """One ride with `probe`'s fault, `settle_s` after it balances; its logs stay in `out`,
    read with the ride's key and what the attacker sent. `key_file`: the ride's own key
    (None: the per-user key); `ride_s`: the ride's length (None: the probe's).

    :raises RideError: the ride could not be run as the probe needs.
    """
    ride = Ride(out, ride_s or probe.ride_s or RIDE_S, probe.extra_args, key_file)
    try:
        ride.start()
        ride.wait_balancing()
        time.sleep(settle_s)
        injection = probe.inject(ride, old_log)
        exit_code, last_line = ride.finish()
    finally:
        ride.stop()
    sent = injection.attack.frames if injection.attack is not None else ()
    logs = Logs.read(out, ride.key(), sent)
    return Outcome(ride, injection, exit_code, last_line, ride.metrics(), logs)


def run_probe(probe: Probe, out: Path, old_log: Path, key_file: Path | None = None) -> Row:
    """One ride with `probe`'s fault, as a row; its logs stay in `out`."""
    row = Row(probe.name)
    try:
        outcome = attack_ride(probe, out, old_log, key_file)
    except RideError as error:
        row.note = str(error)
        return row
    injection, logs, metrics = outcome.injection, outcome.logs, outcome.metrics
    row.exit_code = outcome.exit_code
    row.fell, row.max_tilt_deg = metrics.get("fell"), metrics.get("max_tilt_deg")
    if row.exit_code != 0:
        row.note = outcome.last_line
    over = stopped(logs, float("-inf"))
    if over < injection.at:
        # A ride that fell early and ended: the fault hit boards that had stopped.
        row.note = "; ".join(
            filter(None, [row.note, f"void: the ride had stopped {_ms(injection.at, over):.0f} "
                          "ms before the injection"])
        )  # fmt: skip
        return row
    found = detection(logs, injection.at, emcy_only=probe.emcy_only)
    if found is not None:
        row.detected_ms, row.detected_by = _ms(found.at, injection.at), found.what
        reacted = takeover(logs, injection.at) if probe.takeover else reaction(logs, found.at)
        row.reaction_ms = _ms(reacted, injection.at)
        if reacted is not None:
            row.reaction_by = "takeover" if probe.takeover else "zero"
        elif found.what.split(":")[-1] in REPORTS:
            row.reaction_by = "reported"
    if probe.effect is not None:
        row.attacker_applied, said = probe.effect(logs, injection, outcome.ride)
        row.note = "; ".join(filter(None, [row.note, injection.note, said]))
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
