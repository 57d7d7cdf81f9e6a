"""A CAN bus between processes of one host: UDP multicast pinned to the loopback interface.

This is the fallback for machines without SocketCAN (WSL2, containers, CI kernels built
without ``CONFIG_CAN``). python-can's own ``udp_multicast`` interface is close, but its
defaults (``hop_limit=1``, the kernel's choice of outgoing interface) put every frame on
the LAN, and a sender hears its own frames back. This bus:

- sends with TTL 0 through ``127.0.0.1`` (``IP_MULTICAST_IF``) and joins its group on
  ``127.0.0.1`` only, so no frame can leave the host; options that would change that are
  refused with a ``ValueError``;
- drops the multicast echo of its own frames, as a CAN controller does (unless
  ``receive_own_messages=True``), and drops datagrams that do not come from 127.0.0.0/8;
- applies `set_filters` in the kernel, as a CAN controller's acceptance filters (or
  SocketCAN's ``CAN_RAW_FILTER``) do: a classic BPF program on the socket
  (``SO_ATTACH_FILTER``, Linux) drops the frames no filter accepts, and the echo of the
  bus's own frames, before they wake the process. Every process on a bus receives every
  datagram of its group, and waking up for a frame costs a Python process more than
  handling it; elsewhere the filters apply in Python;
- uses a 4 MiB receive buffer (best effort) so a receiver that falls behind a burst
  loses fewer frames;
- carries the frames a node sends at one moment in one datagram (`send_burst`, up to
  `MAX_BURST_FRAMES`), as a CAN controller puts its transmit FIFO on the wire back to back.
  A receiver is then woken once for them, not once per frame (each wake-up of a Python
  process costs it more than the frames it reads); every frame is still received, filtered
  and timestamped on its own.

Error frames: this bus has no CAN controller, so an error frame that comes over the wire
is a frame another process sent, not the state of this bus's controller (on a real bus no
node can send one: a controller's driver makes them for its own host). It is handed over
as a received frame (``is_error_frame``, its class bits in the ID) that `own_error_frame`
says is not this bus's own. The controller's own faults are injected on the bus object
(`set_bus_off`): its error frames come out of this object's receive, and only those are
its own (`firmware.runtime.bus.error_frame_is_own` asks).

Semantics that still differ from CAN: no arbitration, and frames can be lost when a
receiver falls behind (counted nowhere but in the gaps). Each group+port pair is one bus;
give each parallel test run its own port.

Registered as the python-can interface ``loopback`` (entry point ``can.interface``), so
``can.Bus(interface="loopback", channel="239.74.67.1")`` and
``python -m can.logger -i loopback -c 239.74.67.1 --port=43110`` work once the package
is installed. ``python -m firmware.runtime.loopback GROUP --port PORT`` dumps a bus in
``candump -L`` format without needing the registration.
"""

from __future__ import annotations

import argparse
import ctypes
import ipaddress
import logging
import os
import select
import socket
import struct
import time
import weakref
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can
from can import BusABC, CanProtocol, Message

from firmware.runtime.can_errors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, candump_id
from firmware.runtime.loopback_wire import (
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    FLAGS_AT,
    FORMAT_VERSION,
    HEADER,
    ID_AT,
    LENGTH_AT,
    MAX_BURST_FRAMES,
    kernel_filter,
)

log = logging.getLogger(__name__)

#: Default groups and ports of the two buses. 239.0.0.0/8 is administratively scoped:
#: even a misconfigured router must not forward it, a second line of defence after TTL 0.
VEHICLE_GROUP = "239.74.67.1"
IO_GROUP = "239.74.67.2"
DEFAULT_PORTS: dict[str, int] = {VEHICLE_GROUP: 43110, IO_GROUP: 43111}
DEFAULT_PORT = DEFAULT_PORTS[VEHICLE_GROUP]

