"""E2E supervision: the receiver's state machine per protected message (AUTOSAR E2E style).

The sender's half of end-to-end protection is in `can_db.e2e` (CRC-8, rolling counter) and
`firmware.runtime.transmit`. This is the receiver's half, as AUTOSAR splits it: a *check*
gives each received frame a status, and a *state machine* (AUTOSAR's E2E_SM) judges the
stream over a sliding window of those statuses.

The check (`E2ESupervisor.frame`), per frame, from its CRC, its counter and its arrival:

- ``ERROR``: the frame failed the codec's check ("crc", "length", "range", "choice") or its
  authentication ("auth", the SecOC layer): nothing in it can be trusted;
- ``REPEATED``: the same counter as the frame before (stale data: AUTOSAR's E2E_P_REPEATED);
- ``WRONG_SEQUENCE``: the counter moved by more than `E2EConfig.max_delta_counter`
  (frames lost beyond the tolerance, or a second sender whose counter runs elsewhere),
  unless the arrival times account for the jump: a sender that was silent for n ≥ 2
  periods (it skipped them, as the master does after a stall, its sends lagging its
  samples) may move its counter by up to n + max_delta_counter;
- ``OK``: the counter moved by 1 … `max_delta_counter` (up to max_delta − 1 frames lost,
  within the tolerance), or the first frame after a (re)start.

One frame off the sequence does not take the stream with it. A WRONG_SEQUENCE frame leaves
the reference counter where it was: the next frame is OK in step with either (the stream
went on: the odd one was a forgery whose MAC matched by chance; or the sender did jump, and
this frame follows its jump). And a frame in step with the reference before the last one is
OK once per `window` frames (the frame before it moved the reference a step or two ahead:
a forgery in sequence). So an accepted forgery changes one sample, never the next genuine
ones; two senders interleaved still break the sequence on nearly every frame, and once the
stream is INVALID nothing off the sequence is forgiven.

``NO_NEW_DATA`` is the arrival-time half: a frame that comes more than
``(1 + tolerance_periods)`` periods after the one before it, its counter not moved on
with the silence (a sender that skipped periods is no late one), brings one NO_NEW_DATA
first (one per gap, whatever its length: a sender late now and then, as a loaded host makes
every process, is one event each time, and three of them within the window make the
stream INVALID). A silence longer than the board's watchdog is the watchdog's fault, not
the stream's: the node calls `restart` then (`firmware.runtime.timers`), and the stream
starts again from NODATA. Arrival times are bus time stamps (when the frame was sent or
reached the bus), so a receiver that reads a backlog late sees no gap.

The state machine (AUTOSAR E2E_SMCheck), over the last `window` statuses, with
``ok`` = the OKs in it and ``errors`` = the ERRORs in it:

======== =================================================== ==========================
state    goes to                                              when
======== =================================================== ==========================
NODATA   INIT                                                 a status neither ERROR nor
                                                              NO_NEW_DATA
INIT     VALID                                                errors ≤ max_error_init and
                                                              ok ≥ min_ok_init
INIT     INVALID                                              errors > max_error_init
VALID    INVALID                                              errors > max_error_valid or
                                                              ok < min_ok_valid
INVALID  VALID                                                errors ≤ max_error_invalid
                                                              and ok ≥ min_ok_invalid
======== =================================================== ==========================

REPEATED, WRONG_SEQUENCE and NO_NEW_DATA count as neither OK nor ERROR, as in AUTOSAR:
they push the OKs out of the window. In VALID the slots of the window not filled since the
stream began count as OK (no evidence against it), so a stream just VALID from INIT is not
thrown out for its short history. Two senders interleaved put a counter jump (or a
repeat) on nearly every frame, so a VALID stream goes INVALID within
``window − min_ok_valid + 1`` frames (3 with the defaults: 1.5 periods at two senders'
rate); one lost frame, or a receiver that reads a backlog late, does not.

In lock-step (no arrival times) a REPEATED frame leaves the window alone: it is a tick the
plant re-sent after a lost frame, and the boards' answers to it.

What a board may use: a frame whose status is OK (or REPEATED, which keeps its intact
values) while the state is not INVALID; INIT counts as usable, so that the first command
after power-up is driven as before (lock-step equals ``escooter sim``).
"""

from __future__ import annotations

import enum
import functools
from collections import deque
from dataclasses import dataclass

from can_db.spec import REASON_AUTH, REASON_CHOICE, REASON_CRC, REASON_LENGTH, REASON_RANGE

# A counter jump after a silence of at least this many periods may be the silence's.
SKIP_MIN_PERIODS = 2.0
# Fault reasons of a frame that count as E2E ERROR: the codec's checks (a failed MAC is
# dropped before them, `E2ESupervisor.frame`).
ERROR_REASONS = frozenset({REASON_LENGTH, REASON_CRC, REASON_RANGE, REASON_CHOICE})


