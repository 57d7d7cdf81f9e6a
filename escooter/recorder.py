"""The bus recorder of `escooter run`: both buses into candump ``-L`` logs, counted.

A thread per bus reads in batches (wait for a frame, take all that are queued, nap
`BATCH_S`), so the boards' processes do not share the two cores with a recorder that wakes
up for every frame; the time stamps are the bus's, so the log loses nothing by it. What is
still queued when it stops goes into the log too, and frames the kernel dropped before the
recorder read them (a full socket buffer) are counted and warned of.

Each batch goes to its log in one unbuffered write. A write that fails (the disk is full,
ENOSPC, or any other OSError) stops the recording for good: the log is cut back to the end
of the last batch written whole, so that what was recorded stays a readable candump log,
`failure` says what happened, and `on_failure` is called (`escooter run` stops the ride
then). Closing never raises for the disk.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import can
import cantools.database
from cantools.database.namedsignalvalue import NamedSignalValue

import can_db
from can_db.bus_load import frame_bits_worst_case
from can_db.codec import Codec
from can_db.frames import FrameError
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import BusOpenError, BusSpec, open_bus
from firmware.runtime.can_errors import candump_id
from firmware.runtime.node import nonblocking_receiver

log = logging.getLogger(__name__)

LOG_CHANNELS = {VEHICLE: "vcan0", IO: "vcan1"}  # the channel names the logs carry
POLL_S = 0.05  # the longest wait for a frame before looking at the stop flag
# The nap between batches: ~70 frames at lock-step's fastest, well inside a socket's
# receive buffer (4 MiB on the fallback, ~200 kB or ~250 frames on SocketCAN).
BATCH_S = 0.005
CLOSE_DRAIN_S = 5.0  # at most, to read what the recorder had not read yet when it stops


def open_log(path: Path) -> BinaryIO:
    """A log file, unbuffered: a batch is one write, all of it on disk or a failure."""
    return open(path, "wb", buffering=0)  # noqa: SIM115 - closed in Recorder.close()


LogOpener = Callable[[Path], BinaryIO]


@dataclass(frozen=True)
class RecorderFailure:
    """The write that stopped the recording."""

    path: Path
    error: OSError
    kept_frames: int  # frames in that log, all readable
    last_timestamp: float | None  # of the last frame kept in any log

    @property
    def disk_full(self) -> bool:
        return self.error.errno == errno.ENOSPC

    def __str__(self) -> str:
        reason = self.error.strerror or str(self.error)
        upto = "" if self.last_timestamp is None else f" (up to {self.last_timestamp:.6f})"
        what = "the disk is full" if self.disk_full else "the log cannot be written"
        return (
            f"{what}: writing {self.path} failed ({reason}); the recording stopped there and "
            f"{self.path.name} keeps the {self.kept_frames} frame(s) before it{upto}, readable; "
            "free some space (or pass another --log-dir) and run again"
        )


def read_log(path: Path, codec: Codec) -> list[tuple[float, str, dict[str, float]]]:
    """A recorder's log decoded with `codec`: (time stamp, message name, signals) for each
    frame the database defines, in the log's order. python-can's `CanutilsLogReader` reads
    the candump ``-L`` lines. A frame with a known ID that does not decode (the wrong
    length: fuzz, a hostile sender) is left out, as the boards drop it, and counted in the
    log at DEBUG."""
    frames = []
    malformed = 0
    for msg in can.CanutilsLogReader(path):
        try:
            decoded = codec.decode(msg)
        except FrameError:
            malformed += 1
            continue
        if decoded is not None:
            frames.append((msg.timestamp, decoded[0], dict(decoded[1])))
    if malformed:
        log.debug("%s: %d malformed frames left out", path, malformed)
    return frames


def candump_line(msg: can.Message, channel: str) -> str:
    """One frame as ``candump -L`` writes it: ``(1700000000.123456) vcan0 110#0011223344``.

    (python-can's `CanutilsLogWriter` appends a direction flag, `` R``/`` T``, that
    candump itself never writes, and writes every error frame as ``20000080#``, its
    classes and data gone; this keeps to candump's own format: an error frame is its ID
    with ``CAN_ERR_FLAG``, ``20000040#...`` for a bus-off, and its data.)
    """
    if msg.is_error_frame:
        ident = f"{candump_id(msg):08X}"
    elif msg.is_extended_id:
        ident = f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        payload = "R"
    elif msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        payload = f"#{flags:X}{msg.data.hex().upper()}"
    else:
        payload = msg.data.hex().upper()
    return f"({msg.timestamp:.6f}) {channel} {ident}#{payload}\n"


@dataclass
class Recording:
    """What the recorder counted, per bus role."""

    frames: Counter[str] = field(default_factory=Counter)
    unknown: Counter[str] = field(default_factory=Counter)  # role → frames of no DBC
    vehicle_bits: int = 0
    first: dict[str, float] = field(default_factory=dict)
    last: dict[str, float] = field(default_factory=dict)
    torque_cmd_times: list[float] = field(default_factory=list)
    # role → frames the kernel dropped before the recorder read them (a full socket buffer;
    # only where the interface says, as the loopback fallback does)
    dropped: Counter[str] = field(default_factory=Counter)
    # (time stamp, EMCY message, error code) of every emergency frame, in order, as it
    # claims; and the frames themselves, whose MACs decide which a board sent
    # (`escooter.emergencies`, after the ride: a flood of forgeries costs the ride nothing).
    emergencies: list[tuple[float, str, str]] = field(default_factory=list)
    emergency_frames: list[can.Message] = field(default_factory=list)
    # role → error frames seen (in the log with their classes, never taken for a message)
    error_frames: Counter[str] = field(default_factory=Counter)


CLEARS = ("NO_ERROR", "BUS_OFF_RECOVERED")  # a board saying its fault is gone
# An emergency frame that does not decode to a code of the DBC: no board sends one (a
# fuzzer's, noise), so it says nothing of a board.
UNDECODABLE = "UNDECODABLE"
# Not a stop: the hot-standby master took over, or a board reports an attack it refused
# (frames failing their MAC, an NMT command while balancing), and the ride goes on.
NOT_A_STOP = (*CLEARS, "TAKEOVER", "INTRUSION", "NMT_REFUSED", UNDECODABLE)


def latched_faults(emergencies: list[tuple[float, str, str]]) -> dict[str, str]:
    """EMCY message → the fault its last word reported, for every board whose last EMCY
    was a fault never cleared: a board that stopped the ride (a safety stop). A fault the
    board cleared again (a stall of a few periods on a loaded machine: TORQUE_CMD_TIMEOUT,
    then NO_ERROR when the commands are back) is in `emergencies` but stopped nothing."""
    latched: dict[str, str] = {}
    for _, sender, code in emergencies:
        if code in CLEARS:
            latched.pop(sender, None)
        elif code not in NOT_A_STOP:
            latched[sender] = code
    return latched


class Recorder:
    """A thread per bus writing candump ``-L`` logs (channel vcan0 / vcan1) and counting.

    Where one SPEC carries both roles, one thread reads it and files each frame by the
    database that defines its ID.
    """

    def __init__(
        self,
        specs: Mapping[str, BusSpec],
        log_dir: Path,
        opener: LogOpener = open_log,
        on_failure: Callable[[RecorderFailure], None] | None = None,
    ) -> None:
        self._dbs = {VEHICLE: can_db.load_vehicle(), IO: can_db.load_io()}
        self._by_id = {role: {m.frame_id: m for m in db.messages} for role, db in self._dbs.items()}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.recording = Recording()
        self.failure: RecorderFailure | None = None
        self._on_failure = on_failure
        self.paths = {role: log_dir / f"{role}.log" for role in (VEHICLE, IO)}
        self._writers: dict[str, BinaryIO] = {}
        self._kept_bytes: Counter[str] = Counter()  # of whole batches, per log
        self._kept_frames: Counter[str] = Counter()
        self._last_kept: float | None = None
        self._buses: list[can.BusABC] = []
        try:
            for role, path in self.paths.items():
                self._writers[role] = opener(path)
        except OSError:
            self.close()
            raise
        groups: dict[str, list[str]] = {}
        for role in (VEHICLE, IO):
            groups.setdefault(str(specs[role]), []).append(role)
        try:
            for roles in groups.values():
                self._buses.append(open_bus(specs[roles[0]], roles[0]))
        except BusOpenError:
            self.close()
            raise
        self._roles = [tuple(roles) for roles in groups.values()]
        self._threads = [
            threading.Thread(
                target=self._read, args=(bus, roles), name=f"recorder-{'+'.join(roles)}"
            )
            for bus, roles in zip(self._buses, self._roles, strict=True)
        ]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def _role_of(self, msg: can.Message, roles: tuple[str, ...]) -> str:
        if len(roles) == 1 or msg.is_error_frame:
            return roles[0]
        for role in roles:
            if msg.arbitration_id in self._by_id[role]:
                return role
        return roles[0]

    def _read(self, bus: can.BusABC, roles: tuple[str, ...]) -> None:
        # Batched: wait for a frame, take all that are queued, then sleep a little. The
        # time stamps are the bus's (the sender's on the fallback, the kernel's on
        # SocketCAN), so the log loses nothing, while the boards' processes do not share
        # the two cores with a recorder that wakes up for every frame.
        take = nonblocking_receiver(bus)
        while not self._stop.is_set():
            batch: list[can.Message] = []
            try:
                msg = bus.recv(POLL_S)
                while msg is not None:
                    batch.append(msg)
                    msg = take()
            except (can.CanError, OSError) as error:
                self._file(batch, roles)
                log.warning("recorder: reading %s failed: %s", bus.channel_info, error)
                return
            self._file(batch, roles)
            self._stop.wait(BATCH_S)

    def _file(self, msgs: list[can.Message], roles: tuple[str, ...]) -> None:
        rec = self.recording
        with self._lock:
            lines: dict[str, list[str]] = {}
            for msg in msgs:
                role = self._role_of(msg, roles)
                lines.setdefault(role, []).append(candump_line(msg, LOG_CHANNELS[role]))
                rec.first.setdefault(role, msg.timestamp)
                rec.last[role] = msg.timestamp
                if msg.is_error_frame:  # its ID holds error classes, no message's ID
                    rec.error_frames[role] += 1
                    continue
                message = self._by_id[role].get(msg.arbitration_id)
                if message is None:
                    rec.unknown[role] += 1
                    continue
                rec.frames[message.name] += 1
                if role == VEHICLE:
                    rec.vehicle_bits += frame_bits_worst_case(msg.dlc, msg.is_extended_id)
                if message.name == "TORQUE_CMD":
                    rec.torque_cmd_times.append(msg.timestamp)
                elif message.name.startswith("EMCY_"):
                    code = self._emergency_code(message, msg)
                    rec.emergencies.append((msg.timestamp, message.name, code))
                    rec.emergency_frames.append(msg)
            for role, batch in lines.items():
                self._write(role, batch, msgs[-1].timestamp)

    @staticmethod
    def _emergency_code(message: cantools.database.Message, msg: can.Message) -> str:
        try:
            code = message.decode(bytes(msg.data), decode_choices=True)["ERROR_CODE"]
        except (cantools.database.DecodeError, KeyError, ValueError):
            return UNDECODABLE
        return str(code) if isinstance(code, NamedSignalValue) else UNDECODABLE

    def _write(self, role: str, lines: list[str], last_timestamp: float) -> None:
        """One batch into its log, whole; the first failure stops every log."""
        if self.failure is not None:
            return
        data = memoryview("".join(lines).encode("ascii"))
        writer = self._writers[role]
        try:
            while data:
                written = writer.write(data)
                data = data[written or 0 :]
        except OSError as error:
            # Cut the log back to its last whole batch: a half line would make the rest
            # unreadable to candump-format readers.
            with contextlib.suppress(OSError):
                writer.truncate(self._kept_bytes[role])
            self.failure = RecorderFailure(
                self.paths[role], error, self._kept_frames[role], self._last_kept
            )
            if self._on_failure is None:
                log.error("recorder: %s", self.failure)
            else:  # the caller says it, once, with what it did about it
                log.info("recorder: %s", self.failure)
                self._on_failure(self.failure)
            return
        self._kept_bytes[role] += sum(map(len, lines))  # ASCII: a character is a byte
        self._kept_frames[role] += len(lines)
        self._last_kept = last_timestamp

    def close(self) -> None:
        """Stop the threads, shut the buses down, flush the logs; safe to call twice."""
        self._stop.set()
        for thread in getattr(self, "_threads", []):
            if thread.is_alive():
                thread.join(2.0)
        # What is still queued was on the bus before the nodes stopped: it goes in the log.
        for bus, roles in zip(self._buses, getattr(self, "_roles", []), strict=False):
            with contextlib.suppress(can.CanError, OSError):
                deadline = time.monotonic() + CLOSE_DRAIN_S
                while time.monotonic() < deadline and (msg := bus.recv(0)) is not None:
                    self._file([msg], roles)
            drops = getattr(bus, "kernel_drops", lambda: None)()
            if drops:
                self.recording.dropped["+".join(roles)] += drops
                log.warning(
                    "recorder: the kernel dropped %d frame(s) on %s before the recorder read "
                    "them (its receive buffer was full): %s is incomplete",
                    drops,
                    bus.channel_info,
                    " and ".join(str(self.paths[role]) for role in roles),
                )
        for bus in self._buses:
            with contextlib.suppress(can.CanError, OSError):
                bus.shutdown()
        self._buses = []
        for writer in self._writers.values():
            with contextlib.suppress(OSError):  # nothing is buffered: nothing is lost here
                writer.close()
