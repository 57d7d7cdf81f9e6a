"""The HMI's LCD in a terminal: an `HmiView` drawn as a small block redrawn in place.

On a terminal the block (`TTY_LINES` lines) is drawn once, then each redraw moves the
cursor back up over it and rewrites every line, so a real-time run never scrolls the
screen away; the cursor is hidden meanwhile and shown again by `close`, which leaves the
last frame on screen. Anything else written to the same terminal while the block is up
(log records on stderr) lands inside the block and is overwritten at the next redraw, so
send logs to a file in that case.

Anywhere else (a pipe, a log file, ``TERM=dumb``) it writes plain one-line records with no
escape codes at all: at most one a second, and at once (never rate-limited) when the
state, faults, node liveness or NMT states, or last emergencies change, so that a fault
shorter than a redraw interval is still in the log.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import TextIO

from firmware.boards.hmi import HmiView

log = logging.getLogger(__name__)

ESC = "\x1b["
HIDE_CURSOR = f"{ESC}?25l"
SHOW_CURSOR = f"{ESC}?25h"
CLEAR_LINE = f"{ESC}2K"
TTY_LINES = 7
PLAIN_INTERVAL_S = 1.0
DEFAULT_COLUMNS = 80
NO_DATA = "--"

# Seven-segment digits, three rows of three characters each: the LCD's big numbers.
_SEGMENTS: dict[str, tuple[str, str, str]] = {
    "0": (" _ ", "| |", "|_|"),
    "1": ("   ", "  |", "  |"),
    "2": (" _ ", " _|", "|_ "),
    "3": (" _ ", " _|", " _|"),
    "4": ("   ", "|_|", "  |"),
    "5": (" _ ", "|_ ", " _|"),
    "6": (" _ ", "|_ ", "|_|"),
    "7": (" _ ", "  |", "  |"),
    "8": (" _ ", "|_|", "|_|"),
    "9": (" _ ", "|_|", " _|"),
    "-": ("   ", " _ ", "   "),
    " ": ("   ", "   ", "   "),
    ".": (" ", " ", "."),
}


def big_digits(text: str) -> tuple[str, str, str]:
    """`text` (digits, '-', ' ', '.') as three rows of seven-segment glyphs."""
    glyphs = [_SEGMENTS[c] for c in text]
    # One blank column between glyphs, or a "1" next to a "2" reads as one odd digit.
    return (
        " ".join(g[0] for g in glyphs),
        " ".join(g[1] for g in glyphs),
        " ".join(g[2] for g in glyphs),
    )


def _speed_text(speed_kmh: float | None) -> str:
    """Fixed-width speed for the big digits: sign slot, two digits, point, one decimal."""
    if speed_kmh is None:
        return " --.-"
    # Rounded first, so -0.04 shows as " 0.0" and not as "-0.0".
    rounded = round(speed_kmh, 1)
    sign = "-" if rounded < 0 else " "
    return f"{sign}{min(abs(rounded), 99.9):4.1f}"


def _fmt(value: float | None, unit: str, width: int = 6) -> str:
    return f"{NO_DATA:>{width}}" if value is None else f"{value:+{width}.1f}{unit}"


def _nmt_note(view: HmiView, node: str, sep: str) -> str:
    """The node's NMT state where it is not the normal OPERATIONAL (e.g. STOPPED)."""
    state = view.nmt.get(node)
    return "" if state in (None, "OPERATIONAL") else f"{sep}{state}"


def _history(view: HmiView, node: str, sep: str) -> str:
    """A node's emergency history: its last code, and how many error frames so far."""
    count = view.emcy_counts.get(node, 0)
    return f"{node}{sep}{view.last_emcy[node]}{f'{sep}x{count}' if count else ''}"


def _can_encode(stream: TextIO, text: str) -> bool:
    encoding = getattr(stream, "encoding", None) or "ascii"
    try:
        text.encode(encoding)
    except (UnicodeEncodeError, LookupError):
        return False
    return True


def _stream_is_tty(stream: TextIO) -> bool:
    try:
        if not stream.isatty():
            return False
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False
    # A dumb terminal does not understand cursor movement.
    return os.environ.get("TERM", "") != "dumb"


