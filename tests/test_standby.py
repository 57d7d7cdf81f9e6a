"""The hot-standby master as board logic: held back while the primary commands, a takeover
after exactly two periods of the primary's authenticated commands missing, with the
primary's counter continued and an EMCY naming who took over, followed by the wheels and
shown by the HMI; forged takeovers, heartbeats and NMT change nothing."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from can_db import NODE_IDS, load_io, load_vehicle
from can_db.codec import Codec
from escooter.exit_codes import EXIT_OK, EXIT_SAFETY_STOP
from escooter.launch import LaunchError, parse_nodes
from escooter.recorder import read_log
from firmware.boards.base import IO, VEHICLE, Frame, NmtState, Received
from firmware.boards.hmi import HmiBoard
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.redundancy import takeover_code
from firmware.boards.standby import (
    HOLD_PERIODS,
    TAKEOVER_BEHIND_TICKS,
    PrimaryMasterBoard,
    StandbyMasterBoard,
)
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.master import MasterConfig
from firmware.runtime.bus import open_bus
from firmware.runtime.e2e_supervision import E2EConfig, E2EState, E2EStatus, E2ESupervisor
from firmware.runtime.loopback import free_ports
from firmware.wheel_driver import WheelDriverConfig

T = 0.005
TAKEOVER = 65287  # EMCY ERROR_CODE TAKEOVER, as a received frame carries it
WHEEL_TIMEOUT, NO_ERROR = 33360, 0  # TORQUE_CMD_TIMEOUT, NO_ERROR


def rx(bus: str, name: str, age: float = 0.0, **signals: float) -> Received:
    return Received(Frame(bus, name, signals), age=age)


def new_master() -> MasterBoard:
    return MasterBoard(MasterBoardConfig(MasterConfig(calibration_s=0.02)))


def standby() -> StandbyMasterBoard:
    s = StandbyMasterBoard(new_master())
    assert s.start(0.0) == []
    assert s.node == "MASTER_B" and s.nmt is NmtState.OPERATIONAL
    return s


def inputs(k: int, age: float = 0.0) -> list[Received]:
    """Tick k's samples (a slow tilt, so that the controller commands torque) and both
    wheels' status of tick k − 1."""
    tilt = 400 * (k % 40)
    frames = [
        rx(IO, "IMU_ACCEL", age, ACCEL_X=tilt, ACCEL_Y=0, ACCEL_Z=8192, TICK_LOW=k),
        rx(IO, "IMU_GYRO", age, GYRO_X=0, GYRO_Y=50, GYRO_Z=0, TICK_LOW=k),
        rx(IO, "POT_SAMPLE", age, POT_COUNTS=2048, TICK_LOW=k),
    ]
    for side in "LR":
        frames.append(
            rx(
                VEHICLE,
                f"WHEEL_STATUS_{side}",
                WHEEL_SPEED=0.01 * k,
                WHEEL_TORQUE=0.0,
                WHEEL_STATUS_COUNTER=(k - 1) % 16,
            )
        )
        frames.append(
            rx(VEHICLE, f"WHEEL_POS_{side}", WHEEL_ANGLE=0.001 * k, WHEEL_POS_COUNTER=(k - 1) % 16)
        )
    return frames


def feed(board, k: int, age: float = 0.0) -> list[Frame]:
    out: list[Frame] = []
    for frame in inputs(k, age):
        out += board.on_frame(frame, k * T)
    return out


def command_of(frames: list[Frame]) -> Frame | None:
    return next((f for f in frames if f.name == "TORQUE_CMD"), None)


def primary_command(frame: Frame) -> Received:
    return Received(frame)