LOOPBACK_ADDRESS = "127.0.0.1"
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
_PROC_NET_UDP = "/proc/net/udp"
_MAX_DATAGRAM = 2048  # a burst of 8 CAN FD frames is 704 bytes here; anything larger is not ours
_SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)  # Linux's value
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
_PEEK = _DONTWAIT | socket.MSG_PEEK


@dataclass
class LoopbackStats:
    """Frame counters of one bus instance (for run statistics and tests)."""

    sent: int = 0
    received: int = 0
    dropped_own: int = 0  # multicast echo of our own frames that reached Python
    dropped_foreign: int = 0  # datagrams from outside 127.0.0.0/8 (should never happen)
    malformed: int = 0  # datagrams on our group+port that are not our frames
    dropped_injected: int = 0  # lost on purpose (`drop_every`)
    remote_error_frames: int = 0  # error frames other senders put on the bus
    dropped_bus_off: int = 0  # frames neither sent nor received while `set_bus_off`


def free_ports(count: int = 1) -> tuple[int, ...]:
    """`count` distinct UDP ports free on 127.0.0.1 now: a private bus per test or benchmark
    run, so that parallel runs never hear each other. (Free when asked; a port may be taken
    again before it is bound, which on loopback only ever costs a retry.)"""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for s in socks:
            s.bind((LOOPBACK_ADDRESS, 0))  # all held at once: the ports are distinct
        return tuple(s.getsockname()[1] for s in socks)
    finally:
        for s in socks:
            s.close()


def _check_group(channel: str) -> ipaddress.IPv4Address:
    try:
        group = ipaddress.ip_address(channel)
    except ValueError:
        raise ValueError(
            f"loopback bus channel {channel!r} is not an IP address; "
            f"give an IPv4 multicast group in 239.0.0.0/8, e.g. {VEHICLE_GROUP}"
        ) from None
    if not isinstance(group, ipaddress.IPv4Address) or group not in ipaddress.ip_network(
        "239.0.0.0/8"
    ):
        raise ValueError(
            f"loopback bus channel {channel!r} is not an administratively scoped IPv4 "
            f"multicast group; give one in 239.0.0.0/8, e.g. {VEHICLE_GROUP}"
        )
    return group


def _check_pinned_to_loopback(interface: str, ttl: int) -> None:
    """Refuse any setting that could send a frame off this host."""
    if interface != LOOPBACK_ADDRESS:
        raise ValueError(
            f"loopback bus option multicast_interface={interface!r} is refused: this bus only "
            f"runs on {LOOPBACK_ADDRESS} so that no frame leaves the host"
        )
    if ttl != 0:
        raise ValueError(
            f"loopback bus option ttl/hop_limit={ttl!r} is refused: it must be 0 so that "
            "no frame leaves the host"
        )


