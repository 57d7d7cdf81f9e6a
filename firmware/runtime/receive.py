"""Receive: decode a frame and check it end to end, before the board sees it.

Every received frame reaches `Board.on_frame` as a `Received`: ``fault`` is the codec's
check reason ("length", "crc", "range", "choice") or "repeated" (same rolling counter
twice), ``lost`` the frames missing before it by its rolling counter. A frame that fails
the codec's check comes with no signals at all, so that corrupt values cannot be used by
mistake; a "repeated" one keeps its (intact but stale) values. Every message with a
``*_COUNTER`` signal is counter-checked, not only the CRC-protected ones: a counter without
CRC (MASTER_STATUS) still tells stale from fresh.

Frames with IDs in neither database, or meant for other boards only, are counted as
``ignored_foreign``. Frames whose DBC sender is this board (the multicast echo, a bus
looped back by mistake) are counted as ``ignored_own`` and dropped. Error frames are the
bus supervision's (`firmware.runtime.supervision`), never the board's.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import can

from can_db.e2e import CounterCheck, CounterStatus
from firmware.runtime.routing import Route, RxEntry
from firmware.runtime.stats import NodeStats

REASON_REPEATED = "repeated"

# What `Receiver.accept` gives for a frame the board receives.
Accepted = tuple[RxEntry, dict[str, Any], str | None, int]  # entry, signals, fault, lost


class Receiver:
    """Decodes and checks the frames of the node's receive tables."""

    def __init__(self, stats: NodeStats) -> None:
        self._stats = stats
        # (role, name) → rolling-counter check of a received message (filled by `Routing`).
        self.checks: dict[tuple[str, str], CounterCheck] = {}

    def accept(self, msg: can.Message, route: Route) -> Accepted | None:
        """The decoded, checked frame, or None for one this board does not receive (counted
        as foreign or own). `msg` is no error frame."""
        stats = self._stats
        # Only this board's frames and the ones it receives are in the table, so nothing
        # else is decoded (an extended or remote frame is never one of the DBC's).
        entry = (
            None if msg.is_extended_id or msg.is_remote_frame else route.rx.get(msg.arbitration_id)
        )
        if entry is None:
            stats.ignored_foreign += 1
            return None
        if entry.own:
            stats.ignored_own += 1
            return None
        name = entry.name
        stats.frames_rx[name] += 1
        decoded = entry.codec.decode_checked(msg)
        assert decoded is not None  # the table holds the codec's own IDs only
        _, signals, fault = decoded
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
        return entry, signals, fault, lost

    def restart_message(self, name: str) -> None:
        """The counter checks of `name` start a new sequence (its watchdog lapsed: a 4-bit
        counter cannot see a gap of 16 frames)."""
        for (_, checked), check in self.checks.items():
            if checked == name:
                check.reset()

    def restart_roles(self, roles: Iterable[str]) -> None:
        """The counter checks of these buses start afresh: frames were missed while the bus
        was down, not lost in transit."""
        roles = set(roles)
        for (role, _), check in self.checks.items():
            if role in roles:
                check.reset()
