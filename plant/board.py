"""The plant as a node on the I/O bus: it publishes what the sensors read and applies the
torque the wheel drivers' motors produce. In lock-step it is the clock.

Per tick k it sends PLANT_TICK(k) first (the boards' lock-step clock), then ENCODER_L/R and
IMU_ACCEL, IMU_GYRO, POT_SAMPLE (in real time the samples before the encoders), and
HMI_BUTTON at its own cycle, all with TICK_LOW = k.

- Lock-step: it integrates [t_k, t_k+1] once it holds MOTOR_DRIVE_L and MOTOR_DRIVE_R of
  tick k, then publishes k + 1. If they do not come (a frame lost on the multicast
  fallback), whoever runs the node calls `resend()` and the boards answer the repeated
  tick from their caches.
- Real time: the runner calls `on_task("TICK")` every control period of wall time, and the
  tick's frames leave at once: the sensors sample at the tick. The work of emulating the
  next period (RK4, the sensors, the rider, the record) is done as soon as both drives of
  the tick are in, off the chain plant → master → wheels → plant whose latency is measured
  (a real scooter's physics costs no time); when a drive did not come by the next tick,
  the plant integrates then, with the last torque each motor got (a real motor keeps its
  last command), and counts a miss for each drive missing.

It also listens to the vehicle bus, as a bench does, to record what the master reports
(its estimates, δ_ref, ĝ, τ̂, commands) beside the true state, and beside each estimate
its truth: g, τ and h of eq. (35) for the plant itself (`plant.truth.balance_truth`).
In lock-step the row of tick k holds what the master had sent up to its TORQUE_CMD of
tick k − 1: the wheels drive tick k with a command of an earlier tick, so the master may
still be computing k when k's drives come, and "the latest" would depend on which process
ran first. The row waits until that command has been read (the vehicle bus is read first,
but two sockets are two queues). MASTER_YAW goes out after the command of its period, so
the row right after a status period still has the yaw signals of the one before (20 ms
older). Real time records the latest, as a bench's logger does.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping

import can_db
from can_db.frames import tick_low
from firmware.boards.base import IO, VEHICLE, Board, Frame, NmtState, Received
from firmware.runtime.clock import Mode
from plant.hardware import Plant, PlantSamples
from plant.scenario import Scenario
from plant.trajectory import Trajectory
from plant.truth import balance_truth

BUTTON_EVERY_TICKS = 4
PUBLISHED_KEPT = (
    32  # ticks of publication times kept for the latency  # HMI_BUTTON's 20 ms at 200 Hz
)
SATURATION_TOLERANCE_NM = 0.01  # TORQUE_CMD's resolution
COUNTER_MODULO = can_db.counter_modulo("TORQUE_CMD")
# Lock-step rows waiting for the master's command this long are recorded with the latest
# it said (a command lost): the master is never more than d + 1 ticks behind otherwise.
ROWS_WAITING_MAX = 8
PLANT_MODE = {Mode.LOCKSTEP: 0, Mode.REALTIME: 1}
MASTER_FRAMES = ("MASTER_STATUS", "MASTER_ADAPT", "MASTER_YAW", "TORQUE_CMD")


class PlantBoard(Board):
    node = "PLANT"

    def __init__(self, plant: Plant, mode: Mode, torque_limit_nm: float) -> None:
        super().__init__()
        self.plant = plant
        self.scenario: Scenario = plant.scenario
        self.mode = mode
        self.trajectory = Trajectory(torque_limit_nm=torque_limit_nm)
        # The yaw fields are wrapped to [−π, π]; the record follows them across the wrap.
        self._unwrapped: dict[str, float] = {}
        self.total_ticks = plant.hold_ticks + round(
            self.scenario.duration_s * self.scenario.controller.rate_hz
        )
        self._drives: dict[str, float] = {}
        self._held = {"L": 0.0, "R": 0.0}  # the motors' last command (real time)
        self._frames: list[Frame] = []
        self._next: list[Frame] | None = None  # real time: the next tick's, computed early
        self._master: dict[str, float] = {}  # the latest of what the master says on the bus
        # Lock-step: what the master had said up to its TORQUE_CMD of a tick, by tick; and
        # the rows (tick, plant columns) still waiting for the one of tick − 1.
        self._said: dict[int, dict[str, float]] = {}
        self._rows: deque[tuple[int, dict[str, float]]] = deque()
        self.finished = False
        # Real time, after the scenario's end: go on ticking, unrecorded, until stopped (see
        # `keep_ticking`).
        self.lingering = False
        self.fell = False  # whether the body fell within the scenario (set once finished)
        # Real time: when each tick was published, and which drives answered it so far.
        self._published: dict[int, float] = {}
        self._answered: dict[int, set[str]] = {}
        self.latencies_s: list[float] = []
        self.resends = 0
        self.drive_misses = 0  # real time: ticks integrated without a fresh drive frame

    def tasks(self) -> Mapping[str, float]:
        return {"TICK": self.plant.dt_control} if self.mode is Mode.REALTIME else {}

    def listens(self) -> frozenset[str]:
        # The PLANT is no node of the vehicle DBC: what it records, it asks for; and the
        # boards' heartbeats, whose boot-up its runner waits for before the first tick
        # (an interface with acceptance filters would drop them otherwise).
        heartbeats = {can_db.heartbeat_name(node) for node in can_db.NODE_IDS}
        return frozenset({*MASTER_FRAMES, *heartbeats})

    def background_buses(self) -> frozenset[str]:
        # The vehicle bus is only recorded here: the wheels, not the plant, need the core
        # when TORQUE_CMD comes.
        return frozenset({VEHICLE})

    @property
    def tick(self) -> int:
        return self.plant.tick

    def start(self, now: float) -> list[Frame]:
        self.nmt = NmtState.OPERATIONAL
        return self._released(self._publish(), now)

    def _released(self, frames: list[Frame], now: float) -> list[Frame]:
        """The tick's frames as they leave `now`: the time its latency is measured from."""
        if frames:
            k = tick_low(self.tick)
            self._published[k] = now
            self._published.pop(tick_low(k - PUBLISHED_KEPT), None)
        return frames

    def resend(self) -> list[Frame]:
        """The current tick's frames again (lock-step, after a timeout)."""
        self.resends += 1
        return list(self._frames)

    def _publish(self) -> list[Frame]:
        s: PlantSamples = self.plant.sample()
        k = tick_low(s.tick)
        imu = s.imu
        frames = [
            Frame(
                IO,
                "PLANT_TICK",
                {
                    "TICK": s.tick,
                    "TICK_PERIOD_US": round(self.plant.dt_control * 1e6),
                    "PLANT_MODE": PLANT_MODE[self.mode],
                },
            ),
        ]
        samples = [
            Frame(
                IO,
                "IMU_ACCEL",
                {
                    "ACCEL_X": imu.accel_x,
                    "ACCEL_Y": imu.accel_y,
                    "ACCEL_Z": imu.accel_z,
                    "TICK_LOW": k,
                },
            ),
            Frame(
                IO,
                "IMU_GYRO",
                {"GYRO_X": imu.gyro_x, "GYRO_Y": imu.gyro_y, "GYRO_Z": imu.gyro_z, "TICK_LOW": k},
            ),
            Frame(IO, "POT_SAMPLE", {"POT_COUNTS": s.pot_counts, "TICK_LOW": k}),
        ]
        encoders = [
            Frame(IO, "ENCODER_L", {"ENCODER_COUNT": s.encoder_left, "TICK_LOW": k}),
            Frame(IO, "ENCODER_R", {"ENCODER_COUNT": s.encoder_right, "TICK_LOW": k}),
        ]
        # Whoever closes the control chain comes first, right behind the tick (a board woken
        # by the tick then finds its own frame queued, and is not woken twice): in lock-step
        # the wheels (plant → wheels → plant), in real time the master.
        frames += encoders + samples if self.mode is Mode.LOCKSTEP else samples + encoders
        if s.tick % BUTTON_EVERY_TICKS == 0:
            frames.append(Frame(IO, "HMI_BUTTON", {"BUTTON": 0, "TICK_LOW": k}))
        self._frames = frames
        self._drives = {}
        return list(frames)

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        name = rx.frame.name
        signals = rx.frame.signals
        if name.startswith("MOTOR_DRIVE_"):
            if rx.fault is not None and rx.fault != "repeated":
                return []
            side = name[-1]
            tick = int(signals["TICK_LOW"])
            if tick == tick_low(self.tick):
                self._drives[side] = float(signals["DRIVE_TORQUE"])
            self._held[side] = float(signals["DRIVE_TORQUE"])
            if self.mode is Mode.REALTIME:
                self._time_drive(tick, side, now)
                if len(self._drives) == 2 and self._next is None and self._ticking():
                    self._next = self._advance(self._drives["L"], self._drives["R"])
            if self.mode is Mode.LOCKSTEP and len(self._drives) == 2 and not self.finished:
                return self._advance(self._drives["L"], self._drives["R"])
        elif name in MASTER_FRAMES:
            self._master.update({f"{name}.{k}": float(v) for k, v in signals.items()})
            if name == "TORQUE_CMD" and self.mode is Mode.LOCKSTEP and rx.fault is None:
                self._on_command(int(signals["TORQUE_CMD_COUNTER"]))
        return []

    def _on_command(self, counter: int) -> None:
        """Lock-step: TORQUE_CMD of some tick j ≤ the current one, by its counter."""
        now = self.plant.tick
        tick = now - (now - counter) % COUNTER_MODULO
        self._said[tick] = dict(self._master)
        self._said.pop(tick - COUNTER_MODULO, None)
        self._record_rows()

    def _record_rows(self, force: bool = False) -> None:
        rows = self._rows
        while rows:
            tick, truth = rows[0]
            said = self._said.get(tick - 1)
            if said is None:
                if not (force or len(rows) > ROWS_WAITING_MAX):
                    return
                said = self._master
            rows.popleft()
            self._record(truth, said)

    def _time_drive(self, tick: int, side: str, now: float) -> None:
        """Real time: once both wheels' drives answering tick k are in, the latency of k."""
        sides = self._answered.setdefault(tick, set())
        sides.add(side)
        if len(sides) == 2 and tick in self._published:
            self.latencies_s.append(now - self._published[tick])
            del self._answered[tick]
        self._answered.pop(tick_low(tick - PUBLISHED_KEPT), None)

    def keep_ticking(self) -> None:
        """Real time, once `finished`: go on ticking the hardware, unrecorded, until stopped.

        A launcher then stops the boards in order while their inputs still come; a plant that
        fell silent first would show as the wheels' and the master's STATUS_TIMEOUT on the
        HMI in the last instants of every ride.
        """
        self.lingering = True

    def _ticking(self) -> bool:
        return not self.finished or self.lingering

    def on_task(self, task: str, now: float) -> list[Frame]:
        if not self._ticking():
            return []
        frames, self._next = self._next, None
        if frames is None:  # a drive missing: the period is integrated now
            self.drive_misses += 2 - len(self._drives)
            frames = self._advance(self._held["L"], self._held["R"])
        return self._released(frames, now)

    def _advance(self, left_nm: float, right_nm: float) -> list[Frame]:
        plant = self.plant
        t, y, tick = plant.t, plant.state, plant.tick
        push_force, push_height = self.scenario.push_at(t)
        plant.advance(left_nm, right_nm)
        if self.lingering:
            return self._publish()
        if t >= 0.0:
            truth = plant.truth(t, y, push_force)
            g, tau, h = balance_truth(plant.model, y, push_force, push_height, truth["lean"])
            truth = {**truth, "g_true": g, "tau_true": tau, "h_true": h}
            if self.mode is Mode.LOCKSTEP:
                self._rows.append((tick, truth))
                self._record_rows()
            else:
                self._record(truth, self._master)
        if plant.fell or plant.tick >= self.total_ticks:
            self.finished = True
            self.fell = plant.fell  # the scenario's verdict: not what lingering does after it
            return []
        return self._publish()

    def stop(self, now: float) -> list[Frame]:
        self._record_rows(force=True)  # the run ends: nothing more will come
        return super().stop(now)

    def _unwrap(self, name: str, wrapped: float) -> float:
        """`wrapped` (in [−π, π]) on the branch nearest the previous row's value: the
        frames come every 20 ms, far less than half a turn apart."""
        previous = self._unwrapped.get(name, 0.0)
        value = previous + math.remainder(wrapped - previous, 2.0 * math.pi)
        self._unwrapped[name] = value
        return value

    def _record(self, truth: Mapping[str, float], master: Mapping[str, float]) -> None:
        m = master.get
        ghat, tauhat = m("MASTER_ADAPT.GHAT", 0.0), m("MASTER_ADAPT.TAUHAT", 0.0)
        torque_l, torque_r = m("TORQUE_CMD.TORQUE_L", 0.0), m("TORQUE_CMD.TORQUE_R", 0.0)
        self.trajectory.append(
            **truth,
            theta_est=m("MASTER_STATUS.PITCH", 0.0),
            theta_dot_est=m("MASTER_STATUS.PITCH_RATE", 0.0),
            delta_est=self._unwrap("delta_est", m("MASTER_YAW.YAW", 0.0)),
            delta_dot_est=m("MASTER_YAW.YAW_RATE", 0.0),
            delta_ref=self._unwrap("delta_ref", m("MASTER_YAW.YAW_REF", 0.0)),
            delta_dot_ref=m("MASTER_YAW.YAW_RATE_REF", 0.0),
            C_theta=torque_l + torque_r,
            C_delta=torque_l - torque_r,
            C_L_cmd=torque_l,
            C_R_cmd=torque_r,
            saturated=float(
                max(abs(torque_l), abs(torque_r))
                >= self.trajectory.torque_limit_nm - SATURATION_TOLERANCE_NM
            ),
            ghat=ghat,
            tauhat=tauhat,
            hhat=ghat * tauhat,
        )
