"""The master board: IMU and potentiometer samples (its ADC, over the I/O bus) and the
wheels' status frames in, TORQUE_CMD out every control period. Wraps
`firmware.master.MasterController`, whose states it reports in MASTER_STATUS
(calibrating → balancing → fault).

One control period runs when the three samples of a tick are in (IMU_ACCEL, IMU_GYRO,
POT_SAMPLE with the same TICK_LOW). In lock-step it also needs both wheels' status of the
previous tick (rolling counter k − 1 mod 16: they were sent before the plant could start
tick k, but they come on the other bus, so they may be read after k's samples). The wheels
drive with a command of an earlier tick, so the plant may publish tick k + 1 before this
board has read k's statuses: samples wait per tick, and the periods run in tick order,
each with the statuses of the tick before it, whatever the order the two buses are read
in. MASTER_STATUS goes out in lock-step with every fourth control period (its 20 ms) and
MASTER_ADAPT with every eighth (40 ms), carrying that period's estimates, before its
TORQUE_CMD, and MASTER_YAW (20 ms) after it (a diagnostic frame need not delay the
command); in real time they are a 20 ms and a 40 ms task. If the plant re-sends a tick
because a frame was lost, the master answers from its cache, or, still missing a status,
runs with the latest it has.

Safety: a wheel's heartbeat missing for 300 ms, a tilt beyond 45°, or a bus lost
(`on_bus_lost`: no samples, or no way to command the wheels), and the master goes to FAULT:
zero torque, MODE FAULT_STOP, an emergency frame. FAULT latches once the master has run a
control period: a wheel or a bus that comes back is announced (a bus with an emergency
BUS_OFF_RECOVERED) but does not re-arm the balance loop, which would put torque on the
wheels of a scooter left to fall. Before its first sample nothing has been commanded, so a
wheel that boots more than 300 ms after the master is taken back when its heartbeat comes,
with no emergency (a board not up yet is no fault: boards power up in any order); a wheel
still missing when the first control period runs is announced then (HEARTBEAT_LOST).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from can_db import emcy_name
from firmware.boards.base import VEHICLE, Board, Frame, Mode, NmtState, Received
from firmware.master import MasterConfig, MasterController, MasterOutput, MasterState
from firmware.samples import STANDSTILL, ImuSample, WheelStatus

COUNTER_MODULO = 16
WHEEL_HEARTBEAT_TIMEOUT_S = 0.3
STATUS_PERIOD_S = 0.02  # MASTER_STATUS and MASTER_YAW (their GenMsgCycleTime)
ADAPT_PERIOD_S = 0.04  # MASTER_ADAPT: ĝ and τ̂ move slowly, and the bus has little room left
HEARD_KEPT = 6  # ticks of wheel status kept, below half the counter's 16
STATUS_EVERY_TICKS = 4  # lock-step: the same 20 ms at the 200 Hz control rate
ADAPT_EVERY_TICKS = 8  # lock-step: 40 ms
MODE_OFF, MODE_BALANCE, MODE_FAULT_STOP = 0, 1, 2
SAMPLES = ("IMU_ACCEL", "IMU_GYRO", "POT_SAMPLE")
BUS_FAULT = "BUS_"  # + the role, in `faults`
SIDES = ("L", "R")


@dataclass(frozen=True)
class MasterBoardConfig:
    controller: MasterConfig
    mode: Mode = Mode.LOCKSTEP


class MasterBoard(Board):
    node = "MASTER"

    def __init__(self, config: MasterBoardConfig) -> None:
        super().__init__()
        self.config = config
        self.controller = MasterController(config.controller)
        self.output: MasterOutput | None = None  # of the last control period
        self._samples: dict[str, Mapping[str, float]] = {}
        self._sample_tick: int | None = None
        # Lock-step: the samples of the ticks not run yet, by TICK_LOW, oldest first.
        self._waiting: dict[int, dict[str, Mapping[str, float]]] = {}
        self._status: dict[str, WheelStatus] = {side: STANDSTILL for side in SIDES}
        # What each wheel reported, by rolling counter: in lock-step a wheel may answer
        # tick k before the master has read its samples of tick k, so the status of k − 1
        # must still be at hand when those come.
        self._heard: dict[str, dict[int, dict[str, float]]] = {side: {} for side in SIDES}
        self._tilt_reported = False
        self._done_tick: int | None = None
        self._command: Frame | None = None
        self.faults: set[str] = set()
        # Wheels whose heartbeat lapsed before the first control period: not up yet, no
        # fault until that period runs without them.
        self._missing: set[str] = set()
        self.waits = 0  # control periods run without a wheel status of the previous tick
        self.skipped = 0  # lock-step: ticks never run, a sample of theirs lost

    def heartbeats(self) -> Mapping[str, float]:
        return {"WHEEL_L": WHEEL_HEARTBEAT_TIMEOUT_S, "WHEEL_R": WHEEL_HEARTBEAT_TIMEOUT_S}

    def tasks(self) -> Mapping[str, float]:
        if self.config.mode is Mode.LOCKSTEP:
            return {}  # sent with the control period (`_control`)
        return {"MASTER_STATUS": STATUS_PERIOD_S, "MASTER_ADAPT": ADAPT_PERIOD_S}

    def background_buses(self) -> frozenset[str]:
        # Lock-step: the wheels' frames are read when the samples wake the board (before
        # them): the statuses a period needs came before its samples, and the master need
        # not take a core from the plant and the wheels for each. In real time they are
        # read as they come, off the chain, not when the next samples are in a hurry.
        return frozenset({VEHICLE}) if self.config.mode is Mode.LOCKSTEP else frozenset()

    def wake_on_background(self) -> bool:
        # Lock-step: a tick whose samples are in waits for a status not read yet.
        return any(len(samples) == len(SAMPLES) for samples in self._waiting.values())

    def start(self, now: float) -> list[Frame]:
        self.nmt = NmtState.OPERATIONAL
        return []

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        frame = rx.frame
        name = frame.name
        if rx.fault not in (None, "repeated"):
            return []
        if name in SAMPLES:
            return self._on_sample(name, frame.signals)
        if name.startswith("WHEEL_STATUS_"):
            s = frame.signals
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

    def _hear(self, side: str, counter: int, **values: float) -> None:
        heard = self._heard[side]
        entry = heard.setdefault(counter, {})
        entry.update(values)
        if len(entry) == 3:
            self._status[side] = _wheel_status(entry)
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
        if self.config.mode is Mode.LOCKSTEP:
            samples = self._waiting.setdefault(tick, {})
            repeated = name in samples
            samples[name] = signals
            # A repeated sample of a tick still waiting: a wheel status was lost. Run it
            # (and any tick before it) with the latest statuses rather than hang.
            return self._maybe_control(force=tick if repeated else None)
        if tick != self._sample_tick:
            self._sample_tick = tick
            self._samples = {}
        self._samples[name] = signals
        return self._maybe_control()

    def _maybe_control(self, force: int | None = None) -> list[Frame]:
        if self.config.mode is Mode.REALTIME:
            tick = self._sample_tick
            if tick is None or tick == self._done_tick or len(self._samples) < len(SAMPLES):
                return []
            return self._control(tick)
        out: list[Frame] = []
        while self._waiting:
            tick, samples = next(iter(self._waiting.items()))
            if len(samples) < len(SAMPLES):
                if force is None or tick == force:
                    break
                # A sample of this tick was lost and the plant has moved on: the tick is
                # skipped (the wheels drive it with the latest command).
                del self._waiting[tick]
                self.skipped += 1
                continue
            if self._done_tick is None:
                del self._waiting[tick]
                self._samples = samples
                out += self._control(tick)  # the first period: no status before it
                continue
            want = (tick - 1) % COUNTER_MODULO
            entries = [self._heard[side].get(want, {}) for side in SIDES]
            statuses: tuple[WheelStatus, ...] = ()
            if all(len(entry) == 3 for entry in entries):
                statuses = tuple(_wheel_status(e) for e in entries)
            elif force is not None:
                self.waits += 1
            else:
                break
            del self._waiting[tick]
            self._samples = samples
            out += self._control(tick, *statuses)
            if tick == force:
                force = None
        return out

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
        missing = self._missing if self.output is None else set()
        self.faults |= missing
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
        out_frames = []
        lockstep = self.config.mode is Mode.LOCKSTEP
        if lockstep and tick % STATUS_EVERY_TICKS == 0:
            out_frames += self._status_frames()
        if lockstep and tick % ADAPT_EVERY_TICKS == 0:
            out_frames += self._adapt_frames()
        out_frames.append(self._command)
        if lockstep and tick % STATUS_EVERY_TICKS == 0:
            out_frames += self._yaw_frames()
        if missing:
            out_frames.append(self._emergency("HEARTBEAT_LOST"))  # missing since boot
        if "TILT_CUTOFF" in self.faults and not self._tilt_reported:
            self._tilt_reported = True
            out_frames.append(self._emergency("TILT_CUTOFF"))
        return out_frames

    def on_task(self, task: str, now: float) -> list[Frame]:
        if task == "MASTER_ADAPT":
            return self._adapt_frames()
        return self._status_frames() + self._yaw_frames()

    def _status_frames(self) -> list[Frame]:
        out = self.output
        if out is None:  # no sample yet: say so, with the faults a lost wheel already set
            state = MasterState.FAULT if self.faults else MasterState.INIT
            return [self._status_frame(state, 0.0, 0.0, 0.0, saturated=False)]
        state = MasterState.FAULT if self.faults else out.state
        yaw = math.remainder(out.delta, 2.0 * math.pi)
        return [self._status_frame(state, out.theta, out.theta_dot, yaw, out.saturated)]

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
                    # Wrapped as MASTER_STATUS.YAW: δ_ref stays within 0.35 rad of δ̂.
                    "YAW_REF": math.remainder(out.delta_ref, 2.0 * math.pi),
                },
            )
        ]

    def _status_frame(
        self, state: MasterState, pitch: float, pitch_rate: float, yaw: float, saturated: bool
    ) -> Frame:
        return Frame(
            VEHICLE,
            "MASTER_STATUS",
            {
                "PITCH": pitch,
                "PITCH_RATE": pitch_rate,
                "YAW": yaw,
                "STATE": int(state),
                "FAULT_TILT_CUTOFF": int("TILT_CUTOFF" in self.faults),
                "FAULT_IMU_TIMEOUT": 0,
                "FAULT_WHEEL_L": int("WHEEL_L" in self.faults),
                "FAULT_WHEEL_R": int("WHEEL_R" in self.faults),
                "FAULT_HMI_LOST": 0,
                "FAULT_BAD_FRAME": 0,
                "FAULT_BUS_ERROR": int(any(f.startswith(BUS_FAULT) for f in self.faults)),
                "TORQUE_SATURATED": int(saturated),
            },
        )

    def on_node_lost(self, node: str, now: float) -> list[Frame]:
        """A wheel driver silent for 300 ms: the scooter cannot balance on one motor."""
        if self.output is None:
            self._missing.add(node)  # nothing commanded yet: see _control
            return []
        self.faults.add(node)
        return [_zero_torque(MODE_FAULT_STOP), self._emergency("HEARTBEAT_LOST")]

    def on_node_back(self, node: str, now: float) -> list[Frame]:
        """A wheel late at boot is taken back; after the first control period, not."""
        self._missing.discard(node)  # never announced: nothing to clear on the bus
        return []

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        """No samples (io) or no wheels to command (vehicle): FAULT, zero torque."""
        self.faults.add(BUS_FAULT + bus.upper())
        return [_zero_torque(MODE_FAULT_STOP), self._emergency("BUS_ERROR")]

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        return [self._emergency("BUS_OFF_RECOVERED")]

    def stop(self, now: float) -> list[Frame]:
        super().stop(now)
        return [_zero_torque(MODE_OFF)]

    def _emergency(self, code: str, register: int = 1) -> Frame:
        return Frame(
            VEHICLE,
            emcy_name(self.node),
            {"ERROR_CODE": code, "ERROR_REGISTER": register, "FAULT_NODE": 0, "FAULT_DETAIL": 0},
        )


def _zero_torque(mode: int) -> Frame:
    return Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 0.0, "TORQUE_R": 0.0, "MODE": mode})


def _wheel_status(entry: Mapping[str, float]) -> WheelStatus:
    return WheelStatus(
        speed_rad_s=float(entry["speed"]),
        angle_rad=float(entry["angle"]),
        torque_nm=float(entry["torque"]),
    )
