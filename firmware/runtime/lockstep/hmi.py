"""The HMI board as the lock-step clock runs it: a display nothing waits for."""

from __future__ import annotations

from firmware.boards.base import IO, VEHICLE
from firmware.boards.hmi import HmiBoard


class LockstepHmi(HmiBoard):
    def background_buses(self) -> frozenset[str]:
        # Nothing waits for the display, so it reads both buses in batches (in time-stamp
        # order) instead of waking for every tick and status frame.
        return frozenset({VEHICLE, IO})