class Pair:
    """A primary MasterBoard and a standby fed the same inputs; the primary's commands
    reach the standby (as the bus would) until `kill`."""

    def __init__(self) -> None:
        self.primary = new_master()
        self.primary.start(0.0)
        self.standby = standby()
        self.alive = True
        self.commands: dict[int, Frame] = {}  # tick → the primary's TORQUE_CMD

    def tick(self, k: int) -> list[Frame]:
        out = feed(self.standby, k)
        sent = feed(self.primary, k)
        command = command_of(sent)
        if command is not None:
            self.commands[k] = command
            if self.alive:
                assert self.standby.on_frame(primary_command(command), k * T + 0.001) == []
        if k % 4 == 0 and self.alive:  # its 20 ms status task, the runtime's counter
            status = self.primary.on_task("MASTER_STATUS", k * T)[0]
            counter = {"MASTER_STATUS_COUNTER": (k // 4) % 16}
            self.standby.on_frame(rx(VEHICLE, "MASTER_STATUS", **status.signals, **counter), 0)
        return out


def test_held_back_while_the_primary_commands_and_warm_with_its_state() -> None:
    pair = Pair()
    for k in range(60):
        assert pair.tick(k) == []
        assert pair.standby.on_task("MASTER_STATUS", k * T) == []
        assert pair.standby.on_task("MASTER_ADAPT", k * T) == []
    assert not pair.standby.took_over and pair.standby.behind_ticks <= 1
    # Warm: the same estimates and the same command, float for float.
    warm, primary = pair.standby.master.output, pair.primary.output
    assert warm is not None and primary is not None
    assert warm == primary
    assert abs(primary.torque_left_nm) > 0.1  # there was something to command


def test_takes_over_three_ticks_behind_the_primary_continuing_the_counter() -> None:
    pair = Pair()
    for k in range(40):
        pair.tick(k)
    pair.alive = False  # kill -9: the primary's last command answered tick 39
    silent = [pair.tick(k) for k in (40, 41)]
    assert silent == [[], []]  # 40 and 41: the primary's newest (39) 1 and 2 ticks behind
    assert pair.standby.behind_ticks == TAKEOVER_BEHIND_TICKS - 1 == 2
    out = pair.tick(42)
    assert [f.name for f in out] == ["TORQUE_CMD", "EMCY_MASTER_B"]
    command, emcy = out
    # The tick's command, as the primary would have sent it, its counter in sequence.
    assert command.signals == pair.commands[42].signals
    assert command.signals["TORQUE_CMD_COUNTER"] == 42 % 16 and command.signals["MODE"] == 1
    assert emcy.signals == {
        "ERROR_CODE": "TAKEOVER",
        "ERROR_REGISTER": 1,
        "FAULT_NODE": NODE_IDS["MASTER"],
        "FAULT_DETAIL": "NONE",
    }
    assert pair.standby.took_over_at == pytest.approx(42 * T)
    # From now on it is the master: every period, the status tasks, its counter continued.
    assert command_of(pair.tick(43)).signals == pair.commands[43].signals
    assert command_of(pair.tick(44)).signals == pair.commands[44].signals
    status = pair.standby.on_task("MASTER_STATUS", 44 * T)
    assert [f.name for f in status] == ["MASTER_STATUS", "MASTER_YAW"]
    assert status[0].signals["MASTER_STATUS_COUNTER"] == ((39 // 4) + 1) % 16
    assert "MASTER_STATUS_COUNTER" not in pair.standby.on_task("MASTER_STATUS", 45 * T)[0].signals
    # Its own echo (the loopback fallback) is no primary back.
    assert pair.standby.on_frame(primary_command(pair.commands[44]), 44 * T) == []
    assert pair.standby.stop(50 * T)[0].signals["MODE"] == 0  # it switches the wheels off


def test_the_takeover_frames_encode_and_decode_with_the_dbc(vehicle: Codec) -> None:
    pair = Pair()
    for k in range(20):
        pair.tick(k)
    pair.alive = False
    out = [f for k in range(20, 24) for f in pair.tick(k)]
    emcy = next(f for f in out if f.name == "EMCY_MASTER_B")
    message = vehicle.encode(emcy.name, {**emcy.signals, "EMCY_COUNTER": 0})
    assert message.arbitration_id == 0x085
    decoded = vehicle.db.decode_message(message.arbitration_id, message.data)
    assert str(decoded["ERROR_CODE"]) == "TAKEOVER" and str(decoded["FAULT_NODE"]) == "MASTER"
    assert takeover_code() == TAKEOVER


@pytest.mark.parametrize(
    "how", ["primary switched off", "never heard", "late samples", "fault", "nmt stop"]
)
def test_no_takeover_when_the_silence_is_no_master_loss(how: str) -> None:
    pair = Pair()
    if how == "never heard":
        pair.alive = False
    for k in range(30):
        pair.tick(k)
    s = pair.standby
    if how == "primary switched off":  # the end of a ride: MODE OFF, then silence
        off = Frame(VEHICLE, "TORQUE_CMD", {**pair.commands[29].signals, "MODE": 0})
        s.on_frame(primary_command(off), 29 * T + 0.002)
    elif how == "fault":
        s.on_bus_lost(IO, 29 * T)  # its own master is in FAULT: nothing to save
    elif how == "nmt stop":  # at rest (the primary switched off), as CiA 301 says
        off = Frame(VEHICLE, "TORQUE_CMD", {**pair.commands[29].signals, "MODE": 0})
        s.on_frame(primary_command(off), 29 * T + 0.002)
        s.on_frame(rx(VEHICLE, "NMT_NODE_CONTROL", COMMAND=2, NODE_ID=5), 29 * T + 0.003)
        assert s.nmt is NmtState.STOPPED
        on = Frame(VEHICLE, "TORQUE_CMD", {**pair.commands[29].signals, "MODE": 1})
        s.on_frame(primary_command(on), 29 * T + 0.004)
    pair.alive = False
    age = 2 * T if how == "late samples" else 0.0  # a stalled standby reading a backlog
    out = [f for k in range(30, 40) for f in feed(s, k, age)]
    assert out == [] and not s.took_over


def test_a_late_period_neither_counts_nor_resets_the_silence() -> None:
    pair = Pair()
    for k in range(30):
        pair.tick(k)
    pair.alive = False
    s = pair.standby
    feed(s, 30)
    feed(s, 31)  # 2 behind
    feed(s, 32, age=1.5 * T)  # read late: no evidence either way
    assert s.behind_ticks == 2 and not s.took_over
    assert [f.name for f in feed(s, 33)] == ["TORQUE_CMD", "EMCY_MASTER_B"]


def test_a_primary_command_read_a_period_late_is_no_silence() -> None:
    """On a loaded host the standby may run its period k before it reads the primary's
    command of k − 1: judged by ticks, that is 2 behind, never a takeover."""
    pair = Pair()
    for k in range(20):
        pair.tick(k)
    pair.alive = False  # the test hands the primary's commands over itself, a period late
    for k in range(20, 60):
        assert pair.tick(k) == []
        previous = pair.commands.get(k - 1)
        if previous is not None:
            pair.standby.on_frame(primary_command(previous), k * T + 0.002)
    assert not pair.standby.took_over and pair.standby.behind_ticks == 2


@pytest.mark.parametrize(
    "forged", ["heartbeat STOPPED", "heartbeat PRE_OPERATIONAL", "NMT STOP", "EMCY NO_ERROR"]
)
def test_nothing_unauthenticated_blocks_a_takeover(forged: str) -> None:
    """A keyless sender cannot keep the standby from taking over a dead primary: heartbeats
    prove nothing, NMT is refused while the scooter balances, a forged EMCY fails its MAC."""
    pair = Pair()
    for k in range(30):
        pair.tick(k)
    s = pair.standby
    frame = {
        "heartbeat STOPPED": rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=int(NmtState.STOPPED)),
        "heartbeat PRE_OPERATIONAL": rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=127),
        "NMT STOP": rx(VEHICLE, "NMT_NODE_CONTROL", COMMAND=2, NODE_ID=0),
        "EMCY NO_ERROR": Received(Frame(VEHICLE, "EMCY_MASTER", {}), fault="auth"),
    }[forged]
    out = s.on_frame(frame, 29 * T + 0.003)
    if forged == "NMT STOP":
        assert [f.signals["ERROR_CODE"] for f in out] == ["NMT_REFUSED"]
    pair.alive = False
    out = [f for k in range(30, 33) for f in pair.tick(k)]
    assert s.took_over and [f.name for f in out] == ["TORQUE_CMD", "EMCY_MASTER_B"]


@pytest.mark.parametrize(
    "seen", ["EMCY TAKEOVER", "the standby's TORQUE_CMD", "a proven second sender"]
)
def test_a_primary_back_from_a_stall_yields_to_the_standby(seen: str) -> None:
    primary = PrimaryMasterBoard(new_master())
    primary.start(0.0)
    assert primary.nmt is NmtState.OPERATIONAL
    for k in range(20):
        assert command_of(feed(primary, k)) is not None
    if seen == "EMCY TAKEOVER":
        assert primary.on_frame(takeover_emcy(), 20 * T) == []
    elif seen == "the standby's TORQUE_CMD":
        command = Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1})
        assert primary.on_frame(Received(command, source="MASTER_B"), 20 * T) == []
    else:
        assert primary.on_duplicate("TORQUE_CMD", "MASTER", 20 * T) == []
    assert primary.yielded and primary.nmt is NmtState.PRE_OPERATIONAL
    assert [f for k in range(21, 30) for f in feed(primary, k)] == []
    assert primary.on_task("MASTER_STATUS", 30 * T) == [] and primary.stop(31 * T) == []
    assert primary.master.faults == set()  # it gave way: no FAULT, no zero-torque command


