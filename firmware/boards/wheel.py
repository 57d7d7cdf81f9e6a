"""The wheel driver board (slave 1 or 2): TORQUE_CMD in, motor drive out, encoder in,
WHEEL_STATUS and WHEEL_POS out. Wraps `firmware.wheel_driver.WheelDriver`.

Each encoder sample ENCODER_x(k) is answered with WHEEL_STATUS_x and WHEEL_POS_x (rolling
counter k mod 16). A valid TORQUE_CMD goes to the motor at once (MOTOR_DRIVE_x, tagged with
the tick whose samples it answers, so the plant measures the chain's latency), and the
status of tick k goes out behind the drive answering k's command: the master runs tick
k + 1 with it (the statuses of the tick before, as in lock-step), and sent at the sample it
would take a core from the master's control period at the moment k's samples wake both
boards, on the chain. A status whose command does not come goes out with the next sample;
while no command comes (none applied for two periods, timed out, safe, the vehicle bus
lost) it goes out at the sample. A repeated tick is answered from the cache. This is the
board as a dsPIC runs it; the lock-step clock runs it as
`firmware.runtime.lockstep.wheel.LockstepWheel`, which drives each encoder sample with the
command of a fixed number of ticks before, and sends the status with it.

Safety (the fault model, docs/faults.md): presence and authority come only from
authenticated frames. The master is judged by its TORQUE_CMD stream alone (a MAC that
verifies; the primary's or, after a takeover, the hot standby's under its own data ID);
heartbeats, EMCY and NMT frames carry no proof and arm, disarm or lapse nothing. The
command watchdog is armed by the first valid TORQUE_CMD in MODE BALANCE, as ODrive's axis
watchdog only matters in closed-loop control; only a valid command in MODE OFF (or `stop`)
disarms it. Armed, no valid TORQUE_CMD for `COMMAND_TIMEOUT_PERIODS` control periods while
the drive loop runs (an encoder sample within the last two periods: the loop that checks
the watchdog is clocked by the encoder, as ODrive checks its watchdog in its control loop)
→ zero torque at once (a wheel never holds a torque nobody commands), the fault CMD_TIMEOUT
active (FAULT_CMD_TIMEOUT in every WHEEL_STATUS) and an emergency TORQUE_CMD_TIMEOUT about
the master. The next valid command clears the active fault (an emergency NO_ERROR says so
once nothing is active) and the wheel drives it: a master that stalled for a moment, or
the standby that took over, is followed. The history is what was sent: the emergency
frames, and their count by code in `fault_history`. A rejected TORQUE_CMD (MAC, range,
counter) is counted, ignored, and FAULT_CMD_BAD is set in the next status frame only
("since the last status frame"); failing their MAC at an intrusion's rate
(`firmware.boards.attack_report`), an emergency INTRUSION says so once per attack.

NMT (`firmware.boards.nmt_control`): a command for this wheel's node id or 0 is refused
while it balances (armed, following BALANCE commands), with an emergency NMT_REFUSED once
per flood; at rest it is acted on as CiA 301 says. A reset (RESET_NODE,
RESET_COMMUNICATION) clears the latched faults (a duplicate id, the bus error of a bus that
is back), restarts the NMT state machine (a boot-up heartbeat, then OPERATIONAL), sends
NO_ERROR once nothing is active and leaves the watchdog disarmed until the next valid
command arms it; the held command is zero and, in lock-step, the first `delay_periods`
drives are zero, as at power-up. STOP and ENTER_PRE_OPERATIONAL stop it following commands
(zero torque) until START or a reset.

E2E (issue 12 §1, `firmware.runtime.e2e_supervision`): TORQUE_CMD is supervised; while its
stream is INVALID the wheel drives zero, FAULT_CMD_BAD stays set, and an emergency
BAD_FRAME names the cause (FAULT_DETAIL); VALID again clears it. In real time a command
that answers samples more than two encoder periods old (or waited on the bus longer than
the watchdog) is never applied. A frame of this board's id from another sender, proven by
authenticated frames, is a duplicate node id: latched safe, an emergency DUPLICATE_NODE_ID,
and with its own id taken the board leaves OPERATIONAL; unproven (a heartbeat, a replay),
it is only reported.

A bus lost (`on_bus_lost`) → zero torque at once, not ramped (a dead bus brings no newer
command, and the old one is stale), FAULT_BUS_ERROR set (it stays set: the DBC's "error
passive or recovered from bus-off") and an emergency BUS_ERROR on the vehicle bus if that
still works. While the vehicle bus is lost commands are ignored and every encoder sample
drives zero; once it is back an emergency BUS_OFF_RECOVERED says so, and the board follows
the next valid command (the master, having missed this board's statuses, has gone to
FAULT and commands zero).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

from can_db import NODE_IDS, counter_modulo, emcy_name, heartbeat_name
from can_db.frames import tick_low
from can_db.spec import REASON_AUTH
from firmware.boards.attack_report import AttackReport
from firmware.boards.base import IO, VEHICLE, Board, Frame, NmtState, Received
from firmware.boards.nmt_control import NMT_COMMAND, NmtGate
from firmware.boards.redundancy import PRIMARY
from firmware.wheel_driver import Fault, WheelDriver, WheelDriverConfig

log = logging.getLogger(__name__)

COUNTER_MODULO = counter_modulo("TORQUE_CMD")  # and WHEEL_STATUS/POS's (test_can_db)
# The master is judged by its authenticated command stream alone: this many control
# periods without a valid TORQUE_CMD is a master lost (zero torque at once, an emergency),
# whatever any heartbeat says.
COMMAND_TIMEOUT_PERIODS = 3
# ... at the default control rate, for the host tools that judge a run's stalls.
COMMAND_TIMEOUT_S = COMMAND_TIMEOUT_PERIODS / WheelDriverConfig().rate_hz
# The drive loop runs while its last encoder sample is at most this many periods old; a
# command watchdog lapsing while it does not (the plant stopped: no motor to drive) is no
# fault, as a watchdog checked in the control loop is not checked when the loop stops.
DRIVE_LOOP_ALIVE_PERIODS = 2
# A command older than this many periods (the samples it answers, against the latest
# encoder sample) is never applied: after a stall of the master or of this board it
# answers samples the plant has long moved past.
FRESHNESS_PERIODS = 2
AHEAD_TICKS = 4  # a command this far ahead of the encoder samples read overtook them
# EMCY FAULT_DETAIL of the E2E cause that made TORQUE_CMD INVALID (the DBC's VAL_ table).
E2E_DETAIL = {
    "wrong_sequence": "WRONG_SEQUENCE",
    "no_new_data": "NO_NEW_DATA",
    "repeated": "COUNTER_REPEATED",
}
MODE_OFF, MODE_BALANCE = 0, 1
STOPPED = 3  # WHEEL_STATUS.DRIVE_MODE of the last status of a driver stopped in order
# Active faults, by the WHEEL_STATUS bit that shows them (without FAULT_).
CMD_TIMEOUT, CMD_BAD, MASTER_LOST, BUS_ERROR = "CMD_TIMEOUT", "CMD_BAD", "MASTER_LOST", "BUS_ERROR"


@dataclass(frozen=True)
class WheelBoardConfig:
    driver: WheelDriverConfig
    # A command answering samples older than this is never applied (issue 12
    # §1); a bench whose threads cannot hold 10 ms (one process, one GIL) may widen it.
    freshness_periods: int = FRESHNESS_PERIODS


class WheelBoard(Board):
    def __init__(self, config: WheelBoardConfig) -> None:
        super().__init__()
        self.config = config
        self.driver = WheelDriver(config.driver)
        self.suffix = "L" if config.driver.side == "left" else "R"
        self.node = f"WHEEL_{self.suffix}"
        self._tick: int | None = None  # tick of the last encoder sample
        self._status: list[Frame] = []
        self._status_unsent = False  # self._status waits for the drive of its tick
        self._drive: Frame | None = None  # MOTOR_DRIVE of self._tick, once sent
        self._command = 0.0  # latest valid command [N·m]
        self._timed_out = False
        # The command watchdog: armed by a valid BALANCE command, disarmed by a valid MODE
        # OFF (the module docstring); a lapse while disarmed is no fault.
        self._armed = False
        self._mode = MODE_OFF  # MODE of the last valid command
        self._last_sample_at: float | None = None  # time of the last encoder sample
        self.buses_lost: set[str] = set()
        self._bus_fault = False  # latched: the DBC's "error passive or recovered from bus-off"
        # The history: emergency frames sent, by ERROR_CODE name (NO_ERROR not counted).
        self.fault_history: Counter[str] = Counter()
        self.bad_commands = 0
        self.lost_commands = 0
        self.stale_commands = 0  # commands older than the freshness window
        self._applied_at: float | None = None  # when a command was last applied
        self._cmd_invalid = False  # TORQUE_CMD's E2E stream is INVALID: safe, CMD_BAD active
        self._last_bad: str | None = None  # the reason of the last rejected TORQUE_CMD
        # Frames failing their MAC (a rogue sender, a replay) never reach the E2E window,
        # nor do impostors' (unauthenticated frames with a node's id): said once an attack,
        # failures once they come at an intrusion's rate.
        self._attack = AttackReport()
        # NMT node control: refused while balancing, acted on at rest.
        self._nmt = NmtGate(self.node, self._attack)
        # Nodes whose id another sender uses (this board's own, or a second MASTER):
        # latched, safe, not operational with its own id taken.
        self.duplicates: set[str] = set()

    def watches(self) -> Mapping[str, float]:
        return {"TORQUE_CMD": self.command_timeout_s}

    def supervised(self) -> frozenset[str]:
        return frozenset({"TORQUE_CMD"})

    @property
    def command_timeout_s(self) -> float:
        """No valid command for this long: the master is lost."""
        return COMMAND_TIMEOUT_PERIODS * self._period_s

    @property
    def resets(self) -> int:
        """NMT resets acted on."""
        return self._nmt.acted

    @property
    def refused_resets(self) -> int:
        """NMT commands refused: the scooter was balancing."""
        return self._nmt.refused

    def start(self, now: float) -> list[Frame]:
        self.nmt = NmtState.OPERATIONAL
        return []

    @property
    def _period_s(self) -> float:
        """The drive loop's period: one encoder sample."""
        return 1.0 / self.config.driver.rate_hz

    @property
    def armed(self) -> bool:
        """The command watchdog is armed: a lapse now is a fault."""
        return self._armed

    @property
    def balancing(self) -> bool:
        """Following the master's BALANCE commands now (not at rest): what an NMT
        command from the bus, which carries no MAC, may not interrupt."""
        return self._armed and not self._timed_out and self._mode == MODE_BALANCE

    def active_faults(self) -> list[str]:
        """What is wrong now, by WHEEL_STATUS bit name (without FAULT_), in DBC order."""
        fault = self.driver.fault
        active = {
            CMD_TIMEOUT: bool(fault & Fault.COMMAND_TIMEOUT),
            CMD_BAD: bool(fault & Fault.BAD_COMMAND) or self._cmd_invalid,
            MASTER_LOST: PRIMARY in self.duplicates,
            BUS_ERROR: self._bus_fault,
        }
        return [name for name, on in active.items() if on] + (
            ["DUPLICATE_ID"] if self.duplicates else []
        )

    @property
    def safe(self) -> bool:
        """Held at zero torque whatever comes: no command it could trust (the TORQUE_CMD
        stream INVALID, a second node with an id it depends on)."""
        return self._cmd_invalid or bool(self.duplicates)

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        name = rx.frame.name
        if name == f"ENCODER_{self.suffix}":
            self._last_sample_at = now
            return self._check_command_age(now) + self._on_encoder(rx.frame.signals)
        if name == "TORQUE_CMD":
            return self._on_command(rx, now)
        if name == NMT_COMMAND:
            return self._on_nmt(rx, now)
        return []

    def _on_encoder(self, signals: Mapping[str, float]) -> list[Frame]:
        tick = int(signals["TICK_LOW"])
        if tick == self._tick:  # the plant re-sent a tick: answer it again, change nothing
            return self._repeat()
        late = self._unsent_status()  # the last tick's: its command never came
        self._tick = tick
        status = self.driver.read_encoder(int(signals["ENCODER_COUNT"]))
        counter = tick % COUNTER_MODULO
        fault = self.driver.fault
        self._status = [
            Frame(
                VEHICLE,
                f"WHEEL_STATUS_{self.suffix}",
                {
                    "WHEEL_SPEED": status.speed_rad_s,
                    "WHEEL_TORQUE": status.torque_nm,
                    "FAULT_CMD_TIMEOUT": int(bool(fault & Fault.COMMAND_TIMEOUT)),
                    "FAULT_CMD_BAD": int(bool(fault & Fault.BAD_COMMAND) or self._cmd_invalid),
                    "FAULT_MASTER_LOST": int(PRIMARY in self.duplicates),
                    "FAULT_ENCODER": 0,
                    "FAULT_OVERSPEED": 0,
                    "FAULT_BUS_ERROR": int(self._bus_fault),
                    "TORQUE_LIMITED": int(bool(fault & Fault.OVER_RANGE)),
                    "WHEEL_STATUS_COUNTER": counter,
                    "DRIVE_MODE": MODE_BALANCE if not self._timed_out else 0,
                },
            ),
            Frame(
                VEHICLE,
                f"WHEEL_POS_{self.suffix}",
                {"WHEEL_ANGLE": status.angle_rad, "WHEEL_POS_COUNTER": counter},
            ),
        ]
        self.driver.fault &= ~Fault.BAD_COMMAND  # the DBC: "since the last status frame"
        self._drive = None
        self._status_unsent = True
        out = late + ([] if self._holds_status() else self._unsent_status())
        if self._attack.over(self._last_sample_at) and not self.active_faults():
            out.append(self._emergency("NO_ERROR", register=0))
        return out + self._drive_for_sample(tick)

    def _holds_status(self) -> bool:
        """The sample's status waits for the drive answering its tick's command (the
        module docstring) while commands come and are followed: one was applied within
        the last two periods, and the board neither timed out nor is safe."""
        if self._applied_at is None or self._last_sample_at is None:
            return False
        if self._timed_out or self._cannot_follow():
            return False
        return (
            self._last_sample_at - self._applied_at
            <= DRIVE_LOOP_ALIVE_PERIODS * self._period_s + 1e-9
        )

    def _unsent_status(self) -> list[Frame]:
        """The last sample's status if it has not gone out yet, once."""
        if not self._status_unsent:
            return []
        self._status_unsent = False
        return list(self._status)

    def _repeat(self) -> list[Frame]:
        """A re-sent tick's answer: the same frames again."""
        self._status_unsent = False
        return self._status + ([self._drive] if self._drive else [])

    def _drive_for_sample(self, tick: int) -> list[Frame]:
        """What encoder sample `tick` drives: nothing while commands come (each drives the
        motor as it comes), zero when none does: no torque without a fresh command."""
        if self._timed_out or self._cannot_follow():
            self._command = 0.0
            return [self._drive_frame(0.0)]
        return []

    def _cannot_follow(self) -> bool:
        """No command may steer the motor: the vehicle bus is lost (none can come, nor
        can this board's status go out), the board is safe, or NMT stopped it."""
        return VEHICLE in self.buses_lost or self.safe or self._nmt.halted

    def _on_command(self, rx: Received, now: float) -> list[Frame]:
        if rx.fault not in (None, "repeated") or not rx.usable:
            self.bad_commands += 1
            self.driver.fault |= Fault.BAD_COMMAND
            self._last_bad = rx.fault
            if rx.fault == REASON_AUTH and self._attack.failed("TORQUE_CMD", now):
                log.warning("%s: TORQUE_CMD failing its MAC at an intrusion's rate", self.node)
                return [self._emergency("INTRUSION", about=PRIMARY, detail="AUTH")]
            return []
        if self._cannot_follow():
            return []
        if self._stale(rx):
            self.stale_commands += 1  # answers samples long gone: never to the motor
            return []
        self.lost_commands += rx.lost
        signals = rx.frame.signals
        side = f"TORQUE_{self.suffix}"
        mode = int(signals["MODE"])
        command = float(signals[side]) if mode == MODE_BALANCE else 0.0
        counter = int(signals["TORQUE_CMD_COUNTER"])
        valid = self._command_valid(mode) if rx.fault is None else []
        return self._apply(command, counter, rx.fault is not None, now, valid)

    def _apply(
        self, command: float, counter: int, repeated: bool, now: float, valid: list[Frame]
    ) -> list[Frame]:
        """A command to follow (`valid`: what its arrival clears): to the motor at once,
        tagged with the tick whose samples it answers; a repeat changes nothing."""
        if repeated:
            return []
        self._command = command
        self._timed_out = False
        self._applied_at = now
        return [self._drive_frame(command, self._tick_of(counter)), *valid, *self._unsent_status()]

    def _command_valid(self, mode: int) -> list[Frame]:
        """A good (authenticated) TORQUE_CMD came: arm or disarm the watchdog, clear its
        fault. Only such a command arms or disarms it: a heartbeat carries no MAC."""
        self._mode = mode
        if mode == MODE_OFF:
            self._armed = False  # the master switched the bridge off: silence is expected
        elif mode == MODE_BALANCE:
            self._armed = True
        if not self.driver.fault & Fault.COMMAND_TIMEOUT:
            return []
        self.driver.fault &= ~Fault.COMMAND_TIMEOUT
        return self._cleared()

    def _drive_frame(self, command: float, tick: int | None = None) -> Frame:
        demand = self.driver.command(command)
        tick = self._tick if tick is None else tick
        self._drive = Frame(
            IO,
            f"MOTOR_DRIVE_{self.suffix}",
            {"DRIVE_TORQUE": demand, "TICK_LOW": tick_low(tick or 0)},
        )
        return self._drive

    def _tick_of(self, counter: int) -> int:
        """The tick (low 16 bits) whose rolling counter this is: the last encoder tick or
        one before it, or the next one when the command overtook its encoder sample."""
        if self._tick is None:
            return counter
        ahead = (counter - self._tick) % COUNTER_MODULO
        return self._tick + 1 if ahead == 1 else self._tick - (-ahead % COUNTER_MODULO)

    def _stale(self, rx: Received) -> bool:
        """Older than the freshness window: it answers samples more than two encoder
        periods before the latest (its counter is their tick mod 16), or it waited on the
        bus longer than the watchdog (a counter that old may alias)."""
        if rx.age > self.command_timeout_s:
            return True
        if self._tick is None:
            return False
        behind = (self._tick - int(rx.frame.signals["TORQUE_CMD_COUNTER"])) % COUNTER_MODULO
        # Up to AHEAD_TICKS in front: its encoder samples are late or lost, not it.
        return self.config.freshness_periods < behind < COUNTER_MODULO - AHEAD_TICKS

    def _check_command_age(self, now: float) -> list[Frame]:
        """Real time, in the drive loop: no command *applied* for the watchdog's time and two
        periods more is a timeout too. The runtime's watchdog (first, at its deadline) is fed
        by every good frame, a stale one as well; this one only by what reached the motor."""
        if (
            self._applied_at is not None
            and now - self._applied_at
            > self.command_timeout_s + DRIVE_LOOP_ALIVE_PERIODS * self._period_s
        ):
            return self.on_timeout("TORQUE_CMD", now)
        return []

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        """No valid TORQUE_CMD for `COMMAND_TIMEOUT_PERIODS`: the master is lost. If armed
        and driving: zero torque at once, and say so."""
        if self._timed_out or not self._armed or not self._drive_loop_runs(now):
            return []
        self.driver.fault |= Fault.COMMAND_TIMEOUT
        zero = self._go_safe()
        return zero + [self._emergency("TORQUE_CMD_TIMEOUT", about=PRIMARY)]

    def _drive_loop_runs(self, now: float) -> bool:
        if self._last_sample_at is None:
            return False
        return now - self._last_sample_at <= DRIVE_LOOP_ALIVE_PERIODS * self._period_s + 1e-9

    # -- NMT node control (CiA 301) -------------------------------------------------------

    def _on_nmt(self, rx: Received, now: float) -> list[Frame]:
        """An NMT command for this wheel (its node id or 0): refused while balancing, for
        it carries no MAC (`firmware.boards.nmt_control`); at rest acted on as CiA 301
        says."""
        command, refused = self._nmt.admit(rx, self.balancing, now)
        if refused:
            return [self._nmt.refusal()]
        if command is None:
            return []
        if command in NmtGate.RESETS:
            return self.reset(command)
        self.nmt = NmtGate.state_after(command)
        if self._nmt.halted:
            self._armed = False  # stopped in order: its silence is no fault
            return self._go_safe()
        return []

    def reset(self, command: str = "RESET_NODE") -> list[Frame]:
        """NMT RESET_NODE / RESET_COMMUNICATION at rest (the module docstring): clear the
        latched faults and restart as at power-up."""
        faulty = bool(self.active_faults())
        self.duplicates.clear()  # a second node still there is reported again at its next frame
        if not self.buses_lost:
            self._bus_fault = False
        self.driver.fault &= ~(Fault.COMMAND_TIMEOUT | Fault.BAD_COMMAND)
        self._armed = False  # re-armed by the next valid command (docs/faults.md)
        self._command = 0.0
        self._drop_queued(restart=True)
        self._timed_out = True  # no command yet: zero until the next valid one
        self._applied_at = None
        log.warning("%s: NMT %s: latched faults cleared, restarting", self.node, command)
        # CiA 301: the boot-up message (a heartbeat saying BOOT), then autostart.
        self.nmt = NmtState.OPERATIONAL
        out = [Frame(VEHICLE, heartbeat_name(self.node), {"NMT_STATE": int(NmtState.BOOT)})]
        if faulty and not self.active_faults():
            out.append(self._emergency("NO_ERROR", register=0))
        return out

    def _go_safe(self) -> list[Frame]:
        """Zero torque at once (not ramped: no command it holds can be trusted)."""
        self._hold_zero()
        return [] if self._tick is None else [self._drive_frame(0.0)]

    def _hold_zero(self) -> None:
        """Zero from now on, until a valid command (if the board is not safe) follows."""
        self._command = 0.0
        self._drop_queued()
        self._timed_out = True
        self._mode = MODE_OFF

    def _drop_queued(self, restart: bool = False) -> None:
        """Forget the commands held for later drives (`restart`: as at power-up). None are
        in real time, where a command drives at once; the lock-step wheel holds d ticks."""

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        """TORQUE_CMD's stream is INVALID (two senders, a frozen counter, corrupt frames):
        safe, CMD_BAD active, an emergency BAD_FRAME naming the cause."""
        if name != "TORQUE_CMD" or self._cmd_invalid:
            return []
        self._cmd_invalid = True
        detail = E2E_DETAIL.get(cause) or (self._last_bad or "crc").upper()
        return self._go_safe() + [self._emergency("BAD_FRAME", detail=detail)]

    def on_e2e_valid(self, name: str, now: float) -> list[Frame]:
        if name != "TORQUE_CMD" or not self._cmd_invalid:
            return []
        self._cmd_invalid = False
        return self._cleared()

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        """Another sender uses this board's id, or a second MASTER heartbeats: latched safe,
        and with its own id taken this board leaves OPERATIONAL (CANopen's pre-operational:
        its heartbeat says so), as one that saw it at boot never becomes operational.
        Unproven (SecOC on, no authenticated frame shows it): an emergency
        DUPLICATE_NODE_ID (AUTH) once, and nothing else (MasterBoard.on_duplicate)."""
        if not proven:
            if not self._attack.seen(node, now):
                return []
            log.warning("%s: unauthenticated frames with %s's id on the bus", self.node, node)
            about = None if node == self.node else node
            return [self._emergency("DUPLICATE_NODE_ID", about=about, detail="AUTH")]
        if node in self.duplicates:
            return []
        self.duplicates.add(node)
        if node == self.node:
            self.nmt = NmtState.PRE_OPERATIONAL
        about = None if node == self.node else node
        return self._go_safe() + [
            self._emergency("DUPLICATE_NODE_ID", about=about, detail="DUPLICATE_SENDER")
        ]

    def _cleared(self) -> list[Frame]:
        """An active fault went away: NO_ERROR once none is left (CiA 301's error reset)."""
        if self.active_faults():
            return []
        return [self._emergency("NO_ERROR", register=0)]

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        """Zero torque on the motor now; say so on whichever bus still works."""
        self.buses_lost.add(bus)
        self._bus_fault = True
        self._hold_zero()
        return [self._drive_frame(0.0), self._emergency("BUS_ERROR")]

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        self.buses_lost.discard(bus)
        return [self._emergency("BUS_OFF_RECOVERED")]

    def stop(self, now: float) -> list[Frame]:
        """Zero torque, and a last status saying STOPPED (authenticated, for the HMI: a
        heartbeat saying so carries no MAC), twice: the HMI shows a new state once two
        frames in a row say it."""
        super().stop(now)
        self._armed = False
        self._command = 0.0
        self._drop_queued()
        out = [self._drive_frame(0.0)]
        status = next((f for f in self._status if f.name.startswith("WHEEL_STATUS_")), None)
        if status is not None:
            counter = (int(status.signals["WHEEL_STATUS_COUNTER"]) + 1) % COUNTER_MODULO
            for step in (1, 2):
                signals = {
                    **status.signals,
                    "WHEEL_STATUS_COUNTER": (counter + step - 1) % COUNTER_MODULO,
                    "DRIVE_MODE": STOPPED,
                }
                out.append(Frame(VEHICLE, status.name, signals))
        return out

    def _emergency(
        self, code: str, register: int = 1, about: str | None = None, detail: str = "NONE"
    ) -> Frame:
        """An emergency frame; `about`: the node the fault concerns (None: this board);
        `detail`: FAULT_DETAIL by its VAL_ name."""
        if code != "NO_ERROR":
            self.fault_history[code] += 1
        return Frame(
            VEHICLE,
            emcy_name(self.node),
            {
                "ERROR_CODE": code,
                "ERROR_REGISTER": register,
                "FAULT_NODE": 0 if about is None else NODE_IDS[about],
                "FAULT_DETAIL": detail,
            },
        )
