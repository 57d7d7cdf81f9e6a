"""An SLCAN (LAWICEL) USB-CAN adapter emulated on a pseudo-terminal, bridged to a python-can bus.

The host opens `SlcanPty.device` (``/dev/pts/N``) exactly as it opens a CANable or a CANUSB,
e.g. ``can.Bus(interface="slcan", channel=pty.device, bitrate=1_000_000)`` (python-can's
``slcan`` needs pyserial). Frames it transmits go to `backend`; frames seen on `backend` are
written to the host, but only while the channel is open. `backend` stays the caller's: it is
never shut down here.

Commands (ASCII, each ends with ``\\r``; ``OK`` is ``\\r``, ``BELL`` is ``\\a``):

=============  ======================================  ================================
command        meaning                                 answer
=============  ======================================  ================================
``Sn``         bitrate n=0..8: 10k 20k 50k 100k 125k   OK while closed, else BELL
               250k 500k 800k 1M; 9=83.3k (python-can
               asks S7 for "750k")
``sXXYY``      SJA1000 BTR0/BTR1 (custom bitrate)      OK while closed, else BELL
``O`` / ``L``  open / open listen-only                 OK if closed and a bitrate is set
``C``          close (also when closed, as CANable)    OK
``tIIILDD..``  send standard frame, L=0..8 bytes       ``z\\r`` if open, else BELL
``TIIIIIIIIL``  send extended frame (+ data)            ``Z\\r`` if open, else BELL
``rIIIL``      send standard remote frame              ``z\\r``
``RIIIIIIIIL``  send extended remote frame              ``Z\\r``
``F``          status flags (read clears them)         ``Fxx\\r`` if open, else BELL
``V`` / ``v``  hardware+software / software version    ``Vhhss\\r`` / ``vss\\r``
``N``          serial number                           ``Nxxxx\\r``
``Zn``         timestamps off/on (4 hex digits, ms)    OK while closed
``Mxxxxxxxx``  acceptance code / mask (accepted,       OK
``mxxxxxxxx``  not applied)
(empty line)   python-can sends it for "no FD rate"    OK
anything else  (incl. CAN FD ``d D b B Y``)            BELL
=============  ======================================  ================================

Frames to the host use the same ``t``/``T``/``r``/``R`` lines. F flags (LAWICEL): 0x01 RX
FIFO full, 0x04 error warning, 0x08 data overrun, 0x20 error passive, 0x80 bus error.

Faults:

- `unplug` hangs the pty up, so the host's next read or write fails as with a pulled USB
  adapter, and removes ``link``; `replug` is the adapter plugged in again: a new adapter on
  the same backend, on a new pty (the device name may differ, as /dev/ttyACM0 may come back
  as /dev/ttyACM1) with ``link`` pointing at it again, as udev's /dev/serial/by-id names
  do. A host that opens ``link`` finds it again; one holding the old device name does not.
- ``no_ack`` (or a `bus_bitrate` other than the one set with ``S``): host frames vanish
  unacknowledged (answered ``z`` but not forwarded), ``F`` says 0xA4 (a board alone on
  the bus).
- ``bus_off``: the controller has left the bus: host frames are refused (BELL), backend
  frames are not written, ``F`` says 0xA4; clearing it is the controller's restart.
- A host that does not read makes the pty fill up: frames to it are then dropped (overrun).

What the host learns of these depends on its driver. python-can's ``slcan`` (4.6) never
sends ``F`` and reads every answer line but frames as nothing (``z``, BELL alike), so no
ACK and bus-off reach it as silence only (its heartbeat consumers and watchdogs notice);
an unplug reaches it as `can.CanOperationError` from recv and send. LAWICEL has no error
frame line, nor does python-can's ``slcan`` parse one: error frames on the backend cannot
be passed on and are counted (``dropped_unsupported``).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

import can

BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000, 83_300)
OK, BELL = b"\r", b"\a"
FLAG_RX_FULL, FLAG_WARNING, FLAG_OVERRUN = 0x01, 0x04, 0x08
FLAG_PASSIVE, FLAG_BUS_ERROR = 0x20, 0x80
NO_ACK_FLAGS = FLAG_WARNING | FLAG_PASSIVE | FLAG_BUS_ERROR
_WRITE_WAIT_S = 0.2  # how long the rest of a half-written line may wait for the host


@dataclass
class SlcanStats:
    """Frame counters of one emulated adapter, each bumped just after its send or write."""

    to_backend: int = 0  # host frames forwarded to the backend bus
    to_host: int = 0  # backend frames written to the pty
    refused: int = 0  # commands answered with BELL (e.g. a frame while closed)
    dropped_closed: int = 0  # backend frames while closed (or on another bitrate)
    dropped_no_ack: int = 0  # host frames lost to the no-ACK fault or a bitrate mismatch
    dropped_overrun: int = 0  # lines lost because the host did not read the pty
    dropped_unsupported: int = 0  # backend frames LAWICEL cannot carry (FD, error frames)
    dropped_bus_off: int = 0  # host and backend frames while the controller is bus-off


def format_frame(msg: can.Message, timestamp_ms: int | None = None) -> bytes:
    """One classic frame as a LAWICEL line, e.g. ``t1230\\r`` or ``T0000012A2BEEF\\r``."""
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    stamp = "" if timestamp_ms is None else f"{timestamp_ms % 60_000:04X}"
    return (head + data + stamp).encode() + OK


def parse_frame(line: str) -> can.Message:
    """A ``t``/``T``/``r``/``R`` command as a message; ValueError when malformed."""
    extended, remote = line[0] in "TR", line[0] in "rR"
    n_id = 8 if extended else 3
    if len(line) < 2 + n_id:
        raise ValueError(f"short frame {line!r}")
    arbitration_id, dlc = int(line[1 : 1 + n_id], 16), int(line[1 + n_id])
    data = b"" if remote else bytes.fromhex(line[2 + n_id :])
    if dlc > 8 or (not remote and len(data) != dlc) or (remote and len(line) != 2 + n_id):
        raise ValueError(f"bad frame {line!r}")
    if arbitration_id >= (1 << 29 if extended else 1 << 11):
        raise ValueError(f"bad id in {line!r}")
    return can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=dlc,
        data=data,
    )


class SlcanPty:
    """An emulated SLCAN adapter: use as ``with SlcanPty(backend) as pty: ... pty.device``.

    :param backend: the bus the adapter's CAN side is wired to; never shut down here.
    :param bus_bitrate: the backend's bitrate; None: whatever ``S`` sets talks to it.
    :param link: a path made a symlink to ``device`` while the adapter is plugged in (an
        existing symlink there is replaced; anything else there is refused).
    """

    def __init__(
        self,
        backend: can.BusABC,
        *,
        bus_bitrate: int | None = None,
        version: str = "1013",
        serial_number: str = "ES01",
        link: str | os.PathLike[str] | None = None,
    ) -> None:
        self.backend = backend
        self.bus_bitrate = bus_bitrate
        self.version, self.serial_number = version, serial_number
        self.link = None if link is None else Path(link)
        if self.link is not None and self.link.exists() and not self.link.is_symlink():
            raise FileExistsError(
                f"SLCAN link {self.link} exists and is no symlink: give a free path for it"
            )
        self.stats = SlcanStats()
        self.bitrate: int | None = None
        self.is_open = self.listen_only = self.timestamps = self.no_ack = False
        self.bus_off = False
        self.unplugged = False
        self._flags = 0
        self._lock = threading.Lock()  # the master fd, its writes and the flags
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR->NL: a byte pipe like a USB CDC port
        os.set_blocking(self._master, False)
        self.device = os.ttyname(self._slave)
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.device)
            tmp.replace(self.link)  # atomic: a host never sees the link missing or half made
        self._wake_r, self._wake_w = os.pipe()
        self._threads = [
            threading.Thread(target=self._host_loop, name="slcan-host", daemon=True),
            threading.Thread(target=self._backend_loop, name="slcan-backend", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def __enter__(self) -> SlcanPty:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def unplug(self) -> None:
        """Pull the adapter: the pty hangs up, ``device`` disappears once the host closes,
        ``link`` at once."""
        self.unplugged = True
        self.close()

    def replug(self) -> SlcanPty:
        """Plug the adapter in again (unplugging this one first if it is not yet): a new
        adapter, closed and without a bitrate as after power-up, on the same backend and
        ``link``; its ``device`` is a new pty."""
        if not self.unplugged:
            self.unplug()
        return SlcanPty(
            self.backend,
            bus_bitrate=self.bus_bitrate,
            version=self.version,
            serial_number=self.serial_number,
            link=self.link,
        )

    def close(self) -> None:
        """Remove ``link``, stop both threads and close the pty (the host sees a hang-up)."""
        if self._stop.is_set():
            return
        if self.link is not None:
            with contextlib.suppress(OSError):  # gone, or no longer ours (a replug's)
                if os.readlink(self.link) == self.device:
                    self.link.unlink()
        self._stop.set()
        os.write(self._wake_w, b"x")
        for thread in self._threads:
            thread.join(timeout=2)
        with self._lock:
            for fd in (self._master, self._slave, self._wake_r, self._wake_w):
                os.close(fd)
            self._master = -1

    # -- the two directions -------------------------------------------------------------
    def _host_loop(self) -> None:
        pending = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master, self._wake_r], [], [])
            if self._master not in ready:
                continue
            try:
                pending += os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:  # EIO: no slave fd open (cannot happen while we hold one)
                time.sleep(0.01)
                continue
            *lines, pending = pending.replace(b"\n", b"").split(b"\r")
            for line in lines:
                self._write(self._command(line.decode("ascii", "replace")))

    def _backend_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.backend.recv(timeout=0.05)
            except can.CanError:  # the backend was shut down under us
                return
            if msg is None:
                continue
            if msg.is_fd or msg.is_error_frame:
                self.stats.dropped_unsupported += 1
            elif self.bus_off:
                self.stats.dropped_bus_off += 1
            elif not self.is_open or self._bitrate_mismatch():
                self.stats.dropped_closed += 1
            else:
                stamp = int(time.monotonic() * 1000) if self.timestamps else None
                if self._write(format_frame(msg, stamp)):
                    self.stats.to_host += 1

    def _bitrate_mismatch(self) -> bool:
        return self.bus_bitrate is not None and self.bitrate != self.bus_bitrate

    def _write(self, data: bytes) -> bool:
        """Write one line to the host; drop it (overrun) if the pty is full, as a FIFO does."""
        with self._lock:
            view = memoryview(data)
            deadline = time.monotonic() + _WRITE_WAIT_S
            while view and self._master >= 0:
                try:
                    view = view[os.write(self._master, view) :]
                except BlockingIOError:
                    # Full: drop a line not yet begun; finish one begun, or the host
                    # would see a torn line.
                    if len(view) == len(data) or time.monotonic() > deadline:
                        break
                    select.select([], [self._master], [], 0.01)
                except OSError:
                    break
            if view:
                self.stats.dropped_overrun += 1
                self._flags |= FLAG_OVERRUN | FLAG_RX_FULL
            return not view

    # -- the command interpreter ----------------------------------------------------------
    def _command(self, line: str) -> bytes:
        reply = self._answer(line)
        if reply == BELL:
            self.stats.refused += 1
        return reply

    def _answer(self, line: str) -> bytes:
        cmd, arg = line[:1], line[1:]
        if cmd == "":
            return OK
        if cmd in "tTrR":
            if not self.is_open or self.listen_only:
                return BELL
            try:
                msg = parse_frame(line)
            except ValueError:
                return BELL
            if self.bus_off:
                self.stats.dropped_bus_off += 1
                return BELL  # a bus-off controller takes nothing to send
            if self.no_ack or self._bitrate_mismatch():
                self.stats.dropped_no_ack += 1
                with self._lock:
                    self._flags |= NO_ACK_FLAGS
            else:
                try:
                    self.backend.send(msg)
                except can.CanError:  # e.g. the backend's TX queue is full
                    return BELL
                self.stats.to_backend += 1
            return (b"Z" if msg.is_extended_id else b"z") + OK
        if cmd == "S" and not self.is_open and arg.isdigit() and int(arg) < len(BITRATES):
            self.bitrate = BITRATES[int(arg)]
            return OK
        if cmd == "s" and not self.is_open and len(arg) == 4:
            self.bitrate = -int(arg, 16)  # custom BTR: never matches a bus_bitrate
            return OK
        if cmd in "OL" and not arg and not self.is_open and self.bitrate is not None:
            self.is_open, self.listen_only = True, cmd == "L"
            return OK
        if cmd == "C" and not arg:  # python-can sends C first, to a closed channel
            self.is_open = False
            return OK
        if cmd == "F" and self.is_open:
            with self._lock:
                flags = self._flags | (NO_ACK_FLAGS if self.no_ack or self.bus_off else 0)
                self._flags = 0
            return f"F{flags:02X}".encode() + OK
        if cmd == "V":
            return f"V{self.version}".encode() + OK
        if cmd == "v":
            return f"v{self.version[2:]}".encode() + OK
        if cmd == "N":
            return f"N{self.serial_number}".encode() + OK
        if cmd == "Z" and arg in ("0", "1") and not self.is_open:
            self.timestamps = arg == "1"
            return OK
        if cmd in "Mm" and len(arg) == 8:
            return OK
        return BELL