@pytest.mark.parametrize(
    "forged",
    ["EMCY TAKEOVER", "its own TORQUE_CMD", "heartbeat PRE_OPERATIONAL", "unproven duplicate"],
)
def test_a_primary_never_yields_to_a_forgery(forged: str) -> None:
    primary = PrimaryMasterBoard(new_master())
    primary.start(0.0)
    for k in range(20):
        feed(primary, k)
    if forged == "EMCY TAKEOVER":  # without the key it fails its MAC
        primary.on_frame(Received(takeover_emcy().frame, fault="auth"), 20 * T)
    elif forged == "its own TORQUE_CMD":  # a replay of its own: MASTER's data ID, stale
        command = Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1})
        primary.on_frame(Received(command, fault="auth"), 20 * T)
    elif forged == "heartbeat PRE_OPERATIONAL":
        for _ in range(2):
            primary.on_frame(rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=127), 20 * T)
    else:
        primary.on_duplicate("TORQUE_CMD", "MASTER", 20 * T, proven=False)
    assert not primary.yielded and primary.nmt is NmtState.OPERATIONAL
    assert command_of(feed(primary, 21)).signals["MODE"] == 1


def test_a_primary_back_from_a_silence_holds_before_commanding() -> None:
    """Two masters never command at once: a primary whose commands were as far apart as a
    takeover needs sends nothing for two periods, in which it reads the standby's."""
    primary = PrimaryMasterBoard(new_master())
    primary.start(0.0)
    for k in range(20):
        feed(primary, k)
    assert command_of(feed(primary, 21)) is not None  # 2 periods apart: no takeover yet
    held = [command_of(feed(primary, k)) for k in (24, 25)]  # 21 → 24: it may have been
    assert held == [None] * HOLD_PERIODS and primary.held_periods == 2 and not primary.yielded
    assert command_of(feed(primary, 26)) is not None  # nobody took over: it commands
    assert command_of(feed(primary, 27)) is not None and primary.held_periods == 2


