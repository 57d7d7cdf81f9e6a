"""The HMI board (slave 3 of the paper): the LCD that shows speed, tilt and state.

It listens to the vehicle bus (wheel and master status, heartbeats, emergencies) and to
its push button on the io bus, and every HMI_STATUS cycle reports what it shows. It has
no actuator: nothing it does can move the scooter, so it never needs to fail safe, only to
show honestly what it knows, and "no data" (None) where it knows nothing.

What it shows of the boards' state comes from authenticated frames only: MASTER_STATUS,
WHEEL_STATUS_* and the EMCY frames carry a MAC (`can_db.secoc`); a heartbeat carries none.
A frame that fails its MAC is never shown: the screen says ``<NODE>:NOT_VERIFIED`` instead,
for `NOT_VERIFIED_S` after the last one, and counts it (`HmiView.unverified`); failures at
an intrusion's rate (`firmware.boards.attack_report`) are said on the bus too, EMCY_HMI
INTRUSION naming the node they claim, once per attack, NO_ERROR once it is over.

It shows the **active** faults, what is wrong now (docs/faults.md), as ``"<NODE>:<WHAT>"``
strings, in node order then DBC order:

- ``MASTER:STATUS_TIMEOUT`` / ``WHEEL_L:STATUS_TIMEOUT``: no good status frame for a while
  (the board's watchdogs), so the values it carried are no longer shown;
- ``MASTER:TILT_CUTOFF``, ``WHEEL_L:CMD_TIMEOUT`` …: the ``FAULT_*`` bits of the latest
  fresh MASTER_STATUS / WHEEL_STATUS_* frame, named after the DBC signal without
  ``FAULT_``; the senders keep a bit set while the fault is active, so it goes off the
  screen when the fault clears;
- ``MASTER:STATUS_INVALID`` / ``WHEEL_L:STATUS_INVALID``: the E2E supervision of that
  status frame says INVALID (two senders, a frozen counter, corrupt frames): its values
  are not shown until it is VALID again;
- ``MASTER:LOST``: the heartbeat of a node that has sent authenticated frames lapsed
  (shown, never acted on: a heartbeat proves nothing either way);
- ``MASTER:DUPLICATE`` …: a second node with that id, proven by authenticated frames
  (``HMI:DUPLICATE``: a frame of the HMI's own id from another sender); latched;
- ``WHEEL_L:INTRUSION`` / ``MASTER:NMT_REFUSED``: that board's latest (authenticated)
  emergency says frames failing their MAC came at an intrusion's rate, or an NMT command
  was refused while balancing; until its NO_ERROR;
- ``MASTER:NOT_VERIFIED`` …: frames claiming to be that node's failed their MAC (above);
- ``MASTER_B:TAKEOVER``: the hot-standby master's authenticated EMCY TAKEOVER came, or
  MASTER_STATUS under its data ID (the primary's commands stopped,
  `firmware.boards.standby`): it commands the wheels and nothing backs it up any more;
  latched.

A node is watched once it has been heard: at power-up nothing is a fault yet, only
"no data". The master's last authenticated MASTER_STATUS saying STOPPED is an orderly stop:
its silence afterwards is no fault. On the bench the plant's PLANT_TICK is the emulated
hardware's clock, and the boards' status frames answer its samples: a status is stale only
if the plant ticked after it came, so the end of the plant's run (no more samples, nothing
to report) is no STATUS_TIMEOUT, just as in lock-step, where time stops with the plant.
Where no tick is ever heard (the real scooter) every lapse counts. Heartbeats are shown as
each node's NMT state (`HmiView.nmt`), as what the node says of itself, unverified.

The **history** is the authenticated emergency frames: `HmiView.last_emcy` (the latest
code per node) and `HmiView.emcy_counts` (how many error frames per node since power-up);
a forged NO_ERROR fails its MAC and clears nothing.

The button is also the rider's way to clear a latched fault (issue 12 §5, docs/faults.md):
held for `LONG_PRESS_S` (2 s) it makes the HMI, as NMT master, send CiA 301's NMT command
RESET_NODE to all nodes (NMT_NODE_CONTROL, ID 0, `000#8100`), once per press. The wheels
act on it only at rest (`firmware.boards.nmt_control`).

The state shown follows the master: the STATE of its latest fresh, authenticated
MASTER_STATUS, and no state ("no data", with MASTER_LOST) once its status is missing,
never the last state it was heard in.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import can_db
from can_db.codec import Codec
from can_db.spec import REASON_AUTH
from firmware.boards.attack_report import AttackReport
from firmware.boards.base import IO, VEHICLE, Board, Frame, NmtState, Received
from firmware.boards.nmt_control import NMT_ALL_NODES, NMT_COMMAND
from firmware.boards.redundancy import PRIMARY, STANDBY, takeover_code
from firmware.design_model import PendulumParams

log = logging.getLogger(__name__)

STATUS = "HMI_STATUS"
BUTTON_FRAME = "HMI_BUTTON"
TICK_FRAME = "PLANT_TICK"
MASTER_STATUS = "MASTER_STATUS"
WHEEL_STATUS = {"WHEEL_L": "WHEEL_STATUS_L", "WHEEL_R": "WHEEL_STATUS_R"}
WATCHED_NODES = ("MASTER", "WHEEL_L", "WHEEL_R")  # every vehicle-bus node but the HMI
# ... and the optional hot-standby master (firmware/boards/standby.py), shown once heard:
# after its EMCY TAKEOVER, MASTER_B:TAKEOVER shows.
HEARD_NODES = (*WATCHED_NODES, STANDBY)
# A frame failing its MAC shows NOT_VERIFIED beside its node for this long.
NOT_VERIFIED_S = 0.5
# A board's emergencies that stay on the screen until its NO_ERROR: reports of an attack.
REPORTED = ("INTRUSION", "NMT_REFUSED")
FAULT_PREFIX = "FAULT_"

# CANopen practice: a consumer waits a few producer periods before calling a node lost,
# so one late or dropped heartbeat does not flash a fault on the screen.
HEARTBEAT_TIMEOUT_CYCLES = 3
# A status frame is stale after this many of its own periods ...
STATUS_TIMEOUT_CYCLES = 5
# ... but never sooner than one display cycle: the screen refreshes no faster, so a
# shorter watchdog would only make the fault flicker between two refreshes.
MIN_STATUS_TIMEOUT_CYCLES_OF_HMI = 1

MS_TO_KMH = 3.6
# The button held this long sends an NMT RESET_NODE to all nodes: long enough that no
# press to count, nor a bump on the handlebar, resets a scooter by accident.
LONG_PRESS_S = 2.0


@dataclass(frozen=True)
class HmiView:
    """What the scooter's LCD shows now. None means "no data" (never received, or stale)."""

    speed_kmh: float | None  # R·mean(ω_L, ω_R) over the fresh wheel status frames
    tilt_deg: float | None  # MASTER_STATUS.PITCH, + = forward
    # MASTER_STATUS.STATE by its VAL_ name, or STOPPED; None when the master is missing.
    master_state: str | None
    faults: list[str] = field(default_factory=list)  # active faults: the module docstring
    alive: dict[str, bool] = field(default_factory=dict)  # node → heartbeat present
    last_emcy: dict[str, str] = field(default_factory=dict)  # node → last ERROR_CODE name
    emcy_counts: dict[str, int] = field(default_factory=dict)  # node → error EMCYs so far
    button_presses: int = 0  # since power-up (not wrapped; HMI_STATUS sends it mod 16)
    frames_seen: int = 0  # every frame handed to the board, good or bad
    button_pressed: bool = False  # the button's level now
    master_lost: bool = False  # HMI_STATUS.FAULT_MASTER_LOST: its status missing
    nmt: dict[str, str] = field(default_factory=dict)  # node → its heartbeat's (unverified)
    bad_frames: int = 0  # frames the runtime flagged (CRC, range, repeated counter …)
    unverified: dict[str, int] = field(default_factory=dict)  # node → frames failing MAC