class E2EStatus(enum.Enum):
    """What the check says of one frame (AUTOSAR E2E_P_*)."""

    OK = "ok"
    REPEATED = "repeated"
    WRONG_SEQUENCE = "wrong_sequence"
    NO_NEW_DATA = "no_new_data"
    ERROR = "error"

    # Members are singletons: hash them by identity, in C, not by name as Enum does in
    # Python (each frame looks up its verdict and counts its status by them).
    __hash__ = object.__hash__


class E2EState(enum.Enum):
    """The stream's state (AUTOSAR E2E_SM_*)."""

    NODATA = "nodata"
    INIT = "init"
    VALID = "valid"
    INVALID = "invalid"

    __hash__ = object.__hash__  # as E2EStatus's


@dataclass(frozen=True)
class E2EConfig:
    """One protected message's tolerances (AUTOSAR E2E_SMConfigType and the profile's
    MaxDeltaCounter), with the defaults the boards use."""

    period_s: float  # the sender's cycle (the DBC's GenMsgCycleTime)
    counter_bits: int = 4
    max_delta_counter: int = 3  # up to two frames lost in a row are still OK
    tolerance_periods: float = 4.0  # a frame may come this many periods late before NO_NEW_DATA
    window: int = 8
    min_ok_init: int = 2
    max_error_init: int = 1
    min_ok_valid: int = 6
    max_error_valid: int = 1
    min_ok_invalid: int = 6
    max_error_invalid: int = 0

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"E2EConfig.period_s must be > 0 s, got {self.period_s!r}")
        if not 1 <= self.max_delta_counter < (1 << self.counter_bits):
            raise ValueError(
                f"E2EConfig.max_delta_counter must be 1..{(1 << self.counter_bits) - 1} "
                f"for a {self.counter_bits}-bit counter, got {self.max_delta_counter}"
            )
        if self.window < 1:
            raise ValueError(f"E2EConfig.window must be ≥ 1 status, got {self.window}")
        for name in ("min_ok_init", "min_ok_valid", "min_ok_invalid"):
            if not 0 <= getattr(self, name) <= self.window:
                raise ValueError(
                    f"E2EConfig.{name} must be 0..window ({self.window}), got {getattr(self, name)}"
                )


@dataclass(frozen=True)
class E2ECheck:
    """The verdict on one frame: its status, the stream's state after it, and the state
    before it (a change is `state is not before`)."""

    status: E2EStatus
    state: E2EState
    before: E2EState

    @functools.cached_property  # the checks are shared (_CHECKS): each works it out once
    def usable(self) -> bool:
        """Values a board may act on (the module docstring)."""
        return self.state is not E2EState.INVALID and self.status in (
            E2EStatus.OK,
            E2EStatus.REPEATED,
        )


# Every verdict there can be, made once: a check is immutable, so each frame shares one.
_CHECKS: dict[tuple[E2EStatus, E2EState, E2EState], E2ECheck] = {
    (status, state, before): E2ECheck(status, state, before)
    for status in E2EStatus
    for state in E2EState
    for before in E2EState
}