def test_a_primary_holding_yields_to_the_standbys_first_command() -> None:
    primary = PrimaryMasterBoard(new_master())
    primary.start(0.0)
    for k in range(20):
        feed(primary, k)
    assert command_of(feed(primary, 23)) is None
    command = Frame(VEHICLE, "TORQUE_CMD", {"TORQUE_L": 1.0, "TORQUE_R": 1.0, "MODE": 1})
    primary.on_frame(Received(command, source="MASTER_B"), 23 * T + 0.003)
    assert primary.yielded and [f for k in range(24, 30) for f in feed(primary, k)] == []


def test_a_primary_with_a_standby_still_goes_safe_on_other_faults() -> None:
    primary = PrimaryMasterBoard(new_master())
    primary.start(0.0)
    for k in range(20):
        feed(primary, k)
    out = primary.on_bus_lost(IO, 20 * T)
    assert [f.signals["ERROR_CODE"] for f in out if f.name == "EMCY_MASTER"] == ["BUS_ERROR"]
    assert not primary.yielded and command_of(feed(primary, 21)).signals["MODE"] == 2


def test_lockstep_is_refused() -> None:
    with pytest.raises(LaunchError, match="--mode realtime"):
        parse_nodes("master,wheel_left,wheel_right,hmi,master_standby", "lockstep")
    assert parse_nodes("master,master_b", "realtime") == ("master", "master_standby")
    assert "master_standby" not in parse_nodes(None)


