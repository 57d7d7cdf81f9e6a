"""One emergency per attack on the bus, and NO_ERROR once it is over (docs/security.md).

With SecOC on, a forged or replayed frame fails its MAC, and an unauthenticated frame with
a node's id proves no second node. Neither is acted on, but each is said: once per attack,
not once per frame (a rogue floods at 1 kHz), and the attack is over `AUTH_QUIET_S` after
its last frame, when the board sends NO_ERROR if nothing else is wrong.

Failed verifications are an intrusion only at a rate no genuine sender makes: a genuine
frame fails its MAC only when it was corrupted past the CAN CRC or read far too late, once
in a long while; `INTRUSION_FAILURES` of them within `INTRUSION_WINDOW_S` is a sender
without the key (or with another key), said at once (EMCY INTRUSION).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

AUTH_QUIET_S = 0.5
INTRUSION_FAILURES = 3
INTRUSION_WINDOW_S = 0.1


@dataclass
class AttackReport:
    """What one board has said of the attack going on (times in node time [s])."""

    last: float | None = None  # the attack's latest frame; None: no attack
    said: set[str] = field(default_factory=set)  # what was reported of it
    # Recent failed verifications, by what failed (a message name): their times.
    _failures: dict[str, deque[float]] = field(default_factory=dict)

    def seen(self, what: str, now: float) -> bool:
        """A frame of the attack: True the first time `what` comes up in it (say it)."""
        self.last = now
        if what in self.said:
            return False
        self.said.add(what)
        return True

    def failed(self, what: str, now: float) -> bool:
        """A frame of `what` failed its MAC: True once an attack, when the failures reach
        an intrusion's rate (say it); a lone failure is counted and logged, not said."""
        times = self._failures.setdefault(what, deque(maxlen=INTRUSION_FAILURES))
        times.append(now)
        if len(times) < INTRUSION_FAILURES or now - times[0] > INTRUSION_WINDOW_S:
            return False
        return self.seen(f"intrusion {what}", now)

    def over(self, now: float) -> bool:
        """True once, when `AUTH_QUIET_S` went by since its last frame (say NO_ERROR)."""
        if self.last is None or now - self.last < AUTH_QUIET_S:
            return False
        self.last = None
        self.said.clear()
        self._failures.clear()
        return True