def _choices(codec: Codec, message: str, signal: str) -> dict[int, str]:
    """The VAL_ table of `message.signal`: raw number → name."""
    choices = codec.message(message).get_signal_by_name(signal).choices or {}
    return {int(raw): str(name) for raw, name in choices.items()}


def _choice_value(codec: Codec, message: str, signal: str, name: str) -> int:
    for raw, text in _choices(codec, message, signal).items():
        if text == name:
            return raw
    raise KeyError(f"{message}.{signal} has no choice {name!r}: the DBC changed")


def _cycle_s(codec: Codec, message: str) -> float:
    cycle = codec.cycle_ms(message)
    if not cycle:
        raise ValueError(f"{message} has no GenMsgCycleTime in the DBC; the HMI needs one")
    return cycle / 1000.0


def _clamp_to_signal(codec: Codec, message: str, signal: str, value: float) -> float:
    """`value` limited to the DBC range: the codec refuses out-of-range values, and a
    saturated reading (a tilt beyond 180°) is still the right thing to show."""
    sig = codec.message(message).get_signal_by_name(signal)
    if sig.minimum is not None:
        value = max(value, float(sig.minimum))
    if sig.maximum is not None:
        value = min(value, float(sig.maximum))
    return value


@dataclass
class _StatusFeed:
    """One watched status frame: its latest good signals, and whether it went stale.

    Armed by its first good frame: a status never received is "no data", not stale."""

    signals: Mapping[str, float] | None = None
    stale: bool = False
    ticks_at: int = 0  # plant ticks heard when the latest good frame came
    # A new state (STATE, fault bits, DRIVE_MODE) heard once, not yet shown: it shows once a
    # second frame in a row says it, so that one accepted forgery (a 16-bit MAC matches now
    # and then under a brute force) never shows a state its sender is not in.
    pending: tuple[int, ...] | None = None

    def heard(self, signals: Mapping[str, float], state: tuple[str, ...], ticks: int) -> None:
        """A good frame: shown at once if it says the state shown, else once confirmed."""
        said = tuple(int(signals.get(name, 0)) for name in state)
        shown = (
            None
            if self.signals is None
            else tuple(int(self.signals.get(name, 0)) for name in state)
        )
        self.stale, self.ticks_at = False, ticks
        if shown is None or said == shown or said == self.pending:
            self.signals, self.pending = dict(signals), None
        else:
            self.pending = said

    def lapse(self, ticks: int | None) -> None:
        """Its watchdog lapsed; `ticks`: plant ticks heard so far, None without a plant."""
        moved_on = ticks is None or ticks > self.ticks_at
        self.stale = self.signals is not None and moved_on

    def fresh(self) -> Mapping[str, float] | None:
        return None if self.stale else self.signals


