"""The hot-standby master (issue 12 §6), as Segway's redundant balance boards.

A second master board, node MASTER_B (id 5: HEARTBEAT_MASTER_B 0x705, EMCY_MASTER_B
0x085), wrapping a `MasterBoard` of its own: it reads the same IMU and potentiometer
samples and the same wheel status frames as the primary, and runs the same estimators and
controller on them, warm, every period, so that at a takeover its state is the primary's
(same inputs, same deterministic code). Its outputs are held back: before a takeover
nothing of MASTER's (TORQUE_CMD, MASTER_STATUS, MASTER_ADAPT, MASTER_YAW, EMCY_MASTER)
leaves it; only its own heartbeat does, so the wheels and the HMI know it is there.

Takeover, on authenticated evidence only: the standby listens to the primary's TORQUE_CMD
(authenticated: a forged or replayed one fails its MAC and is no sign of life; heartbeats,
EMCY and NMT carry no proof of the primary's state and are not read for it). At each of its
own control periods it compares the tick its command answers with the tick the primary's
newest command answered (their counters, tick mod 16); `TAKEOVER_BEHIND_TICKS` (3) behind,
the commands of the two ticks before missing, it takes over: that period's TORQUE_CMD goes
out, then EMCY_MASTER_B TAKEOVER with FAULT_NODE MASTER (who took over from whom), and from
then on everything the wrapped master sends goes out (its emergencies as EMCY_MASTER_B).
Counting by tick rather than by arrival, a primary command still unread in its socket at
its period (a loaded host) is no silence. So the primary's last command answered tick j and
the standby's first answers tick j + 3, 15 ms and its own period's latency after the
primary's last: the wheels' 3-period command timeout may lapse a few ms before it comes
(zero torque, TORQUE_CMD_TIMEOUT, then NO_ERROR with the standby's first command; no fall,
docs/faults.md). The TORQUE_CMD counter is the tick mod 16 in either master, so the
standby's continues the primary's sequence: the wheels' E2E supervision sees a short gap (a
sender that skipped periods), not a second stream; MASTER_STATUS's counter is continued
from the primary's last one. The standby's frames of MASTER's messages carry a MAC under
its own SecOC data ID (`can_db.secoc`), so every receiver, and a log read with the key, can
tell which master sent a command.

It takes over only while the primary was commanding BALANCE (its last authenticated
command; not before its first, not after it switched the wheels OFF or to FAULT_STOP: the
end of a ride is no master loss), only if its own master has no fault (else a takeover
would only command zero torque, as the wheels' watchdog does anyway), and counts only
periods whose samples it read in time (age below one period): a standby that stalled reads
its io backlog before the vehicle frames queued with it, and the primary's commands among
those are not read yet; counting such periods would be a takeover by its own stall.

After a takeover it ignores TORQUE_CMD (on the loopback fallback it hears its own). A
primary that only stalled (a loaded host stops a process for tens of ms) comes back to a
standby in command: run with a standby beside it, the primary is a `PrimaryMasterBoard`,
which yields at the first authenticated TORQUE_CMD of the standby's data ID or at its
authenticated EMCY TAKEOVER, whichever it reads first: it sends nothing of MASTER's any
more and its heartbeat says PRE_OPERATIONAL. So that two masters never command at once, a
primary whose own commands were 2.5 periods apart or more (it stalled: the standby may
have taken over) sends none for `HOLD_PERIODS` (2), reading what the standby sent
meanwhile, and commands again only if it saw none. A forged
TAKEOVER, heartbeat or NMT frame fails its MAC or proves nothing, and changes neither
board. A plain MasterBoard (no standby configured) would instead go to FAULT on the
duplicate and command zero torque, against the standby's stream.

Real time only: in lock-step time is the plant's tick, and the plant waits for the drives,
which wait for the master's command: a master that stops stops the clock, so there is no
silence to count (`escooter run` refuses master_standby in lock-step).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping

import can_db
from can_db import NODE_IDS, emcy_name, heartbeat_name
from firmware.boards.attack_report import AttackReport
from firmware.boards.base import VEHICLE, Board, Frame, NmtState, Received
from firmware.boards.master import SAMPLES, MasterBoard
from firmware.boards.nmt_control import NMT_COMMAND, REFUSAL, NmtGate
from firmware.boards.redundancy import PRIMARY, STANDBY, TAKEOVER, takeover_code

log = logging.getLogger(__name__)

# It takes over at a control period of its own whose tick the newest primary command it has
# heard is this many ticks behind: the commands of the two ticks before are missing (the
# one before may still wait unread in its socket on a loaded host; two never do).
TAKEOVER_BEHIND_TICKS = 3
# A primary whose own commands were this many periods apart may have been replaced: it
# holds its commands for `HOLD_PERIODS`, reading what the standby sent meanwhile.
YIELD_CHECK_PERIODS = TAKEOVER_BEHIND_TICKS - 0.5
HOLD_PERIODS = 2
# A period counts toward the silence only if its sample was read within this many periods
# of being sent (see the module docstring).
IN_TIME_PERIODS = 1.0
COMMAND = "TORQUE_CMD"
# What only the master that commands sends (the standby's after its takeover).
MASTER_FRAMES = frozenset({COMMAND, "MASTER_STATUS", "MASTER_ADAPT", "MASTER_YAW"})
COMMAND_COUNTER = "TORQUE_CMD_COUNTER"
STATUS = "MASTER_STATUS"
STATUS_COUNTER = "MASTER_STATUS_COUNTER"
COUNTER_MODULO = can_db.counter_modulo("WHEEL_STATUS_L")
MODE_BALANCE = 1
PRIMARY_EMCY, STANDBY_EMCY = emcy_name(PRIMARY), emcy_name(STANDBY)


@functools.cache
def primary_inputs() -> frozenset[str]:
    """Every message the primary receives, by the DBCs (its samples, the wheels' frames)."""
    names = set()
    for db in (can_db.load_vehicle(), can_db.load_io()):
        for message in db.messages:
            if PRIMARY in message.receivers or any(PRIMARY in s.receivers for s in message.signals):
                names.add(message.name)
    return frozenset(names)


class StandbyMasterBoard(Board):
    """MASTER_B: a `MasterBoard` run warm, its outputs held back until it takes over."""

    node = STANDBY

    def __init__(self, master: MasterBoard) -> None:
        super().__init__()
        self.master = master
        self._period_s = 1.0 / master.config.controller.rate_hz
        self.behind_ticks = 0  # at its last period: how far behind the primary's newest is
        self.took_over_at: float | None = None
        self._armed = False  # the primary commands BALANCE: its silence drops the rider
        self._primary_counter: int | None = None  # the tick its newest command answers
        self._primary_at = 0.0  # when that command was read
        self._sample_age = 0.0  # of the latest IMU sample handed to the master
        self._status_counter: int | None = None  # the primary's last MASTER_STATUS counter
        self._refused = False  # a takeover was due but its own master had a fault
        self._attack = AttackReport()  # its NMT refusals: once per flood, then NO_ERROR
        self._nmt = NmtGate(self.node, self._attack)

    @property
    def took_over(self) -> bool:
        return self.took_over_at is not None

    # -- what the wrapped master needs, and the primary's frames -------------------------

    def tasks(self) -> Mapping[str, float]:
        return self.master.tasks()

    def watches(self) -> Mapping[str, float]:
        return self.master.watches()

    def supervised(self) -> frozenset[str]:
        return self.master.supervised()

    def listens(self) -> frozenset[str]:
        return primary_inputs() | {COMMAND, STATUS}

    def background_buses(self) -> frozenset[str]:
        return self.master.background_buses()

    def wake_on_background(self) -> bool:
        return self.master.wake_on_background()

    # -- the Board contract ---------------------------------------------------------------

    def start(self, now: float) -> list[Frame]:
        out = self.master.start(now)
        self.nmt = NmtState.OPERATIONAL
        return self._pass(out)

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        name = rx.frame.name
        if name == COMMAND:
            self._primary_command(rx, now)
            return []
        if name == STATUS:
            if rx.fault is None and rx.source != STANDBY and not self.took_over:
                self._status_counter = int(rx.frame.signals[STATUS_COUNTER])
            return []
        if name == NMT_COMMAND:
            return self._on_nmt(rx, now)
        if name == SAMPLES[0]:
            self._sample_age = rx.age
        return self._after(self.master.on_frame(rx, now), now)

    def on_task(self, task: str, now: float) -> list[Frame]:
        out = self._pass(self.master.on_task(task, now))
        if self._attack.over(now) and not self.master.faults:
            no_error = {**REFUSAL, "ERROR_CODE": "NO_ERROR", "FAULT_DETAIL": "NONE"}
            out.append(Frame(VEHICLE, STANDBY_EMCY, no_error))  # the NMT flood is over
        return out

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_timeout(watched, now))

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_e2e_invalid(name, cause, now))

    def on_e2e_valid(self, name: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_e2e_valid(name, now))

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        """Its own id used by another sender: not operational, never to take over (its
        master goes to FAULT, which rules a takeover out)."""
        if node == self.node and proven:
            self.nmt = NmtState.PRE_OPERATIONAL
            self._armed = False
        return self._pass(self.master.on_duplicate(name, node, now, proven))

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_bus_lost(bus, now))

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_bus_back(bus, now))

    def stop(self, now: float) -> list[Frame]:
        """Zero torque, MODE OFF, only if it commands the wheels; a standby just stops."""
        out = self.master.stop(now)
        self.nmt = NmtState.STOPPED
        return self._pass(out)

    # -- NMT (no MAC: refused while balancing) ---------------------------------------------

    @property
    def balancing(self) -> bool:
        """The scooter balances: the primary commands BALANCE, or this board does."""
        return self.master.balancing if self.took_over else self._armed

    def _on_nmt(self, rx: Received, now: float) -> list[Frame]:
        command, refused = self._nmt.admit(rx, self.balancing, now)
        if refused:
            return [self._nmt.refusal()]
        if command is None:
            return []
        if command in NmtGate.RESETS:
            self._refused = False
            self.nmt = NmtState.OPERATIONAL
            return [Frame(VEHICLE, heartbeat_name(self.node), {"NMT_STATE": int(NmtState.BOOT)})]
        self.nmt = NmtGate.state_after(command)
        return []

    # -- the takeover ---------------------------------------------------------------------

    def _primary_command(self, rx: Received, now: float) -> None:
        if self.took_over or rx.fault is not None or rx.source == STANDBY:
            return  # its own echo, a repeat, or a frame that failed its MAC: no sign of life
        self._primary_counter = int(rx.frame.signals[COMMAND_COUNTER])
        self._primary_at = now
        # Only the primary's authenticated command arms or disarms the takeover.
        self._armed = int(rx.frame.signals["MODE"]) == MODE_BALANCE

    def _after(self, out: list[Frame], now: float) -> list[Frame]:
        """The master's frames of one input; a control period among them is one period of
        the takeover count."""
        period = next((f for f in out if f.name == COMMAND and COMMAND_COUNTER in f.signals), None)
        takeover = []
        if period is not None and not self.took_over:
            takeover = self._count(int(period.signals[COMMAND_COUNTER]), now)
        return self._pass(out) + takeover

    def _count(self, counter: int, now: float) -> list[Frame]:
        """Its own control period answering tick `counter` (mod 16): take over if the
        primary's newest command is `TAKEOVER_BEHIND_TICKS` behind it."""
        if self._sample_age > IN_TIME_PERIODS * self._period_s:
            return []  # read late: the vehicle frames sent meanwhile are not read yet
        if not self._armed or self.nmt is not NmtState.OPERATIONAL:
            self.behind_ticks = 0
            return []
        assert self._primary_counter is not None  # armed by a command
        self.behind_ticks = (counter - self._primary_counter) % COUNTER_MODULO
        if now - self._primary_at > COUNTER_MODULO // 2 * self._period_s:
            self.behind_ticks = COUNTER_MODULO // 2  # silent long enough for the counter to wrap
        if self.behind_ticks < TAKEOVER_BEHIND_TICKS:
            return []
        if self.master.faults:
            if not self._refused:
                self._refused = True
                log.error(
                    "%s: the primary's commands stopped, but this board has faults (%s): "
                    "no takeover",
                    self.node,
                    ", ".join(sorted(self.master.faults)),
                )
            return []
        self.took_over_at = now
        log.warning(
            "%s: the newest TORQUE_CMD of %s answers a tick %d periods back: taking over",
            self.node,
            PRIMARY,
            self.behind_ticks,
        )
        return [
            Frame(
                VEHICLE,
                STANDBY_EMCY,
                {
                    "ERROR_CODE": TAKEOVER,
                    "ERROR_REGISTER": 1,
                    "FAULT_NODE": NODE_IDS[PRIMARY],
                    "FAULT_DETAIL": "NONE",
                },
            )
        ]

    def _pass(self, out: list[Frame]) -> list[Frame]:
        """Held back before the takeover; after it, MASTER's frames as they are, its
        emergencies under this node's id, MASTER_STATUS's counter continued once."""
        if not self.took_over:
            return []
        passed = []
        for frame in out:
            if frame.name == PRIMARY_EMCY:
                frame = Frame(frame.bus, STANDBY_EMCY, frame.signals)
            elif frame.name == STATUS and self._status_counter is not None:
                counter = (self._status_counter + 1) % COUNTER_MODULO
                frame = Frame(frame.bus, STATUS, {**frame.signals, STATUS_COUNTER: counter})
                self._status_counter = None  # the runtime's counter follows it from here
            passed.append(frame)
        return passed


