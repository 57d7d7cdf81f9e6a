"""The bus recorder of `escooter run`: both buses into candump ``-L`` logs, counted.

A thread per bus reads in batches (wait for a frame, take all that are queued, nap
`BATCH_S`), so the boards' processes do not share the two cores with a recorder that wakes
up for every frame; the time stamps are the bus's, so the log loses nothing by it. What is
still queued when it stops goes into the log too, and frames the kernel dropped before the
recorder read them (a full socket buffer) are counted and warned of.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import can

import can_db
from can_db.bus_load import frame_bits_worst_case
from can_db.codec import Codec
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import BusOpenError, BusSpec, open_bus
from firmware.runtime.node import nonblocking_receiver

log = logging.getLogger(__name__)

LOG_CHANNELS = {VEHICLE: "vcan0", IO: "vcan1"}  # the channel names the logs carry
POLL_S = 0.05  # the longest wait for a frame before looking at the stop flag
# The nap between batches: ~70 frames at lock-step's fastest, well inside a socket's
# receive buffer (4 MiB on the fallback, ~200 kB or ~250 frames on SocketCAN).
BATCH_S = 0.005
CLOSE_DRAIN_S = 5.0  # at most, to read what the recorder had not read yet when it stops


CAN_ERR_FLAG = 0x20000000


def read_log(path: Path, codec: Codec) -> list[tuple[float, str, dict[str, float]]]:
    """A recorder's log decoded with `codec`: (time stamp, message name, signals) for each
    frame the database defines, in the log's order. python-can's `CanutilsLogReader` reads
    the candump ``-L`` lines."""
    frames = []
    for msg in can.CanutilsLogReader(path):
        decoded = codec.decode(msg)
        if decoded is not None:
            frames.append((msg.timestamp, decoded[0], dict(decoded[1])))
    return frames


def candump_line(msg: can.Message, channel: str) -> str:
    """One frame as ``candump -L`` writes it: ``(1700000000.123456) vcan0 110#0011223344``.

    (python-can's `CanutilsLogWriter` appends a direction flag, `` R``/`` T``, that
    candump itself never writes; this keeps to candump's own format.)
    """
    if msg.is_error_frame:
        ident = f"{CAN_ERR_FLAG:08X}"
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


class Recorder:
    """A thread per bus writing candump ``-L`` logs (channel vcan0 / vcan1) and counting.

    Where one SPEC carries both roles, one thread reads it and files each frame by the
    database that defines its ID.
    """

    def __init__(self, specs: Mapping[str, BusSpec], log_dir: Path) -> None:
        self._dbs = {VEHICLE: can_db.load_vehicle(), IO: can_db.load_io()}
        self._by_id = {role: {m.frame_id: m for m in db.messages} for role, db in self._dbs.items()}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.recording = Recording()
        self.paths = {role: log_dir / f"{role}.log" for role in (VEHICLE, IO)}
        self._writers: dict[str, TextIO] = {
            role: open(path, "w", buffering=1 << 16)  # noqa: SIM115 - closed in close()
            for role, path in self.paths.items()
        }
        self._buses: list[can.BusABC] = []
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
        if len(roles) == 1:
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
            for msg in msgs:
                role = self._role_of(msg, roles)
                message = self._by_id[role].get(msg.arbitration_id)
                self._writers[role].write(candump_line(msg, LOG_CHANNELS[role]))
                rec.first.setdefault(role, msg.timestamp)
                rec.last[role] = msg.timestamp
                if message is None:
                    rec.unknown[role] += 1
                    continue
                rec.frames[message.name] += 1
                if role == VEHICLE and not msg.is_error_frame:
                    rec.vehicle_bits += frame_bits_worst_case(msg.dlc, msg.is_extended_id)
                if message.name == "TORQUE_CMD":
                    rec.torque_cmd_times.append(msg.timestamp)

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
            writer.close()