def test_the_e2e_supervision_sees_a_short_gap_not_a_second_stream() -> None:
    """The wheels' TORQUE_CMD check: the primary's 0..39, then the standby's from 43."""
    supervisor = E2ESupervisor(E2EConfig(period_s=T))
    checks = [supervisor.frame(k % 16, None, k * T + 0.001) for k in range(40)]
    checks += [supervisor.frame(k % 16, None, k * T + 0.0015) for k in range(43, 60)]
    assert {c.status for c in checks} == {E2EStatus.OK}
    assert {c.state for c in checks[2:]} == {E2EState.VALID} and all(c.usable for c in checks)


# -- the wheels and the HMI accept and show it ------------------------------------------


def wheel() -> WheelBoard:
    w = WheelBoard(WheelBoardConfig(WheelDriverConfig(side="left")))
    w.start(0.0)
    return w


def drive(w: WheelBoard, k: int, torque: float, source: str | None = None) -> list[float]:
    w.on_frame(rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=k), k * T)
    signals = {"TORQUE_L": torque, "TORQUE_R": torque, "MODE": 1, "TORQUE_CMD_COUNTER": k % 16}
    command = Received(Frame(VEHICLE, "TORQUE_CMD", signals), source=source)
    return [
        f.signals["DRIVE_TORQUE"] for f in w.on_frame(command, k * T) if f.name == "MOTOR_DRIVE_L"
    ]


def takeover_emcy() -> Received:
    return rx(
        VEHICLE,
        "EMCY_MASTER_B",
        ERROR_CODE=TAKEOVER,
        ERROR_REGISTER=1,
        FAULT_NODE=1,
        FAULT_DETAIL=0,
    )


def test_wheel_follows_whichever_master_commands_and_no_heartbeat_matters() -> None:
    w = wheel()
    assert w.heartbeats() == {}
    assert drive(w, 1, 5.0, source="MASTER") == [5.0]
    w.on_frame(takeover_emcy(), 0.006)  # what it says changes nothing for the wheel
    w.on_frame(rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=int(NmtState.STOPPED)), 0.007)
    assert drive(w, 2, 6.0, source="MASTER_B") == [6.0]  # the standby's, authenticated
    assert not w.safe and w.armed


def test_wheel_without_a_takeover_goes_to_zero_when_the_commands_stop() -> None:
    w = wheel()
    drive(w, 1, 5.0)
    w.on_frame(takeover_emcy(), 0.008)  # a TAKEOVER, and then nobody commands
    w.on_frame(rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=4), 4 * T)
    out = w.on_timeout("TORQUE_CMD", 4 * T)
    assert [f.signals["ERROR_CODE"] for f in out if f.name == "EMCY_WHEEL_L"] == [
        "TORQUE_CMD_TIMEOUT"
    ]
    assert [f.signals["DRIVE_TORQUE"] for f in out if f.name == "MOTOR_DRIVE_L"] == [0.0]


