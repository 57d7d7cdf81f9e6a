"""The master board: IMU and potentiometer samples (its ADC, over the I/O bus) and the
wheels' status frames in, TORQUE_CMD out every control period. Wraps
`firmware.master.MasterController`, whose states it reports in MASTER_STATUS
(calibrating → balancing → fault).

One control period runs when the three samples of a tick are in (IMU_ACCEL, IMU_GYRO,
POT_SAMPLE with the same TICK_LOW), with the latest complete status of each wheel.
MASTER_STATUS and MASTER_YAW are a 20 ms task, MASTER_ADAPT a 40 ms one. If the plant
re-sends a tick because a frame was lost, the master answers from its cache. This is the
board as a dsPIC runs it; the lock-step clock runs it as
`firmware.runtime.lockstep.master.LockstepMaster`, which holds samples until the statuses
they pair with are in and sends the reports with the control periods.

Safety: a wheel's authenticated status missing for 3 periods, a tilt beyond 45°, or a bus
lost (`on_bus_lost`: no samples, or no way to command the wheels), and the master goes to
FAULT: zero torque, MODE FAULT_STOP, an emergency frame. FAULT latches once the master has
run a control period: a wheel or a bus that comes back is announced (a bus with an
emergency BUS_OFF_RECOVERED) but does not re-arm the balance loop, which would put torque
on the wheels of a scooter left to fall. Heartbeats carry no MAC, so the master consumes
none: a wheel is present while its authenticated statuses come, whatever any heartbeat
says (docs/security.md).

WHEEL_STATUS_L/R and the IMU sample are E2E supervised (INVALID → FAULT, FAULT_BAD_FRAME,
an emergency BAD_FRAME) and timed out at 3 periods while the rest of the plant runs
(WHEEL_STATUS_TIMEOUT naming the wheel, IMU_TIMEOUT). In real time a sample older than two
periods is skipped and counted (`stale_periods`), not run late: a master back from a stall
sends no burst of old commands, and one stalled past `STALL_FAULT_S` goes to FAULT
(CONTROL_STALL). Another sender of its own id, or a wheel heartbeating twice, is a duplicate
node id (DUPLICATE_NODE_ID; its own id taken: PRE_OPERATIONAL). Statuses failing their MAC
at an intrusion's rate: an emergency INTRUSION naming the wheel, nothing else. NMT commands
(no MAC) are refused while it balances, acted on at rest (`firmware.boards.nmt_control`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

from can_db import NODE_IDS, counter_modulo, emcy_name, heartbeat_name
from can_db.spec import REASON_AUTH
from firmware.boards.attack_report import AttackReport
from firmware.boards.base import VEHICLE, Board, Frame, NmtState, Received
from firmware.boards.nmt_control import NMT_COMMAND, NmtGate
from firmware.boards.sample_watch import IMU_WATCHED, STATUS_TIMEOUT_PERIODS, SampleWatch
from firmware.master import MasterConfig, MasterController, MasterOutput, MasterState
from firmware.samples import STANDSTILL, ImuSample, WheelStatus

log = logging.getLogger(__name__)

# TORQUE_CMD's and the wheels' status counters, one width in the DBC (test_can_db): a
# status and the command of one tick carry the same count.
COUNTER_MODULO = counter_modulo("TORQUE_CMD")
# A control stall this long (its samples skipped as stale) leaves a scooter that was
# unbalanced all along: the balance loop does not pick it up again.
STALL_FAULT_S = 0.3
STATUS_PERIOD_S = 0.02  # MASTER_STATUS and MASTER_YAW (their GenMsgCycleTime)
ADAPT_PERIOD_S = 0.04  # MASTER_ADAPT: ĝ and τ̂ move slowly, and the bus has little room left
HEARD_KEPT = 6  # ticks of wheel status kept, below half the counter's 16
MODE_OFF, MODE_BALANCE, MODE_FAULT_STOP = 0, 1, 2
SAMPLES = ("IMU_ACCEL", "IMU_GYRO", "POT_SAMPLE")
BUS_FAULT = "BUS_"  # + the role, in `faults`
SIDES = ("L", "R")
WHEELS = {"L": "WHEEL_L", "R": "WHEEL_R"}
# A watchdog lapse is judged only if this board heard anything within this many periods
# (else it stalled, its buses holding a backlog, or the plant stopped).
LIVE_PERIODS = 1.5
# A real-time sample older than this many periods is stale: a period skipped, not run late.
FRESHNESS_PERIODS = 2
IMU_TIMEOUT, BAD_FRAME, STALL, DUPLICATE = "IMU_TIMEOUT", "BAD_FRAME", "STALL", "DUPLICATE"
# EMCY FAULT_DETAIL of the E2E cause that made a stream INVALID (the DBC's VAL_ table).
E2E_DETAIL = {
    "wrong_sequence": "WRONG_SEQUENCE",
    "no_new_data": "NO_NEW_DATA",
    "repeated": "COUNTER_REPEATED",
    "error": "CRC",
}


@dataclass(frozen=True)
class MasterBoardConfig:
    controller: MasterConfig
    # The timeout on the wheels' statuses and the IMU (issue 12 §3); a bench whose threads
    # cannot hold 15 ms (one process, one GIL) may widen it to test the logic.
    status_timeout_periods: float = STATUS_TIMEOUT_PERIODS
    # A real-time sample older than this is skipped (issue 12 §5); widened likewise.
    freshness_periods: float = FRESHNESS_PERIODS


class MasterBoard(Board):
    node = "MASTER"

    def __init__(self, config: MasterBoardConfig) -> None:
        super().__init__()
        self.config = config
        self.controller = MasterController(config.controller)
        self.output: MasterOutput | None = None  # of the last control period
        self._samples: dict[str, Mapping[str, float]] = {}
        self._sample_tick: int | None = None
        self._status: dict[str, WheelStatus] = {side: STANDSTILL for side in SIDES}
        # What each wheel reported, by rolling counter: WHEEL_STATUS and WHEEL_POS of one
        # tick make one status (and the lock-step master pairs a tick with the one before).
        self._heard: dict[str, dict[int, dict[str, float]]] = {side: {} for side in SIDES}
        self._tilt_reported = False
        self._done_tick: int | None = None
        self._command: Frame | None = None
        self.faults: set[str] = set()
        # The timeouts of §3 and, in real time, the stale samples of §5.
        self._watch = SampleWatch(SIDES)
        self._last_frame_at: float | None = None  # when this board last heard anything
        self.duplicates: set[str] = set()
        # Attacks said once each: impostors, MAC failures at an intrusion's rate, NMT.
        self._attack = AttackReport()
        self._nmt = NmtGate(self.node, self._attack)  # refused while balancing

    @property
    def _period_s(self) -> float:
        return 1.0 / self.config.controller.rate_hz

    def watches(self) -> Mapping[str, float]:
        timeout = self.config.status_timeout_periods * self._period_s
        return {IMU_WATCHED: timeout, **{f"WHEEL_STATUS_{side}": timeout for side in SIDES}}

    def supervised(self) -> frozenset[str]:
        return frozenset({"IMU_ACCEL", "IMU_GYRO", "WHEEL_STATUS_L", "WHEEL_STATUS_R"})

    def tasks(self) -> Mapping[str, float]:
        return {"MASTER_STATUS": STATUS_PERIOD_S, "MASTER_ADAPT": ADAPT_PERIOD_S}

    def start(self, now: float) -> list[Frame]:
        self.nmt = NmtState.OPERATIONAL
        return []

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        frame = rx.frame
        name = frame.name
        self._last_frame_at = now
        if name == NMT_COMMAND:
            return self._on_nmt(rx, now)
        if rx.fault not in (None, "repeated") or not rx.usable:
            return self._failed(rx, now)
        if name in SAMPLES:
            if name == IMU_WATCHED:
                self._watch.imu_heard(int(frame.signals["TICK_LOW"]))  # late or not
            if self._late(rx.age):
                return self._stale(name, rx.age)
            if name == SAMPLES[0] and (run := self._watch.caught_up()):
                log.warning(
                    "MASTER: skipped %d control periods whose samples were up to %.0f ms old "
                    "(this board stalled)",
                    run[0],
                    1e3 * run[1],
                )
            return self._on_sample(name, frame.signals)
        if name.startswith("WHEEL_STATUS_"):
            s = frame.signals
            self._watch.status_heard(name[-1], int(s["WHEEL_STATUS_COUNTER"]), self._late(rx.age))
            self._hear(
                name[-1],
                int(s["WHEEL_STATUS_COUNTER"]),
                speed=s["WHEEL_SPEED"],
                torque=s["WHEEL_TORQUE"],
            )
        elif name.startswith("WHEEL_POS_"):
            s = frame.signals
            self._hear(name[-1], int(s["WHEEL_POS_COUNTER"]), angle=s["WHEEL_ANGLE"])
        return self._maybe_control()

    def _failed(self, rx: Received, now: float) -> list[Frame]:
        """A rejected frame: a wheel's failing its MAC at an intrusion's rate is said."""
        name = rx.frame.name
        if rx.fault != REASON_AUTH or not name.startswith(("WHEEL_STATUS_", "WHEEL_POS_")):
            return []
        if not self._attack.failed(name, now):
            return []
        log.warning("MASTER: %s failing its MAC at an intrusion's rate", name)
        return [self._emergency("INTRUSION", register=0, about=WHEELS[name[-1]], detail="AUTH")]

    # -- NMT (no MAC: refused while balancing) ---------------------------------------------

    @property
    def balancing(self) -> bool:
        """Commanding BALANCE now: what an NMT command from the bus may not interrupt."""
        return self.output is not None and not self.faults and self.nmt is NmtState.OPERATIONAL

    def _on_nmt(self, rx: Received, now: float) -> list[Frame]:
        command, refused = self._nmt.admit(rx, self.balancing, now)
        if refused:
            return [self._nmt.refusal()]
        if command is None:
            return []
        if command in NmtGate.RESETS:
            return self._reset(command)
        was = self.nmt
        self.nmt = NmtGate.state_after(command)
        if was is NmtState.OPERATIONAL and self._nmt.halted:
            return self._stopped_frames()  # no process data from here: say so, switch off
        return []

    def _reset(self, command: str) -> list[Frame]:
        """At rest: the latched faults cleared, the controller as at power-up (calibrating
        again with its first sample), a boot-up heartbeat, then OPERATIONAL."""
        faulty = bool(self.faults)
        self.controller = MasterController(self.config.controller)
        self.output = None
        self.faults.clear()
        self.duplicates.clear()
        self._tilt_reported = False
        self._done_tick = self._sample_tick = None
        self._samples = {}
        self._command = None
        self._watch = SampleWatch(SIDES)
        log.warning("MASTER: NMT %s at rest: latched faults cleared, restarting", command)
        self.nmt = NmtState.OPERATIONAL
        out = [Frame(VEHICLE, heartbeat_name(self.node), {"NMT_STATE": int(NmtState.BOOT)})]
        if faulty:
            out.append(self._emergency("NO_ERROR", register=0))
        return out

    # -- the timeouts on what the controller uses (issue 12 §3) ---------------------------

    def _watching(self) -> bool:
        """Armed: once the first control period ran, until the master stops."""
        return self.output is not None and self.nmt is NmtState.OPERATIONAL

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        """A wheel's status or the IMU silent for 3 periods: FAULT, zero torque to both,
        if the plant is shown running by the other (`firmware.boards.sample_watch`)."""
        self._watch.lapse(watched)
        return self._check_lapsed(now)

    def _heard_lately(self, now: float) -> bool:
        """Anything heard within LIVE_PERIODS: else this board stalled, or the plant
        stopped, and a lapse proves nothing."""
        return self._last_frame_at is not None and (
            now - self._last_frame_at <= LIVE_PERIODS * self._period_s
        )

    def _check_lapsed(self, now: float) -> list[Frame]:
        if not self._heard_lately(now) or not self._watching():
            return []
        out = []
        for watched in self._watch.overdue():
            out += self._timed_out(watched)
        return out

    def _timed_out(self, watched: str) -> list[Frame]:
        """FAULT for a watch the plant ran past: zero torque, an emergency naming it once."""
        if watched == IMU_WATCHED:
            if IMU_TIMEOUT in self.faults:
                return []
            return self._fault(IMU_TIMEOUT) + [self._emergency("IMU_TIMEOUT")]
        wheel = WHEELS[watched[-1]]
        if wheel in self.faults:
            return []
        return self._fault(wheel) + [self._emergency("WHEEL_STATUS_TIMEOUT", about=wheel)]

    # -- E2E, stalls, duplicates (issue 12 §1, §4, §5) ------------------------------------

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        """A supervised stream went INVALID: FAULT (FAULT_BAD_FRAME), zero torque."""
        about = WHEELS[name[-1]] if name.startswith("WHEEL_STATUS_") else None
        return self._fault(BAD_FRAME, *([about] if about else [])) + [
            self._emergency("BAD_FRAME", about=about, detail=E2E_DETAIL.get(cause, "CRC"))
        ]

    @property
    def stale_periods(self) -> int:
        """Real time: control periods skipped, their samples already stale."""
        return self._watch.stale_periods

    @property
    def longest_stall_s(self) -> float:
        """Real time: the oldest stale sample's age."""
        return self._watch.longest_stall_s

    def _late(self, age: float) -> bool:
        """Read after its freshness window: this board stalled, the frame is a backlog's."""
        return age > self.config.freshness_periods * self._period_s

    def _stale(self, name: str, age: float) -> list[Frame]:
        """A sample read after its freshness window (this board stalled): the period is
        skipped, not run late and sent in a burst; a stall beyond the wheels' timeout of
        `STALL_FAULT_S` makes the master go safe."""
        self._watch.stale(name == SAMPLES[0], age)
        if age <= STALL_FAULT_S or STALL in self.faults or self.output is None:
            return []
        return self._fault(STALL) + [self._emergency("CONTROL_STALL")]

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        """Another MASTER on the bus, or a wheel's heartbeat from two producers: FAULT,
        zero torque; with its own id taken the master leaves OPERATIONAL (pre-operational,
        as CANopen's answer to a duplicate id). Unproven (SecOC on, no authenticated frame
        shows it): an emergency DUPLICATE_NODE_ID (AUTH) once, and nothing else."""
        if not proven:
            # A replayed log, a keyless sender: the boards act only on authenticated
            # commands and statuses, which it cannot forge, and a safe stop on its
            # heartbeats would hand any sender on the bus a way to drop the rider.
            if not self._attack.seen(node, now):
                return []
            log.warning("MASTER: unauthenticated frames with %s's id on the bus", node)
            about = None if node == self.node else node
            return [self._emergency("DUPLICATE_NODE_ID", about=about, detail="AUTH")]
        if node in self.duplicates:
            return []
        self.duplicates.add(node)
        if node == self.node:
            self.nmt = NmtState.PRE_OPERATIONAL
        about = None if node == self.node else node
        return self._fault(DUPLICATE, *([about] if about else [])) + [
            self._emergency("DUPLICATE_NODE_ID", about=about, detail="DUPLICATE_SENDER")
        ]

    def _fault(self, *names: str) -> list[Frame]:
        """FAULT for these reasons: a zero-torque command at once if this is the first (the
        control periods command zero from then on; one more out-of-turn TORQUE_CMD each
        time would look like a second sender to the wheels' E2E supervision)."""
        tripped = bool(self.faults)
        self.faults.update(names)
        return [] if tripped else [_zero_torque(MODE_FAULT_STOP)]

    def _hear(self, side: str, counter: int, **values: float) -> None:
        heard = self._heard[side]
        entry = heard.setdefault(counter, {})
        entry.update(values)
        if len(entry) == 3:
            self._status[side] = wheel_status(entry)
        # Keep the last few ticks only (the counter wraps every 16): in lock-step the wheels
        # may be up to d + 1 ticks ahead of the period that needs a status.
        for old in [c for c in heard if (counter - c) % COUNTER_MODULO > HEARD_KEPT]:
            del heard[old]

    def _on_sample(self, name: str, signals: Mapping[str, float]) -> list[Frame]:
        tick = int(signals["TICK_LOW"])
        if tick == self._done_tick:
            # The plant re-sent this tick: answer it again (once, not once per sample frame),
            # run nothing twice.
            if name == SAMPLES[0] and self._command is not None:
                return [self._command]
            return []
        return self._collect(tick, name, signals)

    def _collect(self, tick: int, name: str, signals: Mapping[str, float]) -> list[Frame]:
        """A sample of tick `tick`: the period runs once that tick's three are in."""
        if tick != self._sample_tick:
            self._sample_tick = tick
            self._samples = {}
        self._samples[name] = signals
        return self._maybe_control()

    def _maybe_control(self) -> list[Frame]:
        tick = self._sample_tick
        if tick is None or tick == self._done_tick or len(self._samples) < len(SAMPLES):
            return []
        if self._nmt.halted:
            return []  # CiA 301: no process data while stopped or pre-operational
        return self._control(tick)

    def _control(
        self, tick: int, left: WheelStatus | None = None, right: WheelStatus | None = None
    ) -> list[Frame]:
        """One control period; without explicit statuses, the latest complete ones."""
        accel, gyro = self._samples["IMU_ACCEL"], self._samples["IMU_GYRO"]
        pot = self._samples.get("POT_SAMPLE", {"POT_COUNTS": 2048})
        imu = ImuSample(
            int(accel["ACCEL_X"]),
            int(accel["ACCEL_Y"]),
            int(accel["ACCEL_Z"]),
            int(gyro["GYRO_X"]),
            int(gyro["GYRO_Y"]),
            int(gyro["GYRO_Z"]),
        )
        out = self.controller.step(
            imu, int(pot["POT_COUNTS"]), left or self._status["L"], right or self._status["R"]
        )
        self.output = out
        if out.state is MasterState.FAULT and "TILT_CUTOFF" not in self.faults:
            self.faults.add("TILT_CUTOFF")
        tripped = bool(self.faults)
        signals: dict[str, float] = {
            "TORQUE_L": 0.0 if tripped else out.torque_left_nm,
            "TORQUE_R": 0.0 if tripped else out.torque_right_nm,
            "MODE": MODE_FAULT_STOP if tripped else MODE_BALANCE,
        }
        # The counter says which tick's samples the command answers, in either mode: the
        # wheels tag their drive with it, and the plant measures its latency from that.
        signals["TORQUE_CMD_COUNTER"] = tick % COUNTER_MODULO
        self._command = Frame(VEHICLE, "TORQUE_CMD", signals)
        self._done_tick = tick
        out_frames = self._with_reports(tick, self._command)
        if "TILT_CUTOFF" in self.faults and not self._tilt_reported:
            self._tilt_reported = True
            out_frames.append(self._emergency("TILT_CUTOFF"))
        return out_frames

    def _with_reports(self, tick: int, command: Frame) -> list[Frame]:
        """What a control period sends: its command (the reports are tasks of their own)."""
        return [command]

    def on_task(self, task: str, now: float) -> list[Frame]:
        if self._nmt.halted:
            return []
        if task == "MASTER_ADAPT":
            return self._adapt_frames()
        out = self._check_lapsed(now) + self._status_frames() + self._yaw_frames()
        if self._attack.over(now) and not self.faults:
            out.append(self._emergency("NO_ERROR", register=0))  # the impostor is gone
        return out

    def _status_frames(self) -> list[Frame]:
        out = self.output
        if out is None:  # no sample yet: say so, with the faults a lost wheel already set
            state = MasterState.FAULT if self.faults else MasterState.INIT
            return [self._status_frame(state, 0.0, 0.0, saturated=False)]
        state = MasterState.FAULT if self.faults else out.state
        return [self._status_frame(state, out.theta, out.theta_dot, out.saturated)]

    def _adapt_frames(self) -> list[Frame]:
        out = self.output
        if out is None:
            return []
        return [Frame(VEHICLE, "MASTER_ADAPT", {"GHAT": out.ghat, "TAUHAT": out.tauhat})]

    def _yaw_frames(self) -> list[Frame]:
        out = self.output
        if out is None:
            return []
        return [
            Frame(
                VEHICLE,
                "MASTER_YAW",
                {
                    "YAW_RATE": out.delta_dot,
                    "YAW_RATE_REF": out.delta_dot_ref,
                    # Both wrapped: δ_ref stays within 0.35 rad of δ̂.
                    "YAW_REF": math.remainder(out.delta_ref, 2.0 * math.pi),
                    "YAW": math.remainder(out.delta, 2.0 * math.pi),
                },
            )
        ]

    def _status_frame(
        self, state: MasterState, pitch: float, pitch_rate: float, saturated: bool
    ) -> Frame:
        return Frame(
            VEHICLE,
            "MASTER_STATUS",
            {
                "PITCH": pitch,
                "PITCH_RATE": pitch_rate,
                "STATE": int(state),
                "FAULT_TILT_CUTOFF": int("TILT_CUTOFF" in self.faults),
                "FAULT_IMU_TIMEOUT": int(IMU_TIMEOUT in self.faults),
                "FAULT_WHEEL_L": int("WHEEL_L" in self.faults),
                "FAULT_WHEEL_R": int("WHEEL_R" in self.faults),
                "FAULT_HMI_LOST": 0,
                "FAULT_BAD_FRAME": int(bool({BAD_FRAME, DUPLICATE} & self.faults)),
                "FAULT_BUS_ERROR": int(any(f.startswith(BUS_FAULT) for f in self.faults)),
                "TORQUE_SATURATED": int(saturated),
            },
        )

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        """No samples (io) or no wheels to command (vehicle): FAULT, zero torque."""
        return self._fault(BUS_FAULT + bus.upper()) + [self._emergency("BUS_ERROR")]

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        return [self._emergency("BUS_OFF_RECOVERED")]

    def stop(self, now: float) -> list[Frame]:
        super().stop(now)
        return [] if self._nmt.halted else self._stopped_frames()

    def _stopped_frames(self) -> list[Frame]:
        """Stopped in order: the wheels switched off (an authenticated MODE OFF disarms
        their watchdog) and a last MASTER_STATUS saying STOPPED, authenticated, for the
        HMI (a heartbeat saying so carries no MAC); twice, as the HMI shows a new state
        once two frames in a row say it."""
        out = self.output
        pitch, rate = (out.theta, out.theta_dot) if out is not None else (0.0, 0.0)
        status = self._status_frame(MasterState.STOPPED, pitch, rate, saturated=False)
        return [_zero_torque(MODE_OFF), status, status]

    def _emergency(
        self, code: str, register: int = 1, about: str | None = None, detail: str = "NONE"
    ) -> Frame:
        """An emergency frame; `about`: the node the fault concerns (None: this board);
        `detail`: FAULT_DETAIL by its VAL_ name."""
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


def _zero_torque(mode: int) -> Frame:
    return Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 0.0, "TORQUE_R": 0.0, "MODE": mode})


def wheel_status(entry: Mapping[str, float]) -> WheelStatus:
    return WheelStatus(
        speed_rad_s=float(entry["speed"]),
        angle_rad=float(entry["angle"]),
        torque_nm=float(entry["torque"]),
    )
