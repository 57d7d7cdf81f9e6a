"""Log a line once, then count its repeats: a flood of one event must not flood the log,
and the line that stands for the repeats says how many there were.

`RepeatedLine` is one kind of line (one message's authentication failures, one bus's send
failures): the first occurrence is logged at once; later ones are counted, and at most one
line every `every_s` is logged, saying how many occurrences it stands for since the line
before. `flush` logs what is still counted (the repeats after the last line), e.g. when the
node stops or the condition ends. It has no clock: every call is given `now` [s], on any
clock that only moves forward (the node's, a session's, a test's).
"""

from __future__ import annotations

import logging


def times(count: int) -> str:
    """'once', 'twice', '1,500 times'."""
    return {1: "once", 2: "twice"}.get(count, f"{count:,} times")


class RepeatedLine:
    """One kind of log line, rate-limited with counts (the module docstring)."""

    def __init__(self, logger: logging.Logger, every_s: float = 1.0) -> None:
        if not every_s >= 0:
            raise ValueError(f"RepeatedLine.every_s must be ≥ 0 s, got {every_s!r}")
        self._log = logger
        self.every_s = every_s
        self.total = 0  # occurrences, logged or not
        self.suppressed = 0  # occurrences since the last line logged
        self._logged_at: float | None = None
        self._last: tuple[int, str] | None = None  # the latest occurrence's level and text

    def emit(self, now: float, level: int, text: str) -> bool:
        """One occurrence of the line `text`: logged (True) when it is the first or the
        last line is `every_s` old, else counted (False)."""
        self.total += 1
        self._last = (level, text)
        if self._logged_at is not None and now - self._logged_at < self.every_s:
            self.suppressed += 1
            return False
        if self._logged_at is None:
            line = f"{text}; repeats are counted, a line at most every {self.every_s:g} s"
        elif self.suppressed:
            line = (
                f"{text} (and {times(self.suppressed)} more in the "
                f"{now - self._logged_at:.1f} s since the last such line)"
            )
        else:
            line = text
        self._log.log(level, "%s", line)
        self._logged_at = now
        self.suppressed = 0
        return True

    def flush(self, now: float) -> bool:
        """Log the count of the occurrences not logged yet, if any (True when it did)."""
        if not self.suppressed or self._last is None or self._logged_at is None:
            return False
        level, text = self._last
        self._log.log(
            level,
            "%s (repeated %s in the %.1f s after the last such line)",
            text,
            times(self.suppressed),
            now - self._logged_at,
        )
        self._logged_at = now
        self.suppressed = 0
        return True