def master_status(h: HmiBoard, state: int = 2) -> dict[str, float]:
    return {
        "PITCH": 0.01,
        "PITCH_RATE": 0.0,
        "STATE": state,
        "MASTER_STATUS_COUNTER": 0,
        **{bit: 0 for bit in h._master_fault_bits},
        "TORQUE_SATURATED": 0,
    }


def test_hmi_shows_the_takeover_and_balances_on() -> None:
    h = HmiBoard()
    h.start(0.0)
    for name in ("HEARTBEAT_MASTER", "HEARTBEAT_MASTER_B"):
        h.on_frame(rx(VEHICLE, name, NMT_STATE=5), 0.0)
    status = master_status(h)
    h.on_frame(rx(VEHICLE, "MASTER_STATUS", **status), 0.01)
    assert h.view().faults == [] and h.view().alive["MASTER_B"]
    h.on_frame(takeover_emcy(), 0.02)
    h.on_node_lost("MASTER", 0.3)
    h.on_frame(Received(Frame(VEHICLE, "MASTER_STATUS", status), source="MASTER_B"), 0.3)
    view = h.view()
    assert view.master_state == "BALANCING" and not view.master_lost
    assert view.faults == ["MASTER:LOST", "MASTER_B:TAKEOVER"]
    assert view.last_emcy["MASTER_B"] == "TAKEOVER"
    assert h.status_frame().signals["FAULT_MASTER_LOST"] == 0
    h.on_node_lost("MASTER_B", 0.6)  # a heartbeat lapse is shown, not acted on
    assert h.view().master_state == "BALANCING"
    h.on_timeout("MASTER_STATUS", 0.6)  # its authenticated status missing: the master lost
    assert h.view().master_state is None and h.view().master_lost


def test_hmi_never_shows_a_forged_takeover_or_a_node_only_heartbeats_claim() -> None:
    h = HmiBoard()
    h.start(0.0)
    h.on_frame(rx(VEHICLE, "MASTER_STATUS", **master_status(h)), 0.01)
    h.on_frame(rx(VEHICLE, "HEARTBEAT_MASTER_B", NMT_STATE=5), 0.02)  # no standby runs
    h.on_frame(Received(takeover_emcy().frame, fault="auth"), 0.03)  # keyless: fails its MAC
    h.on_node_lost("MASTER_B", 0.4)
    view = h.view()
    assert view.faults == ["MASTER_B:NOT_VERIFIED"] and "MASTER_B" not in view.last_emcy
    assert view.master_state == "BALANCING" and view.unverified == {"MASTER_B": 1}
    h.on_task("HMI_STATUS", 1.0)
    assert h.view().faults == []  # the forgery is past; a heartbeat alone lists nothing


# -- a real-time ride: kill -9 of the primary at t = 8 s ---------------------------------

ROOT = Path(__file__).resolve().parents[1]
KILL_AT_S = 8.0  # of the ride's plant time
RIDE_S = 12.0
PERIOD_S = 0.005  # the ride's 200 Hz


def _node_pids(launcher: int) -> dict[str, int]:
    """The launcher's `escooter node` children by kind (a wheel with its side)."""
    found = {}
    try:
        children = Path(f"/proc/{launcher}/task/{launcher}/children").read_text().split()
    except OSError:
        return found
    for pid in map(int, children):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
        except OSError:
            continue
        if "node" in argv:
            rest = argv[argv.index("node") + 1 :]
            found[rest[0] + (f"_{rest[2]}" if rest[0] == "wheel" else "")] = pid
    return found