class E2ESupervisor:
    """The receiver's check and state machine of one protected message."""

    def __init__(self, config: E2EConfig) -> None:
        self.config = config
        self._modulus = 1 << config.counter_bits
        self.state = E2EState.NODATA
        self._window: deque[E2EStatus] = deque(maxlen=config.window)
        # The OKs and ERRORs in the window, kept as it moves rather than counted per frame.
        self._ok = 0
        self._errors = 0
        self._last_counter: int | None = None
        self._previous_counter: int | None = None  # the reference before the last OK
        self._jumped: int | None = None  # the counter of the last WRONG_SEQUENCE frame
        self._since_forgiven = config.window  # frames since one was forgiven (docstring)
        self._last_arrival: float | None = None
        # The status that last pushed the state to INVALID: the cause a board reports.
        self.cause: E2EStatus | None = None
        self.counts: dict[E2EStatus, int] = dict.fromkeys(E2EStatus, 0)

    def restart(self) -> None:
        """The stream starts again (its watchdog lapsed, its bus came back): NODATA, no
        counter or arrival to compare with, an empty window."""
        self.state = E2EState.NODATA
        self._window.clear()
        self._ok = self._errors = 0
        self._last_counter = self._previous_counter = self._jumped = None
        self._since_forgiven = self.config.window
        self._last_arrival = None

    def frame(self, counter: int | None, fault: str | None, arrival: float | None) -> E2ECheck:
        """Check one received frame: `counter` its rolling counter (None when it failed the
        codec's check or has none), `fault` the runtime's reason for a bad frame,
        `arrival` when it was sent or reached the bus [s, node time]; None where arrival
        times say nothing (lock-step: time is the plant's, and stops between ticks)."""
        before = self.state
        if fault == REASON_AUTH:
            # SecOC sits below E2E (AUTOSAR): a frame that fails its MAC is not its
            # sender's, so it is dropped there and never touches the genuine stream's
            # window, counter or arrival; counted in it, any sender on the bus could make
            # the stream INVALID and the board go safe (a rogue flood would drop the rider).
            return _CHECKS[E2EStatus.ERROR, self.state, before]
        periods = None  # how many periods since the frame before, by arrival
        if self._last_arrival is not None and arrival is not None:
            periods = (arrival - self._last_arrival) / self.config.period_s
        last_counter = self._last_counter
        if fault in ERROR_REASONS or (fault is not None and counter is None):
            status = E2EStatus.ERROR
        else:
            status = self._sequence(counter, periods)
        gap = periods is not None and periods > 1.0 + self.config.tolerance_periods + 1e-9
        if gap and status is E2EStatus.OK and counter is not None and last_counter is not None:
            # A counter that moved on with the silence: the sender skipped, it was not late.
            gap = (counter - last_counter) % self._modulus <= self.config.max_delta_counter
        if gap:
            self._add(E2EStatus.NO_NEW_DATA)
        if arrival is not None:
            self._last_arrival = arrival  # a bad frame still came: it is no missing period
        elif status is E2EStatus.REPEATED:
            # Lock-step: the plant re-sends a tick whose frame was lost, and every answer to
            # it comes again; that is its recovery, not a stale sender, and counting it
            # would stop the loop (INVALID frames are not used, so nothing answers).
            return _CHECKS[status, self.state, before]
        self._add(status)
        if self.state is E2EState.INVALID and before is not E2EState.INVALID:
            # The cause: this frame's own fault, else the gap before it.
            self.cause = E2EStatus.NO_NEW_DATA if gap and status is E2EStatus.OK else status
        return _CHECKS[status, self.state, before]

    def _sequence(self, counter: int | None, periods: float | None) -> E2EStatus:
        if counter is None:
            return E2EStatus.OK  # no counter (a message protected by arrival time only)
        counter %= self._modulus
        self._since_forgiven += 1
        last = self._last_counter
        if last is None:
            self._follow(counter)
            return E2EStatus.OK
        delta = (counter - last) % self._modulus
        if delta == 0:
            return E2EStatus.REPEATED
        max_delta = self.config.max_delta_counter
        # Silent for `periods`: a sender that skipped that many (it answers samples, and its
        # sends lag them by up to its freshness window) moved its counter as far.
        skipped = periods is not None and periods >= SKIP_MIN_PERIODS
        if delta <= max_delta or (skipped and delta <= periods + max_delta):  # type: ignore[operator]
            self._follow(counter)
            return E2EStatus.OK
        if self.state is E2EState.INVALID:
            # Once INVALID (two senders interleaved, most likely), no frame off the sequence
            # is forgiven: the reference follows every frame, and the stream comes back only
            # once one sequence holds the window (a sender that restarted its counter).
            self._follow(counter)
            return E2EStatus.WRONG_SEQUENCE
        jumped = self._jumped
        if jumped is not None and 0 < (counter - jumped) % self._modulus <= max_delta:
            self._follow(counter)  # the sender jumped, and this frame follows its jump
            return E2EStatus.OK
        previous = self._previous_counter
        if (
            previous is not None
            and 0 < (counter - previous) % self._modulus <= max_delta
            and self._since_forgiven > self.config.window
        ):
            # The frame before moved the reference ahead, and this one is in step with the
            # stream before it: that frame was the odd one (a forgery in sequence).
            self._since_forgiven = 0
            self._last_counter, self._jumped = counter, None
            return E2EStatus.OK
        self._jumped = counter  # the reference stays: one odd frame is no new sequence
        return E2EStatus.WRONG_SEQUENCE

    def _follow(self, counter: int) -> None:
        self._previous_counter, self._last_counter = self._last_counter, counter
        self._jumped = None

    def _add(self, status: E2EStatus) -> None:
        """E2E_SMCheck: record `status` in the window and move the state."""
        self.counts[status] += 1
        config, window = self.config, self._window
        state = self.state
        if state is E2EState.NODATA:
            if status in (E2EStatus.ERROR, E2EStatus.NO_NEW_DATA):
                return  # nothing heard yet: neither counts
            state = E2EState.INIT
        if len(window) == window.maxlen:
            self._count(window[0], -1)  # about to drop out of the full window
        window.append(status)
        self._count(status, 1)
        ok, errors = self._ok, self._errors
        if state is E2EState.INIT:
            if errors > config.max_error_init:
                state = E2EState.INVALID
            elif ok >= config.min_ok_init:
                state = E2EState.VALID
        elif state is E2EState.VALID:
            # Slots not filled since INIT are no evidence against the stream: counted OK.
            unfilled = config.window - len(window)
            if errors > config.max_error_valid or ok + unfilled < config.min_ok_valid:
                state = E2EState.INVALID
        elif errors <= config.max_error_invalid and ok >= config.min_ok_invalid:
            state = E2EState.VALID  # from INVALID
        self.state = state

    def _count(self, status: E2EStatus, change: int) -> None:
        if status is E2EStatus.OK:
            self._ok += change
        elif status is E2EStatus.ERROR:
            self._errors += change