class HmiDisplay:
    """Shows `HmiView`s on `stream` (see the module docstring).

    :param stream: where to draw; a terminal gets the in-place block.
    :param min_interval_s: no two redraws closer than this (seconds of the `now` passed
        to `show`, so lock-step runs are throttled in simulated time).
    :param is_tty: force the terminal (True) or plain (False) layout; None asks the stream.
    """

    def __init__(
        self,
        stream: TextIO = sys.stdout,
        min_interval_s: float = 0.1,
        is_tty: bool | None = None,
    ) -> None:
        if not min_interval_s >= 0.0:
            raise ValueError(f"min_interval_s must be >= 0 s, got {min_interval_s!r}")
        self.stream = stream
        self.min_interval_s = float(min_interval_s)
        self.is_tty = _stream_is_tty(stream) if is_tty is None else bool(is_tty)
        self._on, self._off = ("●", "○") if _can_encode(stream, "●○°") else ("*", "-")
        self._deg = "°" if self._on == "●" else " deg"
        self._drawn_lines = 0  # lines of the block now on screen (0: nothing drawn yet)
        self._last_draw: float | None = None
        self._last_key: tuple[object, ...] | None = None
        self._pending: tuple[HmiView, float] | None = None  # shown to show() but not drawn
        self._closed = False

    # -- public -------------------------------------------------------------------------

    def show(self, view: HmiView, now: float) -> None:
        """Draw `view` unless the last draw was under `min_interval_s` ago (plain mode: a
        second ago, unless what matters changed). A skipped view is drawn by `close`."""
        if self._closed:
            return
        if self._due(view, now):
            self._draw(view, now)
        else:
            self._pending = (view, now)

    def close(self) -> None:
        """Draw the last view if it was skipped, show the cursor again; idempotent."""
        if self._closed:
            return
        if self._pending is not None:
            self._draw(*self._pending)
        if self.is_tty and self._drawn_lines:
            self._write(SHOW_CURSOR)
        self._closed = True

    def __enter__(self) -> HmiDisplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- layout -------------------------------------------------------------------------

    def render_lines(self, view: HmiView, now: float | None = None) -> list[str]:
        """The terminal block: exactly `TTY_LINES` lines, no escape codes."""
        top, mid, bottom = big_digits(_speed_text(view.speed_kmh))
        state = view.master_state or NO_DATA
        if view.master_lost:
            state = f"{state} (MASTER LOST)"
        nodes = "  ".join(
            f"{node} {self._on if up else self._off}{_nmt_note(view, node, ' ')}"
            for node, up in view.alive.items()
        )
        button = "PRESSED" if view.button_pressed else "released"
        emcy = ", ".join(_history(view, n, " ") for n in view.last_emcy) or "none"
        lines = [
            f"+-- HMI {'' if now is None else f't={now:.1f} s '}".ljust(50, "-"),
            f"| {top}",
            f"| {mid}  km/h    tilt {_fmt(view.tilt_deg, self._deg)}",
            f"| {bottom}        {state}",
            f"| faults: {', '.join(view.faults) or 'none'}",
            f"| {nodes}   button {view.button_presses} ({button})",
            f"| emcy (history): {emcy}",
        ]
        assert len(lines) == TTY_LINES
        return lines

    def render_plain(self, view: HmiView, now: float) -> str:
        """The one-line record: ASCII only, for logs and pipes."""
        nodes = " ".join(
            f"{n}:{'up' if up else 'DOWN'}{_nmt_note(view, n, ':')}" for n, up in view.alive.items()
        )
        emcy = ",".join(_history(view, n, ":") for n in view.last_emcy) or "none"
        speed = NO_DATA if view.speed_kmh is None else f"{view.speed_kmh:+.1f}"
        tilt = NO_DATA if view.tilt_deg is None else f"{view.tilt_deg:+.1f}"
        return (
            f"t={now:.2f}s speed={speed}km/h tilt={tilt}deg "
            f"state={view.master_state or NO_DATA}{' MASTER_LOST' if view.master_lost else ''} "
            f"faults={','.join(view.faults) or 'none'} {nodes} "
            f"button={view.button_presses}{'(pressed)' if view.button_pressed else ''} "
            f"emcy={emcy} frames={view.frames_seen}"
        )

    # -- drawing ------------------------------------------------------------------------

    @staticmethod
    def _key(view: HmiView) -> tuple[object, ...]:
        """What makes a plain record worth writing at once."""
        return (
            view.master_state,
            view.master_lost,
            tuple(view.faults),
            tuple(sorted(view.alive.items())),
            tuple(sorted(view.last_emcy.items())),
            tuple(sorted(view.nmt.items())),
        )

    def _due(self, view: HmiView, now: float) -> bool:
        last = self._last_draw
        if last is None or now < last:  # first draw, or the clock restarted
            return True
        if not self.is_tty and self._key(view) != self._last_key:
            return True  # plain records log the changes: a short fault must not be lost
        elapsed = now - last
        if elapsed < self.min_interval_s:
            return False
        if self.is_tty:
            return True
        return elapsed >= max(PLAIN_INTERVAL_S, self.min_interval_s) or (
            self._key(view) != self._last_key
        )

    def _columns(self) -> int:
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, ValueError, OSError):
            return DEFAULT_COLUMNS

    def _draw(self, view: HmiView, now: float) -> None:
        self._last_draw, self._last_key, self._pending = now, self._key(view), None
        if not self.is_tty:
            self._write(self.render_plain(view, now) + "\n")
            return
        # A line wider than the terminal wraps onto two rows and the cursor-up would then
        # fall short of the block's top: cut every line to the width.
        width = max(self._columns() - 1, 1)
        lines = [line[:width] for line in self.render_lines(view, now)]
        parts = [HIDE_CURSOR] if not self._drawn_lines else [f"{ESC}{self._drawn_lines}A"]
        parts.extend(f"\r{CLEAR_LINE}{line}\n" for line in lines)
        self._write("".join(parts))
        self._drawn_lines = len(lines)

    def _write(self, text: str) -> None:
        # A display must never take the board down: a closed or broken stream is logged.
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError) as error:
            log.warning("HMI display: cannot write to %r (%s): display off", self.stream, error)
            self._closed = True