class LoopbackMulticastBus(BusABC):
    """python-can bus over UDP multicast on 127.0.0.1 (interface name ``loopback``).

    :param channel: the bus's multicast group, in 239.0.0.0/8.
    :param port: UDP port; defaults to 43110 for the vehicle group, 43111 for the io
        group, 43110 for any other group.
    :param receive_own_messages: deliver our own frames back (``is_rx=False``).
    :param multicast_interface: must be 127.0.0.1; there only to refuse others loudly.
    :param ttl: must be 0; ``hop_limit`` (python-can's udp_multicast name) is an alias.
    :param can_filters: see :meth:`can.BusABC.set_filters` (applied in the kernel on
        Linux, else in Python).
    """

    def __init__(
        self,
        channel: str = VEHICLE_GROUP,
        port: int | None = None,
        receive_own_messages: bool = False,
        multicast_interface: str = LOOPBACK_ADDRESS,
        ttl: int = 0,
        can_filters: can.typechecking.CanFilters | None = None,
        drop_every: int = 0,
        **kwargs: Any,
    ) -> None:
        """`drop_every=N` (N > 0) loses every N-th frame received: fault injection, so that
        tests can show what a lost frame does (the multicast fallback does lose frames
        when a receiver falls behind a burst)."""
        ttl = kwargs.pop("hop_limit", ttl)
        if not isinstance(drop_every, int) or drop_every < 0:
            raise ValueError(f"loopback bus option drop_every={drop_every!r} must be an int >= 0")
        self.drop_every = drop_every
        _check_pinned_to_loopback(multicast_interface, ttl)
        group = _check_group(str(channel))
        port = DEFAULT_PORTS.get(str(group), DEFAULT_PORT) if port is None else int(port)
        if not 0 < port < 65536:
            raise ValueError(f"loopback bus option port={port} is not a UDP port (1-65535)")
        # can.Bus passes generic options through (bitrate from a config file, fd, ...);
        # they mean nothing here, so they are ignored rather than refused.
        kwargs.pop("bitrate", None)
        if kwargs:
            log.debug("loopback bus ignores options %s", sorted(kwargs))

        self.channel = str(group)
        self.port = port
        self.channel_info = f"loopback multicast {group}:{port} on lo"
        self.receive_own_messages = receive_own_messages
        self.stats = LoopbackStats()
        self._received_for_loss = 0
        # Random per instance: two buses in one process (or a restarted process) must not
        # mistake each other's frames for their own echo.
        self.sender_id = int.from_bytes(os.urandom(8), "big")
        self._destination = (str(group), port)
        self._socket = self._open_socket(group, port)
        self._kernel_filtered = False  # set_filters' filters are applied by the kernel
        self._burst: list[Message] = []  # the frames of a burst still to hand out, reversed
        # set_filters' filters as (ID, mask, extended or None), for the frames of a burst.
        self._rx_filters: list[tuple[int, int, bool | None]] | None = None
        self._can_protocol = CanProtocol.CAN_FD
        self._bus_off = False  # `set_bus_off`: the controller has left the bus
        # Error frames this object made (`set_bus_off`), to hand out before the wire's, and
        # the ones handed out, for `own_error_frame` (weak: the node drops them once seen).
        self._own_errors: deque[Message] = deque()
        self._own_error_frames: weakref.WeakSet[Message] = weakref.WeakSet()
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    @staticmethod
    def _open_socket(group: ipaddress.IPv4Address, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # Several processes (boards, plant, a sniffer) share one group and port.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            except OSError as error:  # capped or refused: a smaller buffer still works
                log.debug("could not enlarge the receive buffer: %s", error)
            loopback = socket.inet_aton(LOOPBACK_ADDRESS)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            membership = struct.pack("4s4s", group.packed, loopback)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            try:
                # Bound to the group, a socket hears only that group even when other
                # groups use the same port (Linux, macOS).
                sock.bind((str(group), port))
            except OSError:
                sock.bind(("", port))  # Windows binds to the wildcard address only
        except OSError as error:
            sock.close()
            raise can.CanInitializationError(
                f"could not open the loopback multicast bus {group}:{port}: {error}"
            ) from error
        return sock

    def _frame(self, msg: Message, wire_time: float) -> bytes:
        flags = (
            FLAG_EXTENDED * msg.is_extended_id
            | FLAG_REMOTE * msg.is_remote_frame
            | FLAG_ERROR * msg.is_error_frame
            | FLAG_FD * msg.is_fd
            | FLAG_BRS * msg.bitrate_switch
            | FLAG_ESI * msg.error_state_indicator
        )
        data = bytes(msg.data)
        header = HEADER.pack(
            FORMAT_VERSION,
            flags,
            msg.dlc,
            len(data),
            msg.arbitration_id,
            self.sender_id,
            wire_time,
        )
        return header + data

    def _send_datagram(self, datagram: bytes) -> None:
        try:
            self._socket.sendto(datagram, self._destination)
        except OSError as error:
            raise can.CanOperationError(
                f"could not send on {self.channel_info}: {error}"
            ) from error

    # -- the controller's own state (fault injection) --------------------------------------

    @property
    def bus_off(self) -> bool:
        """True while this bus's controller is bus-off (`set_bus_off`)."""
        return self._bus_off

    def set_bus_off(self, off: bool) -> None:
        """Fault injection: this bus's own controller goes bus-off (True) or is restarted
        (False), as a CAN controller past 255 transmit errors and its driver's restart.

        Each change queues an error frame (``CAN_ERR_BUSOFF``, then ``CAN_ERR_RESTARTED``)
        that this object's next receive hands out before anything from the wire, and that
        `own_error_frame` says is its own. While off, nothing goes out and nothing comes
        in (counted in ``stats.dropped_bus_off``), as a controller off the bus; sends do
        not raise, as SocketCAN's queue takes frames for a while. A node waiting in
        ``select`` sees the frame at its next wake-up (a deadline, a frame, its longest
        wait): nothing on the socket is readable for it.
        """
        off = bool(off)
        if off == self._bus_off:
            return
        self._bus_off = off
        error = Message(
            timestamp=time.time(),
            arbitration_id=CAN_ERR_BUSOFF if off else CAN_ERR_RESTARTED,
            is_extended_id=False,
            is_error_frame=True,
            dlc=8,
            data=bytes(8),
            channel=self.channel,
        )
        self._own_error_frames.add(error)  # before the reader can see it
        self._own_errors.append(error)

    def own_error_frame(self, msg: Message) -> bool:
        """Whether error frame `msg` describes this bus's own controller: only those its
        `set_bus_off` made. An error frame from the wire is another process's frame."""
        return msg in self._own_error_frames

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Put one frame on the bus (``timeout`` is unused: a loopback send never waits)."""
        if self._bus_off:
            self.stats.dropped_bus_off += 1
            return
        self._send_datagram(self._frame(msg, time.time()))
        self.stats.sent += 1

    def send_burst(self, msgs: Sequence[Message]) -> None:
        """Put frames on the bus back to back, in this order, in as few datagrams as
        `MAX_BURST_FRAMES` allows: what `send` of each would do, with one wake-up of each
        receiver instead of one per frame. Raises `can.CanOperationError` when a datagram
        cannot be sent; the frames of the datagrams before it are on the bus."""
        if self._bus_off:
            self.stats.dropped_bus_off += len(msgs)
            return
        wire_time = time.time()
        for start in range(0, len(msgs), MAX_BURST_FRAMES):
            chunk = msgs[start : start + MAX_BURST_FRAMES]
            self._send_datagram(b"".join(self._frame(msg, wire_time) for msg in chunk))
            self.stats.sent += len(chunk)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._own_errors:  # the controller's own, before anything on the wire
                return self._own_errors.popleft(), True
            if self._burst:
                msg = self._next_of_burst()
                if msg is not None:
                    return msg, True  # filtered by `_split`
                continue
            # Try first, wait only when nothing is queued: an event loop that drains the
            # bus after its own select then costs one system call per frame, not two.
            try:
                if not _DONTWAIT and not select.select([self._socket], [], [], 0)[0]:
                    raise BlockingIOError  # no MSG_DONTWAIT (Windows): ask first
                # Peeked: a burst's datagram stays queued, and the descriptor readable, until
                # its last frame has been handed out, so that an event loop that reads one
                # frame per readable `select` (python-can's asyncio Notifier) gets them all.
                datagram, (source, _) = self._socket.recvfrom(_MAX_DATAGRAM, _PEEK)
            except BlockingIOError:  # nothing queued, or another reader of this bus took it
                datagram = None
            if datagram is not None:
                end = len(datagram)
                if end < HEADER.size or HEADER.size + datagram[LENGTH_AT] >= end:
                    self._discard_datagram()  # one frame (or not one of ours)
                    msg = self._decode(datagram, source)
                    if msg is not None and not self._inject_loss():
                        return msg, self._kernel_filtered
                    continue
                frames = self._split(datagram, source)
                if not frames:
                    self._discard_datagram()
                    continue
                frames.reverse()
                self._burst = frames
                continue
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None, False
            select.select([self._socket], [], [], remaining)

    def recv_nowait(self) -> Message | None:
        """What ``recv(0)`` returns, without python-can's generic timeout loop around it (an
        event loop's drain asks once per frame and once more to find the bus empty)."""
        while True:
            msg, filtered = self._recv_internal(0.0)
            if msg is None or filtered or self._matches_filters(msg):
                return msg

    def _discard_datagram(self) -> None:
        # Not contextlib.suppress: this runs once per datagram, and the context manager
        # costs more than the system call.
        try:  # noqa: SIM105
            self._socket.recv(1, _DONTWAIT)  # a datagram leaves whole, read or not
        except BlockingIOError:  # already gone: another reader took it
            pass

    def _next_of_burst(self) -> Message | None:
        """The next frame of the burst being read, or None (lost on purpose); the datagram
        leaves the socket's queue with its last frame."""
        burst = self._burst
        msg = burst.pop()
        if not burst:
            self._discard_datagram()
        return None if self._inject_loss() else msg

    def _split(self, datagram: bytes, source: str) -> list[Message]:
        """The frames of a burst's datagram that pass the filters (the kernel's filter
        looked for one that does), decoded; the others are dropped unread, as the kernel
        drops a single frame that no filter accepts."""
        frames: list[Message] = []
        end = len(datagram)
        at = 0
        while at < end:
            stop = at + HEADER.size + (datagram[at + LENGTH_AT] if at + HEADER.size <= end else 0)
            if stop > end:
                self.stats.malformed += 1
                log.warning(
                    "ignored the end of a burst on %s: %d bytes, not a whole frame",
                    self.channel_info,
                    end - at,
                )
                break
            if self._wanted(datagram, at):
                msg = self._decode(datagram[at:stop], source)
                if msg is not None:
                    frames.append(msg)
            at = stop
        return frames

    def _wanted(self, datagram: bytes, at: int) -> bool:
        """`BusABC._matches_filters` for the frame at `at`, read from its header; error
        frames always pass (see `kernel_filter`)."""
        filters = self._rx_filters
        if filters is None:
            return True
        flags = datagram[at + FLAGS_AT]
        if flags & FLAG_ERROR:
            return True
        ident = int.from_bytes(datagram[at + ID_AT : at + ID_AT + 4], "big")
        extended = bool(flags & FLAG_EXTENDED)
        for can_id, mask, wanted in filters:
            if (wanted is None or wanted == extended) and (ident ^ can_id) & mask == 0:
                return True
        return False

    def _inject_loss(self) -> bool:
        if not self.drop_every:
            return False
        self._received_for_loss += 1
        if self._received_for_loss % self.drop_every:
            return False
        self.stats.dropped_injected += 1
        return True

    def _decode(self, datagram: bytes, source: str) -> Message | None:
        if not source.startswith("127."):
            self.stats.dropped_foreign += 1
            log.warning("dropped a datagram from %s on %s", source, self.channel_info)
            return None
        try:
            if len(datagram) < HEADER.size:
                raise ValueError(f"{len(datagram)} bytes, shorter than a frame header")
            version, flags, dlc, length, arbitration_id, sender, wire_time = HEADER.unpack_from(
                datagram
            )
            if version != FORMAT_VERSION:
                raise ValueError(f"format version {version}, expected {FORMAT_VERSION}")
            if len(datagram) != HEADER.size + length:
                raise ValueError(
                    f"{len(datagram) - HEADER.size} data bytes where the header says {length}"
                )
        except (ValueError, struct.error) as problem:
            self.stats.malformed += 1
            # Logged once: a stray sender on our port would otherwise flood the log.
            level = logging.WARNING if self.stats.malformed == 1 else logging.DEBUG
            log.log(
                level,
                "ignored a datagram that is not a frame on %s (%s); is another program "
                "using port %d?",
                self.channel_info,
                problem,
                self.port,
            )
            return None
        own = sender == self.sender_id
        if own and not self.receive_own_messages:
            self.stats.dropped_own += 1
            return None
        if self._bus_off:  # a controller off the bus hears nothing
            self.stats.dropped_bus_off += 1
            return None
        if flags & FLAG_ERROR and not own:
            self.stats.remote_error_frames += 1
        self.stats.received += 1
        return Message(
            timestamp=wire_time,  # the same for every receiver, as on a real bus
            arbitration_id=arbitration_id,
            is_extended_id=bool(flags & FLAG_EXTENDED),
            is_remote_frame=bool(flags & FLAG_REMOTE),
            is_error_frame=bool(flags & FLAG_ERROR),
            is_fd=bool(flags & FLAG_FD),
            bitrate_switch=bool(flags & FLAG_BRS),
            error_state_indicator=bool(flags & FLAG_ESI),
            dlc=dlc,
            data=datagram[HEADER.size :],
            channel=self.channel,
            is_rx=not own,
        )

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """`set_filters`: a BPF program on the socket (see `kernel_filter`); where the
        kernel takes none, `BusABC.recv` applies the filters in Python."""
        self._rx_filters = (
            None
            if not filters
            else [
                (int(f["can_id"]), int(f["can_mask"]), f.get("extended"))  # type: ignore[misc]
                for f in filters
            ]
        )
        own = None if self.receive_own_messages else self.sender_id
        program = kernel_filter(filters, own)
        code = b"".join(struct.pack("HBBI", *insn) for insn in program)
        buffer = ctypes.create_string_buffer(code, len(code))
        fprog = struct.pack("HL", len(program), ctypes.addressof(buffer))  # struct sock_fprog
        try:
            self._socket.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
        except OSError as error:
            if self._kernel_filtered or filters:
                log.debug("%s: filters apply in Python (%s)", self.channel_info, error)
            self._kernel_filtered = False
            return
        self._kernel_filtered = True

    def fileno(self) -> int:
        """The socket's descriptor, for an event loop's ``select`` (-1 once shut down)."""
        return self._socket.fileno()

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped because this socket's receive buffer was full (a
        reader that fell behind), from /proc/net/udp; None where that cannot be read."""
        try:
            inode = str(os.fstat(self._socket.fileno()).st_ino)
            with open(_PROC_NET_UDP, encoding="ascii") as table:
                for line in table:
                    fields = line.split()
                    if len(fields) > 12 and fields[9] == inode:
                        return int(fields[-1])  # the last column, "drops"
        except (OSError, ValueError):
            pass
        return None

    def shutdown(self) -> None:
        """Leave the group and close the socket; safe to call twice."""
        super().shutdown()
        self._socket.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [
            {"interface": "loopback", "channel": VEHICLE_GROUP},
            {"interface": "loopback", "channel": IO_GROUP},
        ]


def main(argv: list[str] | None = None) -> None:
    """Dump a loopback bus in ``candump -L`` format (works without the entry point)."""
    parser = argparse.ArgumentParser(
        prog="python -m firmware.runtime.loopback", description=main.__doc__
    )
    parser.add_argument("group", nargs="?", default=VEHICLE_GROUP, help="multicast group")
    parser.add_argument("--port", type=int, default=None, help="UDP port")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    with LoopbackMulticastBus(args.group, port=args.port) as bus:
        log.info("listening on %s (Ctrl-C to stop)", bus.channel_info)
        name = f"lo{bus.port}"
        try:
            for msg in bus:
                width = 8 if msg.is_extended_id or msg.is_error_frame else 3
                ident = candump_id(msg) if msg.is_error_frame else msg.arbitration_id
                payload = "R" if msg.is_remote_frame else msg.data.hex().upper()
                line = f"({msg.timestamp:.6f}) {name} {ident:0{width}X}#{payload}"
                print(line, flush=True)  # the frames are this tool's output, not a log
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
