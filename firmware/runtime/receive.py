"""Receive: decode a frame and check it end to end, before the board sees it.

Every received frame reaches `Board.on_frame` as a `Received`: ``fault`` is the codec's
check reason ("length", "crc", "range", "choice") or "repeated" (same rolling counter
twice), ``lost`` the frames missing before it by its rolling counter. A frame that fails
the codec's check comes with no signals at all, so that corrupt values cannot be used by
mistake; a "repeated" one keeps its (intact but stale) values. Every message with a
``*_COUNTER`` signal is counter-checked, not only the CRC-protected ones: a counter without
CRC (MASTER_STATUS) still tells stale from fresh.

The messages of `Board.supervised` also go through their receiver-side E2E state machine
(`firmware.runtime.e2e_supervision`): the frame's status and usability ride on the
`Received`, and the node tells the board when a stream goes INVALID or VALID again.
In real time ``Received.age`` is how long the frame waited between its bus time stamp and
this receive (a stalled receiver reads a backlog of old frames), and the E2E arrival time
is that time stamp; in lock-step both say nothing (time is the plant's).

Frames with IDs in neither database, or meant for other boards only, are counted as
``ignored_foreign``. Frames whose DBC sender is this board and that are its own echo
(``is_rx`` False: the multicast echo, ``receive_own_messages``) are counted as
``ignored_own`` and dropped. One that another sender put on the bus (``is_rx`` True) means
a second node with this board's id: it is counted in ``duplicates`` and reported to the
board (`Board.on_duplicate`). So is a heartbeat the board consumes that comes twice within
half its period, twice within three periods: one producer sends one per period (its last,
STOPPED one may be early once), two producers of one id interleave.

With SecOC on, only authenticated frames prove a second node. This board's secured messages
from another sender are verified first: one that fails its MAC (a replay, a forgery) is
counted as bad and is no duplicate, and `PROOF_FRAMES` that verify within `PROOF_WINDOW_S`
prove one. An unauthenticated one (a heartbeat, an old log's frames) reaches the board as an
unproven duplicate (``proven`` False), which it reports and does not act on.
Error frames are the bus supervision's (`firmware.runtime.supervision`), never the board's.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import can

import can_db
from can_db.codec import Codec
from can_db.e2e import CounterCheck, CounterStatus
from can_db.spec import REASON_AUTH
from firmware.boards.base import VEHICLE, Board
from firmware.runtime.e2e_supervision import E2ECheck, E2EConfig, E2ESupervisor
from firmware.runtime.routing import ROLE_ORDER, Route, RxEntry
from firmware.runtime.stats import NodeStats

REASON_REPEATED = "repeated"
# A time stamp further back than this is on another clock (an adapter's own), not late.
MAX_PLAUSIBLE_AGE_S = 5.0
# Heartbeats of one node closer than this share of their period are two producers ...
HEARTBEAT_CLOSE_SHARE = 0.5
# ... when it happens twice within this many periods.
HEARTBEAT_CLOSE_WITHIN_PERIODS = 3.0
# A second board with this one's id and the key is proven by this many of its secured
# frames verifying within this long (it sends one every period): one alone may be a replayed
# frame whose 16-bit MAC matched another freshness value (a replay tries 4-5 a frame, so a
# 3 s replay of a wheel's frames made one such match in about one run of ten).
PROOF_FRAMES = 3
PROOF_WINDOW_S = 0.1


@dataclass(slots=True)
class Accepted:
    """What `Receiver.accept` gives for a frame the board receives (not frozen: one is made
    per frame, and a frozen dataclass's construction costs several times more)."""

    entry: RxEntry
    signals: dict[str, Any]
    fault: str | None
    lost: int
    age: float = 0.0  # real time: seconds since its bus time stamp
    e2e: E2ECheck | None = None  # its E2E verdict, for a supervised message
    duplicate_of: str | None = None  # a node whose id another sender uses
    proven: bool = True  # shown by an authenticated frame, or authentication is off
    # A secured message whose MAC verified (authentication off: whose CRC checked), and the
    # node whose data-ID slot verified it (`can_db.secoc`); False/None for anything else.
    authenticated: bool = False
    source: str | None = None


def _authenticates(entry: RxEntry) -> bool:
    """Whether this entry's bus runs SecOC (its codec has a session with a key)."""
    session = entry.codec.session
    return session is not None and session.authenticated


def _verified(entry: RxEntry, fault: str | None) -> tuple[bool, str | None]:
    """(authenticated, source) of a frame of `entry` just decoded with `fault` (the
    `Accepted` fields): its session's verdict for a secured message, else (False, None)."""
    layout = entry.codec.secured(entry.name)
    if layout is None or fault not in (None, REASON_REPEATED):
        return False, None
    session = entry.codec.session
    if session is None:  # a plain codec: authentication off, its CRC checked
        return True, layout.sender
    return True, session.source


@dataclass
class _HeartbeatSpacing:
    """When one node's heartbeats came, to tell two producers of one id apart."""

    period_s: float
    last: float | None = None
    close: deque[float] | None = None

    def heard(self, at: float) -> bool:
        """True when this heartbeat shows two producers (the module docstring)."""
        last, self.last = self.last, at
        if last is None or at - last >= HEARTBEAT_CLOSE_SHARE * self.period_s:
            return False
        close = self.close = self.close or deque(maxlen=2)
        close.append(at)
        return len(close) == 2 and close[1] - close[0] <= (
            HEARTBEAT_CLOSE_WITHIN_PERIODS * self.period_s
        )


class Receiver:
    """Decodes and checks the frames of the node's receive tables."""

    def __init__(
        self,
        stats: NodeStats,
        node: str = "",
        realtime: bool = False,
        wall_time: Callable[[], float] = time.time,
    ) -> None:
        self._stats = stats
        self._node = node
        # (role, name) → rolling-counter check of a received message (filled by `Routing`).
        self.checks: dict[tuple[str, str], CounterCheck] = {}
        # Message name → its E2E state machine, the signal carrying its counter, its role.
        self.supervisors: dict[str, tuple[E2ESupervisor, str | None, str]] = {}
        # Heartbeat message name → its producer's node and when its heartbeats came.
        self.heartbeat_spacing: dict[str, tuple[str, _HeartbeatSpacing]] = {}
        self.duplicates: Counter[str] = Counter()  # by message name
        # This board's secured messages: when the last ones from another sender verified.
        self._own_verified: dict[str, deque[float]] = {}
        self._realtime = realtime
        self._wall_time = wall_time  # the clock of python-can's time stamps

    def supervise(
        self, role: str, name: str, supervisor: E2ESupervisor, counter: str | None
    ) -> None:
        self.supervisors[name] = (supervisor, counter, role)

    def watch_heartbeat(self, name: str, node: str, period_s: float) -> None:
        self.heartbeat_spacing[name] = (node, _HeartbeatSpacing(period_s))

    def _age(self, msg: can.Message) -> float:
        if not msg.timestamp:
            return 0.0
        age = self._wall_time() - msg.timestamp
        return age if 0.0 < age < MAX_PLAUSIBLE_AGE_S else 0.0

    def accept(self, msg: can.Message, route: Route, now: float = 0.0) -> Accepted | None:
        """The decoded, checked frame, or None for one this board does not receive (counted
        as foreign or own). `msg` is no error frame; `now` the node's time."""
        stats = self._stats
        # Only this board's frames and the ones it receives are in the table, so nothing
        # else is decoded (an extended or remote frame is never one of the DBC's).
        entry = (
            None if msg.is_extended_id or msg.is_remote_frame else route.rx.get(msg.arbitration_id)
        )
        if entry is None:
            stats.ignored_foreign += 1
            return None
        name = entry.name
        if entry.own:
            if not msg.is_rx:
                stats.ignored_own += 1
                return None
            # Not this board's echo: another sender uses this board's id.
            proven = True
            session = entry.codec.session
            if session is not None and session.authenticated:
                if entry.codec.secured(name) is None:
                    proven = False
                else:
                    _, signals, fault = entry.codec.decode_checked(msg)  # type: ignore[misc]
                    if fault is None and session.repeat:
                        fault = REASON_AUTH  # a copy of a frame verified already: a replay
                    if fault is not None:
                        stats.bad[name][fault] += 1  # a forgery or a replay of this board's
                        return None
                    if session.source != self._node:
                        # A substitute's own slot (the standby's commands after its
                        # takeover): no second node with this id, but evidence for the
                        # board, as any authenticated frame it receives.
                        stats.frames_rx[name] += 1
                        return Accepted(
                            entry, signals, None, 0, authenticated=True, source=session.source
                        )
                    verified = self._own_verified.setdefault(name, deque(maxlen=PROOF_FRAMES))
                    verified.append(now)
                    if len(verified) < PROOF_FRAMES or now - verified[0] > PROOF_WINDOW_S:
                        return None  # not proven yet (the constants' comment)
            self.duplicates[name] += 1
            return Accepted(entry, {}, None, 0, duplicate_of=self._node, proven=proven)
        stats.frames_rx[name] += 1
        decoded = entry.codec.decode_checked(msg)
        assert decoded is not None  # the table holds the codec's own IDs only
        _, signals, fault = decoded
        session = entry.codec.session
        layout = entry.codec.secured(name) if session is not None else None
        # (session.repeat speaks of the last frame verified: only a secured one's decode
        # verified this frame.)
        if self._realtime and fault is None and layout is not None and session.repeat:
            # The latest frame again, byte for byte: in real time no sender repeats one (a
            # stuck counter gets a new FV, so a new MAC, within a counter wrap), so it is a
            # replay, refused below E2E as a forgery is: a flood of it must not push the
            # genuine OKs out of the E2E window.
            session.replayed(layout)
            signals, fault = {}, REASON_AUTH
        authenticated, source = _verified(entry, fault)
        lost = 0
        check = entry.check
        if fault is None and check is not None:
            status = check.update(int(signals[entry.info.counter]))  # type: ignore[index]
            if status is CounterStatus.REPEATED:
                # A repeated frame is intact (a re-sent lock-step tick), so it keeps its
                # values for the board to judge.
                fault = REASON_REPEATED
            elif status is CounterStatus.LOST:
                lost = check.last_gap
                stats.lost[name] += lost
        if fault is not None:
            # A frame that failed the codec's check comes without values (decode_checked):
            # without them a careless board fails loudly (KeyError) instead of acting on them.
            stats.bad[name][fault] += 1
        if self._realtime:
            age = self._age(msg)
            arrival: float | None = now - age
        else:
            age, arrival = 0.0, None
        e2e = None
        supervised = self.supervisors.get(name)
        if supervised is not None:
            supervisor, counter_signal, _ = supervised
            counter = None
            if counter_signal is not None and counter_signal in signals:
                counter = int(signals[counter_signal])
            e2e = supervisor.frame(counter, fault, arrival)
        duplicate_of = None
        proven = True
        spacing = self.heartbeat_spacing.get(name)
        if spacing is not None and fault is None:
            node, heard = spacing
            if heard.heard(now - age):
                self.duplicates[name] += 1
                duplicate_of = node
                proven = not _authenticates(entry)  # a heartbeat carries no MAC
        return Accepted(
            entry, signals, fault, lost, age, e2e, duplicate_of, proven, authenticated, source
        )

    def restart_message(self, name: str) -> None:
        """The counter checks of `name` start a new sequence (its watchdog lapsed: a 4-bit
        counter cannot see a gap of 16 frames)."""
        for (_, checked), check in self.checks.items():
            if checked == name:
                check.reset()
        supervised = self.supervisors.get(name)
        if supervised is not None:
            supervised[0].restart()

    def restart_roles(self, roles: Iterable[str]) -> None:
        """The counter checks of these buses start afresh: frames were missed while the bus
        was down, not lost in transit."""
        roles = set(roles)
        for (role, _), check in self.checks.items():
            if role in roles:
                check.reset()
        for supervisor, _, role in self.supervisors.values():
            if role in roles:
                supervisor.restart()


# The counter of an io sample: the tick it belongs to (plant_io.dbc has no *_COUNTER).
IO_COUNTER_SIGNAL = "TICK_LOW"


def supervise_board(
    board: Board,
    codecs: Mapping[str, Codec],
    receiver: Receiver,
    overrides: Mapping[str, Any] | None = None,
) -> None:
    """Give `receiver` an E2E state machine for each of `board.supervised()` (its period
    from the DBC's GenMsgCycleTime, its counter the ``*_COUNTER`` or, on the io bus,
    TICK_LOW; `overrides`: E2EConfig fields to change) and a spacing check for each
    heartbeat it consumes."""
    for name in sorted(board.supervised()):
        role = next((r for r in ROLE_ORDER if r in codecs and name in codecs[r].names), None)
        if role is None:
            raise ValueError(
                f"node {board.node} supervises {name!r}, in none of its buses' databases "
                f"({sorted(codecs)}); fix the name in supervised()"
            )
        codec = codecs[role]
        cycle_ms = codec.cycle_ms(name)
        if not cycle_ms:
            raise ValueError(
                f"node {board.node} supervises {name!r}, which has no GenMsgCycleTime: "
                "its arrival cannot be judged"
            )
        counter = codec.counter_signal(name)
        signals = {s.name: s for s in codec.message(name).signals}
        if counter is None and IO_COUNTER_SIGNAL in signals:
            counter = IO_COUNTER_SIGNAL
        bits = signals[counter].length if counter is not None else 4
        config = E2EConfig(period_s=cycle_ms / 1000.0, counter_bits=bits, **(overrides or {}))
        receiver.supervise(role, name, E2ESupervisor(config), counter)
    if VEHICLE in codecs:
        for other in board.heartbeats():
            name = can_db.heartbeat_name(other)
            cycle_ms = codecs[VEHICLE].cycle_ms(name)
            if cycle_ms:
                receiver.watch_heartbeat(name, other, cycle_ms / 1000.0)