def _wait_for_plant_time(io_spec: str, at_s: float, run: subprocess.Popen) -> None:
    """Until the plant's time is `at_s`, by its IMU samples on the io bus (the HMI's screen
    and the recorder's logs lag behind on a loaded machine, and so may this process: each
    look drains what is queued and goes by the newest sample's tick)."""
    io_codec = Codec(load_io())
    imu_id = load_io().get_message_by_name("IMU_ACCEL").frame_id
    # Only the IMU's frames, filtered below Python (the fallback's BPF program): a test
    # process on a loaded host cannot keep up with the whole io bus.
    bus = open_bus(io_spec, IO, can_filters=[{"can_id": imu_id, "can_mask": 0x7FF}])
    end = time.monotonic() + 240  # a loaded machine starts six processes slowly
    try:
        while True:
            assert run.poll() is None, run.communicate()
            assert time.monotonic() < end, f"the ride never got to t = {at_s} s"
            tick, msg = None, bus.recv(0.1)
            while msg is not None:
                if msg.arbitration_id == imu_id:
                    decoded = io_codec.decode(msg)
                    tick = int(decoded[1]["TICK_LOW"]) if decoded else tick
                msg = bus.recv(0)
            if tick is not None and tick * PERIOD_S >= at_s - 0.3:
                time.sleep(max(0.0, at_s - tick * PERIOD_S))
                return
    finally:
        bus.shutdown()


def _plant_time(io_log: list, wall: float) -> float:
    """The plant time of the first IMU sample sent at or after `wall`."""
    tick = next(s["TICK_LOW"] for t, name, s in io_log if name == "IMU_ACCEL" and t >= wall)
    return int(tick) * PERIOD_S


def _tilt_rise_deg(log_dir: Path, at_s: float, window_s: float = 2.0) -> tuple[float, float]:
    """max |θ| over `window_s` after `at_s` and over `window_s` before it [deg]."""
    with (log_dir / "trajectory.csv").open() as f:
        rows = list(csv.reader(f))
    t_col, theta_col = rows[0].index("t[s]"), rows[0].index("theta[rad]")
    samples = [(float(r[t_col]), abs(math.degrees(float(r[theta_col])))) for r in rows[1:]]
    after = max(th for t, th in samples if at_s <= t <= at_s + window_s)
    before = max(th for t, th in samples if at_s - window_s <= t < at_s)
    return after, before


