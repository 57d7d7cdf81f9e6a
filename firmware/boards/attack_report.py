"""One emergency per attack on the bus, and NO_ERROR once it is over (docs/security.md).

With SecOC on, a forged or replayed frame fails its MAC, and an unauthenticated frame with
a node's id proves no second node. Neither is acted on, but each is said: once per attack,
not once per frame (a rogue floods at 1 kHz), and the attack is over `AUTH_QUIET_S` after
its last frame, when the board sends NO_ERROR if nothing else is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field

AUTH_QUIET_S = 0.5


@dataclass
class AttackReport:
    """What one board has said of the attack going on (times in node time [s])."""

    last: float | None = None  # the attack's latest frame; None: no attack
    said: set[str] = field(default_factory=set)  # what was reported of it

    def seen(self, what: str, now: float) -> bool:
        """A frame of the attack: True the first time `what` comes up in it (say it)."""
        self.last = now
        if what in self.said:
            return False
        self.said.add(what)
        return True

    def over(self, now: float) -> bool:
        """True once, when `AUTH_QUIET_S` went by since its last frame (say NO_ERROR)."""
        if self.last is None or now - self.last < AUTH_QUIET_S:
            return False
        self.last = None
        self.said.clear()
        return True