class PrimaryMasterBoard(Board):
    """MASTER with a hot standby beside it: a `MasterBoard` that yields to MASTER_B's
    takeover (the module docstring) instead of fighting it."""

    node = PRIMARY

    def __init__(self, master: MasterBoard) -> None:
        super().__init__()
        self.master = master
        self._period_s = 1.0 / master.config.controller.rate_hz
        self.yielded_at: float | None = None
        self._commanded_at: float | None = None  # its latest control period's command
        self.held_periods = 0  # periods held back after a silence (the module docstring)
        self._held_left = 0  # periods of the hold still to come

    @property
    def yielded(self) -> bool:
        return self.yielded_at is not None

    def tasks(self) -> Mapping[str, float]:
        return self.master.tasks()

    def watches(self) -> Mapping[str, float]:
        return self.master.watches()

    def supervised(self) -> frozenset[str]:
        return self.master.supervised()

    def listens(self) -> frozenset[str]:
        return self.master.listens() | {STANDBY_EMCY, COMMAND}

    def background_buses(self) -> frozenset[str]:
        return self.master.background_buses()

    def wake_on_background(self) -> bool:
        return self.master.wake_on_background()

    def start(self, now: float) -> list[Frame]:
        out = self.master.start(now)
        self.nmt = self.master.nmt
        return self._pass(out, now)

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        name = rx.frame.name
        if name == STANDBY_EMCY:
            # EMCY frames carry a MAC: a forged TAKEOVER fails it (rx.fault "auth").
            code = rx.frame.signals.get("ERROR_CODE") if rx.fault is None else None
            if code is not None and int(code) == takeover_code():
                self._yield(now, "its EMCY TAKEOVER")
            return []
        if name == COMMAND:
            if rx.fault in (None, "repeated") and rx.source == STANDBY:
                self._yield(now, "its TORQUE_CMD")
            return []
        return self._pass(self.master.on_frame(rx, now), now)

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        if node == self.node and name in MASTER_FRAMES:
            if proven:  # the standby commands: MASTER's frames are its
                self._yield(now, f"its {name}")
            return []  # unauthenticated: its TORQUE_CMD, authenticated, will tell
        return self._pass(self.master.on_duplicate(name, node, now, proven), now)

    def _yield(self, now: float, seen: str) -> None:
        if self.yielded:
            return
        self.yielded_at = now
        self.nmt = NmtState.PRE_OPERATIONAL
        log.warning(
            "%s: %s has taken over (%s seen): this board no longer commands", PRIMARY, STANDBY, seen
        )

    def _pass(self, out: list[Frame], now: float) -> list[Frame]:
        if self.yielded:
            return []
        self.nmt = self.master.nmt
        if not any(f.name == COMMAND and COMMAND_COUNTER in f.signals for f in out):
            return out
        silent = self._commanded_at is not None and (
            now - self._commanded_at > YIELD_CHECK_PERIODS * self._period_s
        )
        self._commanded_at = now
        if self._held_left:
            self._held_left -= 1
        elif silent:
            # Back from a silence the standby takes over in: its first commands may be in
            # flight, so this board sends none until it has had time to read them.
            self._held_left = HOLD_PERIODS - 1
            log.warning(
                "%s: silent for more than %.1f control periods: holding %d periods to see "
                "whether %s took over",
                PRIMARY,
                YIELD_CHECK_PERIODS,
                HOLD_PERIODS,
                STANDBY,
            )
        else:
            return out
        self.held_periods += 1
        return [f for f in out if f.name not in MASTER_FRAMES]

    def on_task(self, task: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_task(task, now), now)

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_timeout(watched, now), now)

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_e2e_invalid(name, cause, now), now)

    def on_e2e_valid(self, name: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_e2e_valid(name, now), now)

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_bus_lost(bus, now), now)

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        return self._pass(self.master.on_bus_back(bus, now), now)

    def stop(self, now: float) -> list[Frame]:
        """Zero torque, MODE OFF, unless the standby commands (it switches them off)."""
        out = self._pass(self.master.stop(now), now)
        self.nmt = NmtState.STOPPED
        return out