@pytest.mark.slow
def test_kill_9_of_the_primary_mid_ride_the_standby_takes_over(tmp_path: Path) -> None:
    vehicle_port, io_port = free_ports(2)
    io_spec = f"loopback:239.74.67.94,port={io_port}"
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(RIDE_S), "--log-dir", str(tmp_path), "--json",
         "--vehicle", f"loopback:239.74.67.93,port={vehicle_port}",
         "--io", io_spec,
         "--nodes", "master,wheel_left,wheel_right,hmi,master_standby"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    hmi = tmp_path / "hmi.out"
    try:
        _wait_for_plant_time(io_spec, KILL_AT_S, run)
        primary = _node_pids(run.pid)["master"]
        killed_at = time.time()
        os.kill(primary, signal.SIGKILL)
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:  # the test failed: stop the ride in order (logs kept)
            run.send_signal(signal.SIGINT)
            try:
                run.wait(30)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()
    metrics = json.loads(out)
    # The takeover EMCY reports a fault (the primary is gone): a safety stop's status, no
    # fall, and the ride went on to its end without the primary.
    assert run.returncode in (EXIT_OK, EXIT_SAFETY_STOP), err.decode()
    assert metrics["fell"] is False and metrics["plant_finished"]
    assert metrics["nodes"]["master"]["exit_code"] == -signal.SIGKILL
    assert ["EMCY_MASTER_B", "TAKEOVER"] in [e[1:] for e in metrics["emergencies"]]

    vehicle = read_log(tmp_path / "vehicle.log", Codec(load_vehicle()))
    io = read_log(tmp_path / "io.log", Codec(load_io()))
    takeovers = [t for t, n, s in vehicle if n == "EMCY_MASTER_B" and s["ERROR_CODE"] == TAKEOVER]
    assert len(takeovers) == 1, takeovers
    taken_at = takeovers[0]
    emcy = next(s for t, n, s in vehicle if t == taken_at and n == "EMCY_MASTER_B")
    assert emcy["FAULT_NODE"] == NODE_IDS["MASTER"]
    # On a loaded host the primary may stall for three periods before the kill: the standby
    # takes over then, and the primary, back, yields (PrimaryMasterBoard). Either way the
    # wheels must follow the standby without going safe.
    by_kill = taken_at >= killed_at
    cause_at = killed_at if by_kill else taken_at
    wheel_emcys = [
        (round(t - cause_at, 3), n, s["ERROR_CODE"])
        for t, n, s in vehicle
        if n.startswith("EMCY_WHEEL") and t >= cause_at - 0.1
    ]
    # A machine stall of the whole chain shows as CMD_TIMEOUT and NO_ERROR; anything else (a
    # lost master, two streams, a bad frame) would be the takeover's.
    assert {code for _, _, code in wheel_emcys} <= {WHEEL_TIMEOUT, NO_ERROR}, wheel_emcys
    # The primary's last command and the standby's first (it precedes its EMCY).
    commands = [(t, s) for t, n, s in vehicle if n == "TORQUE_CMD"]
    first = max(i for i, (t, _) in enumerate(commands) if t <= taken_at)
    (last_t, last), (first_t, first_cmd) = commands[first - 1], commands[first]
    gap_s = first_t - last_t
    assert (first_cmd["TORQUE_CMD_COUNTER"] - last["TORQUE_CMD_COUNTER"]) % 16 >= 3
    if by_kill:
        assert last_t <= killed_at + PERIOD_S < first_t
    assert gap_s <= 0.02, f"takeover took {1e3 * gap_s:.1f} ms"
    # One master at a time: from the standby's first command on, one stream, in sequence.
    after_takeover = [int(s["TORQUE_CMD_COUNTER"]) for t, s in commands[first:]]
    steps = {(b - a) % 16 for a, b in zip(after_takeover, after_takeover[1:], strict=False)}
    assert 0 not in steps and max(steps) < 8, sorted(steps)
    assert commands[-1][0] > max(taken_at, killed_at) + 2.0  # it commanded to the end
    after, before = _tilt_rise_deg(tmp_path, _plant_time(io, cause_at))
    assert after - before < 1.0, (after, before)
    print(
        f"takeover after {'the kill' if by_kill else 'a stall of the primary before the kill'}"
        f" (t = {_plant_time(io, cause_at):.2f} s): the primary's last TORQUE_CMD "
        f"{1e3 * (last_t - cause_at):+.1f} ms from it, the standby's first {1e3 * gap_s:.1f} ms "
        f"later (counter {int(last['TORQUE_CMD_COUNTER'])} -> "
        f"{int(first_cmd['TORQUE_CMD_COUNTER'])}); max tilt {before:.2f} deg in the 2 s "
        f"before, {after:.2f} deg in the 2 s after; ride max {metrics['max_tilt_deg']:.2f} deg; "
        f"wheel EMCYs {wheel_emcys}"
    )
    # The HMI shows it, balancing on.
    shown = [line for line in hmi.read_text().splitlines() if "MASTER_B:TAKEOVER" in line]
    assert shown and "state=BALANCING" in shown[0], shown[:1]


@pytest.mark.parametrize(
    "argv",
    [
        [
            "run",
            "--mode",
            "lockstep",
            "--nodes",
            "master,wheel_left,wheel_right,hmi,master_standby",
        ],
        ["node", "master_standby", "--mode", "lockstep"],
    ],
    ids=["run", "node"],
)
def test_the_cli_refuses_a_standby_in_lockstep_with_one_line(argv: list[str], tmp_path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "escooter", *argv, "--log-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "real" in lines[0] and "lock-step" in lines[0], lines