class HmiBoard(Board):
    """The HMI: wheel and master status in, HMI_STATUS out (see the module docstring)."""

    node = "HMI"

    def __init__(
        self,
        params: PendulumParams | None = None,
        vehicle: Codec | None = None,
        io: Codec | None = None,
    ) -> None:
        super().__init__()
        self._R = (params or PendulumParams()).R
        self._vehicle = vehicle or Codec(can_db.load_vehicle())
        io = io or Codec(can_db.load_io())
        v = self._vehicle

        self._status_period = _cycle_s(v, STATUS)
        self._heartbeat_timeout = {
            n: HEARTBEAT_TIMEOUT_CYCLES * _cycle_s(v, can_db.heartbeat_name(n)) for n in HEARD_NODES
        }
        min_timeout = MIN_STATUS_TIMEOUT_CYCLES_OF_HMI * self._status_period
        self._watch_timeout = {
            name: max(STATUS_TIMEOUT_CYCLES * _cycle_s(v, name), min_timeout)
            for name in (MASTER_STATUS, *WHEEL_STATUS.values())
        }

        # Names from the DBC, so a renamed or added fault bit shows without a code change.
        self._master_fault_bits = self._fault_bits(MASTER_STATUS)
        self._wheel_fault_bits = {n: self._fault_bits(m) for n, m in WHEEL_STATUS.items()}
        # What a status says of its sender's state, as opposed to its measured values.
        self._state_signals = (
            "STATE",
            "DRIVE_MODE",
            *self._master_fault_bits,
            *self._wheel_fault_bits["WHEEL_L"],
        )
        self._state_names = _choices(v, MASTER_STATUS, "STATE")
        self._display_states = {
            name: raw for raw, name in _choices(v, STATUS, "DISPLAY_STATE").items()
        }
        unshown = set(self._state_names.values()) - set(self._display_states)
        if unshown:
            log.warning("HMI_STATUS.DISPLAY_STATE cannot show master state(s) %s", unshown)
        self._emcy_names = {n: _choices(v, can_db.emcy_name(n), "ERROR_CODE") for n in HEARD_NODES}
        self._nmt_names = {
            n: _choices(v, can_db.heartbeat_name(n), "NMT_STATE") for n in HEARD_NODES
        }
        self._emcy_by_frame = {can_db.emcy_name(n): n for n in HEARD_NODES}
        self._heartbeat_by_frame = {can_db.heartbeat_name(n): n for n in HEARD_NODES}
        self._wheel_by_frame = {m: n for n, m in WHEEL_STATUS.items()}
        self._pressed_raw = _choice_value(io, BUTTON_FRAME, "BUTTON", "PRESSED")
        self._button_on = {
            name: _choice_value(v, STATUS, "BUTTON", name) for name in ("RELEASED", "PRESSED")
        }
        self._presses_modulus = 1 << v.message(STATUS).get_signal_by_name("BUTTON_PRESSES").length

        self._master = _StatusFeed()
        self._wheels = {n: _StatusFeed() for n in WHEEL_STATUS}
        # Not alive until a heartbeat is seen: at power-up the screen knows nothing yet.
        self._alive = dict.fromkeys(WATCHED_NODES, False)
        self._lost = dict.fromkeys(HEARD_NODES, False)
        self._took_over = False  # MASTER_B's EMCY TAKEOVER came: it is the master now
        self._verified: set[str] = set()  # nodes an authenticated frame came from
        self._unverified: dict[str, int] = {}  # node → frames claiming it that failed MAC
        self._unverified_at: dict[str, float] = {}  # node → the latest of them
        self._attack = AttackReport()  # MAC failures at an intrusion's rate: said once
        self._nmt: dict[str, str] = {}
        self._last_emcy: dict[str, str] = {}
        self._emcy_counts: dict[str, int] = {}
        self._no_error = {
            n: _choice_value(v, can_db.emcy_name(n), "ERROR_CODE", "NO_ERROR") for n in HEARD_NODES
        }
        self._stopped_name = "STOPPED"  # MASTER_STATUS.STATE's, and the screen's
        self._wheel_stopped = _choice_value(v, "WHEEL_STATUS_L", "DRIVE_MODE", "STOPPED")
        self._now = 0.0  # the latest time handed to the board
        self._status_by_frame = {MASTER_STATUS: "MASTER", **self._wheel_by_frame}
        self._ticks: int | None = None  # PLANT_TICKs heard; None: no plant on this bus
        self._button = False
        self._pressed_at: float | None = None  # when the button went down, this press
        self._reset_sent = False  # the NMT reset of this press went out
        self.resets_sent = 0  # NMT resets sent (long presses)
        self._presses = 0
        self._frames_seen = 0
        self._bad_frames = 0
        self._invalid: set[str] = set()  # nodes whose status stream is E2E INVALID
        self._duplicates: set[str] = set()  # nodes seen twice (latched)

    def _fault_bits(self, message: str) -> list[str]:
        return [
            s.name
            for s in self._vehicle.message(message).signals
            if s.name.startswith(FAULT_PREFIX)
        ]

    # -- the Board contract -------------------------------------------------------------

    def tasks(self) -> Mapping[str, float]:
        return {STATUS: self._status_period}

    def watches(self) -> Mapping[str, float]:
        return dict(self._watch_timeout)

    def supervised(self) -> frozenset[str]:
        return frozenset({MASTER_STATUS, *WHEEL_STATUS.values()})

    def _node_of_status(self, name: str) -> str | None:
        return "MASTER" if name == MASTER_STATUS else self._wheel_by_frame.get(name)

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        node = self._node_of_status(name)
        if node is not None:
            self._invalid.add(node)
            log.warning("HMI: %s is INVALID (%s): not shown", name, cause)
        return []

    def on_e2e_valid(self, name: str, now: float) -> list[Frame]:
        node = self._node_of_status(name)
        if node is not None:
            self._invalid.discard(node)
        return []

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        if not proven:
            return []  # an impostor's heartbeats: the master and the wheels report it
        if node not in self._duplicates:
            self._duplicates.add(node)
            log.warning("HMI: a second %s on the bus (%s)", node, name)
            if node == self.node:
                self.nmt = NmtState.PRE_OPERATIONAL  # its own id taken: no process data
        return []

    def heartbeats(self) -> Mapping[str, float]:
        return dict(self._heartbeat_timeout)  # shown only, never acted on

    def start(self, now: float) -> list[Frame]:
        self.nmt = NmtState.OPERATIONAL
        return []

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        self._frames_seen += 1
        self._now = now
        if rx.fault is not None or not rx.usable:
            # A bad frame's values may be garbage (or absent): count it, show nothing of it.
            self._bad_frames += 1
            log.debug("HMI: ignoring bad %s (%s)", rx.frame.name, rx.fault)
            if rx.fault == REASON_AUTH:
                return self._not_verified(rx.frame.name, now)
            return []
        frame = rx.frame
        name, signals = frame.name, frame.signals
        node = self._status_by_frame.get(name) or self._emcy_by_frame.get(name)
        if node is not None:
            if name == MASTER_STATUS and rx.source == STANDBY:
                self._took_over = True  # its MASTER_STATUS, under its own data ID
                node = STANDBY
            self._verified.add(node)
        if frame.bus == IO:
            if name == TICK_FRAME:
                self._ticks = (self._ticks or 0) + 1
            elif name == BUTTON_FRAME:
                return self._on_button(int(signals["BUTTON"]) == self._pressed_raw, now)
            return []
        if name == MASTER_STATUS:
            self._heard(self._master, signals)
        elif name in self._wheel_by_frame:
            self._heard(self._wheels[self._wheel_by_frame[name]], signals)
        elif name in self._heartbeat_by_frame:
            node = self._heartbeat_by_frame[name]
            # The runtime calls on_node_back only after a lapse; the first heartbeat of a
            # node seen in time shows up here only. What it says is shown, unverified.
            self._alive[node], self._lost[node] = True, False
            state = int(signals["NMT_STATE"])
            self._nmt[node] = self._nmt_names[node].get(state, str(state))
        elif name in self._emcy_by_frame:
            node = self._emcy_by_frame[name]
            code = int(signals["ERROR_CODE"])
            self._last_emcy[node] = self._emcy_names[node].get(code, f"0x{code:04X}")
            if code != self._no_error[node]:
                self._emcy_counts[node] = self._emcy_counts.get(node, 0) + 1
            if node == STANDBY and code == takeover_code():
                self._took_over = True
        return []

    def _not_verified(self, name: str, now: float) -> list[Frame]:
        """A frame claiming a node's status or emergency failed its MAC: show none of it,
        say so on the screen, and on the bus once they come at an intrusion's rate."""
        node = self._status_by_frame.get(name) or self._emcy_by_frame.get(name)
        if node is None:
            return []
        if node not in self._unverified_at or now - self._unverified_at[node] > NOT_VERIFIED_S:
            log.warning("HMI: %s failed its MAC: not shown (a sender without the key?)", name)
        self._unverified[node] = self._unverified.get(node, 0) + 1
        self._unverified_at[node] = now
        if not self._attack.failed(name, now):
            return []
        return [self._emergency("INTRUSION", about=node)]

    def _emergency(self, code: str, about: str | None = None) -> Frame:
        """EMCY_HMI: the HMI reports an attack on what it shows (never a fault of its own:
        register 0)."""
        return Frame(
            VEHICLE,
            can_db.emcy_name(self.node),
            {
                "ERROR_CODE": code,
                "ERROR_REGISTER": 0,
                "FAULT_NODE": 0 if about is None else can_db.NODE_IDS[about],
                "FAULT_DETAIL": "AUTH" if code == "INTRUSION" else "NONE",
            },
        )

    def _heard(self, feed: _StatusFeed, signals: Mapping[str, float]) -> None:
        feed.heard(signals, self._state_signals, self._ticks or 0)

    def _on_button(self, pressed: bool, now: float) -> list[Frame]:
        if pressed and not self._button:
            self._presses += 1
            self._pressed_at, self._reset_sent = now, False
        self._button = pressed
        if not pressed or self._pressed_at is None or self._reset_sent:
            return []
        if now - self._pressed_at < LONG_PRESS_S or self.nmt is not NmtState.OPERATIONAL:
            return []
        self._reset_sent = True
        self.resets_sent += 1
        log.warning("HMI: button held %.1f s: NMT RESET_NODE to all nodes", now - self._pressed_at)
        return [Frame(VEHICLE, NMT_COMMAND, {"COMMAND": "RESET_NODE", "NODE_ID": NMT_ALL_NODES})]

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        if watched == MASTER_STATUS:
            self._master.lapse(self._ticks)
        elif watched in self._wheel_by_frame:
            self._wheels[self._wheel_by_frame[watched]].lapse(self._ticks)
        return []

    def on_node_lost(self, node: str, now: float) -> list[Frame]:
        if node in self._lost:
            # Shown as lost only if it was heard and did not stop in order.
            heard = node in self._nmt
            if node in self._alive:
                self._alive[node] = False
            self._lost[node] = heard and self._nmt[node] != self._stopped_name
        return []

    def _stopped(self, node: str) -> bool:
        """The node stopped in order: its last authenticated status said so (the master's
        STATE, a wheel's DRIVE_MODE STOPPED)."""
        if node in (PRIMARY, STANDBY):
            signals = self._master.signals
            return signals is not None and (
                self._state_names.get(int(signals["STATE"])) == self._stopped_name
            )
        feed = self._wheels.get(node)
        signals = feed.signals if feed is not None else None
        return signals is not None and int(signals.get("DRIVE_MODE", 0)) == self._wheel_stopped

    def on_node_back(self, node: str, now: float) -> list[Frame]:
        if node in self._alive:
            self._alive[node] = True
        self._lost[node] = False
        return []

    def on_task(self, task: str, now: float) -> list[Frame]:
        self._now = now
        # CANopen: process data only in OPERATIONAL (not before start, not after stop).
        if task != STATUS or self.nmt is not NmtState.OPERATIONAL:
            return []
        over = [self._emergency("NO_ERROR")] if self._attack.over(now) else []
        return [self.status_frame(), *over]

    # -- what it shows ------------------------------------------------------------------

    def _speed_kmh(self) -> float | None:
        # Speed over ground of the axle ≈ R·ω: WHEEL_SPEED is relative to the stator, so
        # the platform's pitch rate is neglected; good enough for a display. With one wheel
        # stale the other alone still gives the speed (exact when going straight).
        fresh = [feed.fresh() for feed in self._wheels.values()]
        speeds = [float(s["WHEEL_SPEED"]) for s in fresh if s is not None]
        if not speeds:
            return None
        return self._R * sum(speeds) / len(speeds) * MS_TO_KMH

    def _tilt_deg(self) -> float | None:
        status = self._master.fresh()
        return None if status is None else math.degrees(float(status["PITCH"]))

    def _active_master(self) -> str:
        """The node whose heartbeat stands for the master's (the module docstring)."""
        return STANDBY if self._took_over else PRIMARY

    def _master_state(self) -> str | None:
        active = self._active_master()
        if self._stopped(active):
            return self._stopped_name
        status = self._master.fresh()
        if status is None:
            return None  # missing: what it was last heard in is no longer its state
        state = int(status["STATE"])
        return self._state_names.get(state, str(state))

    def _master_lost(self) -> bool:
        # Its authenticated status is missing; not after an orderly stop.
        if self._stopped(self._active_master()):
            return False
        return self._master.stale

    def _faults(self) -> list[str]:
        faults: list[str] = []
        feeds = {"MASTER": self._master, **self._wheels}
        bits = {"MASTER": self._master_fault_bits, **self._wheel_fault_bits}
        for node in WATCHED_NODES:
            if self._lost[node] and node in self._verified:
                faults.append(f"{node}:LOST")
            if node in self._duplicates:
                faults.append(f"{node}:DUPLICATE")
            if node in self._invalid:
                faults.append(f"{node}:STATUS_INVALID")
            feed = feeds[node]
            if feed.stale and not self._stopped(node):
                faults.append(f"{node}:STATUS_TIMEOUT")
            signals = feed.fresh()
            if signals is not None:
                faults.extend(
                    f"{node}:{bit.removeprefix(FAULT_PREFIX)}"
                    for bit in bits[node]
                    if int(signals.get(bit, 0))
                )
            faults += self._reported(node)
        if self._lost[STANDBY] and STANDBY in self._verified:
            faults.append(f"{STANDBY}:LOST")
        if STANDBY in self._duplicates:
            faults.append(f"{STANDBY}:DUPLICATE")
        if self._took_over:
            faults.append(f"{STANDBY}:TAKEOVER")  # the primary is gone: no redundancy left
        faults += self._reported(STANDBY)
        if self.node in self._duplicates:
            faults.append(f"{self.node}:DUPLICATE")
        return faults

    def _reported(self, node: str) -> list[str]:
        """What a board reports of an attack (its last emergency), and the frames claiming
        to be it that failed their MAC."""
        out = [f"{node}:{code}" for code in REPORTED if self._last_emcy.get(node) == code]
        at = self._unverified_at.get(node)
        if at is not None and self._now - at <= NOT_VERIFIED_S:
            out.append(f"{node}:NOT_VERIFIED")
        return out

    def view(self) -> HmiView:
        """A snapshot of the screen; its dicts and list are copies, free to keep."""
        return HmiView(
            speed_kmh=self._speed_kmh(),
            tilt_deg=self._tilt_deg(),
            master_state=self._master_state(),
            faults=self._faults(),
            alive=dict(self._alive),
            last_emcy=dict(self._last_emcy),
            emcy_counts=dict(self._emcy_counts),
            button_presses=self._presses,
            frames_seen=self._frames_seen,
            button_pressed=self._button,
            master_lost=self._master_lost(),
            nmt=dict(self._nmt),
            bad_frames=self._bad_frames,
            unverified=dict(self._unverified),
        )

    def status_frame(self) -> Frame:
        """HMI_STATUS with what the screen shows now (0 where it shows "no data")."""
        v = self._vehicle
        speed = self._speed_kmh()
        tilt = self._tilt_deg()
        state = self._master_state()
        signals = {
            "SPEED_KMH": _clamp_to_signal(v, STATUS, "SPEED_KMH", speed or 0.0),
            "TILT_DEG": _clamp_to_signal(v, STATUS, "TILT_DEG", tilt or 0.0),
            # Before the first MASTER_STATUS the master is, as far as anyone knows, in INIT;
            # once it is missing the scooter cannot balance: FAULT, beside FAULT_MASTER_LOST.
            "DISPLAY_STATE": self._display_states.get(
                state or ("FAULT" if self._master_lost() else "INIT"), 0
            ),
            "BUTTON": self._button_on["PRESSED" if self._button else "RELEASED"],
            "FAULT_MASTER_LOST": int(self._master_lost()),
            "BUTTON_PRESSES": self._presses % self._presses_modulus,
        }
        return Frame(VEHICLE, STATUS, signals)
