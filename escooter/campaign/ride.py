"""One real-time ride of the campaign: `escooter run` in a child process, its nodes found.

The ride authenticates with a key the analysis can read afterwards (`Ride.key`): the
per-user default, or a key file of the ride's own (`key_file`, passed as --secoc-key), so
that a test's ride shares its key with nobody.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from escooter.keys import KeyFileError, default_key_file, read_key
from firmware.runtime.loopback import free_ports

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]  # the checkout whose boards this ride runs

# The ride's groups: none of the defaults (239.74.67.1/.2), so no default-port tool hears it.
VEHICLE_GROUP, IO_GROUP = "239.74.67.81", "239.74.67.82"
START_TIMEOUT_S = 120.0  # from the launch until the HMI says BALANCING (a slow machine)
END_TIMEOUT_S = 300.0
NODE_ARGS = {  # the launcher's node names → what `escooter node` is called with
    "plant": (b"plant",),
    "master": (b"master",),
    "wheel_left": (b"wheel", b"--side", b"left"),
    "wheel_right": (b"wheel", b"--side", b"right"),
    "hmi": (b"hmi",),
}
OPTIONAL_ARGS = {"master_standby": (b"master_standby",)}  # found when launched


class RideError(Exception):
    """The ride could not be run as the probe needs; one line."""


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (any of its threads may have started them)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _node_name(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    if b"node" not in argv:
        return None
    rest = tuple(argv[argv.index(b"node") + 1 :])
    for name, args in {**NODE_ARGS, **OPTIONAL_ARGS}.items():
        if rest[: len(args)] == args:
            return name
    return None


@dataclass
class Ride:
    """`escooter run` realtime `ride` for `duration_s`, on buses of its own; a board that
    dies does not end it (`--keep-going`): the plant rides on, so a fall shows."""

    log_dir: Path
    duration_s: float = 12.0
    extra_args: tuple[str, ...] = ()
    key_file: Path | None = None  # None: the per-user key (`escooter.keys`)
    vehicle: str = ""
    io: str = ""
    process: subprocess.Popen[bytes] | None = None
    stdout: str = ""  # `escooter run --json`: the run's metrics
    stderr: str = ""
    nodes: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.vehicle or not self.io:
            vehicle_port, io_port = free_ports(2)
            self.vehicle = f"loopback:{VEHICLE_GROUP},port={vehicle_port}"
            self.io = f"loopback:{IO_GROUP},port={io_port}"

    def start(self) -> None:
        # A fresh directory: an earlier campaign's hmi.out there would say BALANCING before
        # this ride booted, and its probe would hit the boards while they start.
        shutil.rmtree(self.log_dir, ignore_errors=True)
        self.log_dir.mkdir(parents=True)
        key = () if self.key_file is None else ("--secoc-key", str(self.key_file))
        # This checkout's boards, whatever the interpreter's installed copy points at.
        path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
        self.process = subprocess.Popen(
            [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario",
             "ride", "--duration", repr(self.duration_s), "--log-dir", str(self.log_dir),
             "--vehicle", self.vehicle, "--io", self.io, "--keep-going", "--json", *key,
             *self.extra_args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": path},
        )  # fmt: skip

    def wait_balancing(self) -> None:
        """Until the HMI shows BALANCING; the nodes' pids are known then."""
        assert self.process is not None
        hmi, end = self.log_dir / "hmi.out", time.monotonic() + START_TIMEOUT_S
        while not (hmi.exists() and "state=BALANCING" in hmi.read_text()):
            if self.process.poll() is not None:
                raise RideError(f"the ride ended before it balanced: {self.finish()[1]}")
            if time.monotonic() > end:
                raise RideError(f"the ride did not balance within {START_TIMEOUT_S:g} s")
            time.sleep(0.05)
        while True:  # the HMI may balance on its screen before /proc shows every node
            found = {pid: _node_name(pid) for pid in _children(self.process.pid)}
            self.nodes = {name: pid for pid, name in found.items() if name is not None}
            if self.nodes.keys() >= NODE_ARGS.keys() or time.monotonic() > end:
                return
            time.sleep(0.05)

    def signal(self, node: str, signum: int) -> float:
        """Send `signum` to `node`'s process; the moment it was sent (wall clock)."""
        try:
            pid = self.nodes[node]
        except KeyError:
            raise RideError(f"no {node} process in this ride ({sorted(self.nodes)})") from None
        stamp = time.time()
        os.kill(pid, signum)
        return stamp

    def finish(self) -> tuple[int, str]:
        """Wait for the ride's end: its exit code and the last line it wrote on stderr."""
        assert self.process is not None
        try:
            out, err = self.process.communicate(timeout=END_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.send_signal(signal.SIGINT)
            out, err = self.process.communicate(timeout=30)
        self.stdout = out.decode(errors="replace")
        self.stderr = err.decode(errors="replace")
        lines = [line for line in self.stderr.splitlines() if line.strip()]
        return self.process.returncode, lines[-1] if lines else ""

    def key(self) -> bytes | None:
        """The ride's SecOC key, for the analysis to verify the boards' frames (None when
        it cannot be read: then nothing is verified by MAC)."""
        try:
            return read_key(self.key_file or default_key_file())
        except KeyFileError as error:
            log.warning("cannot read the ride's key, so no MAC is checked: %s", error)
            return None

    def hmi_offset(self) -> int:
        """How much the HMI has written to hmi.out so far: what it shows after an injection
        is what comes after this."""
        try:
            return (self.log_dir / "hmi.out").stat().st_size
        except OSError:
            return 0

    def metrics(self) -> dict[str, Any]:
        """What `escooter run --json` said of the ride (the plant's metrics, emergencies,
        latched_faults, host_stalls ...); the plant's metrics.json alone if it said
        nothing (it was stopped)."""
        try:
            return json.loads(self.stdout)
        except ValueError:
            pass
        try:
            return json.loads((self.log_dir / "metrics.json").read_text())
        except (OSError, ValueError):
            return {}

    def stop(self) -> None:
        """Leave nothing running, whatever happened."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        for pid in self.nodes.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)  # a stalled node must be able to die
