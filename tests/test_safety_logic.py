"""Issue 12 §1, §3, §4, §5 as board logic: what the wheels and the master do with an
INVALID stream, a stale command, a silent wheel or IMU, a stall and a duplicate id."""

from __future__ import annotations

from firmware.boards.attack_report import AUTH_QUIET_S
from firmware.boards.base import IO, VEHICLE, Frame, NmtState, Received
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.master import MasterConfig
from firmware.wheel_driver import WheelDriverConfig

T = 0.005


def rx(bus: str, name: str, age: float = 0.0, usable: bool = True, **signals) -> Received:
    return Received(Frame(bus, name, signals), age=age, usable=usable)


def wheel() -> WheelBoard:
    w = WheelBoard(WheelBoardConfig(WheelDriverConfig(side="left")))
    w.start(0.0)
    w.on_frame(rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=5), 0.0)
    return w


def encoder(k: int) -> Received:
    return rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=k)


def command(counter: int, torque: float = 5.0, age: float = 0.0, usable: bool = True):
    return rx(
        VEHICLE,
        "TORQUE_CMD",
        age,
        usable,
        TORQUE_L=torque,
        TORQUE_R=torque,
        MODE=1,
        TORQUE_CMD_COUNTER=counter % 16,
    )


def drives(frames: list[Frame]) -> list[float]:
    return [f.signals["DRIVE_TORQUE"] for f in frames if f.name == "MOTOR_DRIVE_L"]


def emcy(frames: list[Frame]) -> list[tuple[str, str]]:
    return [
        (f.signals["ERROR_CODE"], f.signals["FAULT_DETAIL"])
        for f in frames
        if f.name.startswith("EMCY_")
    ]


def test_wheel_never_applies_a_command_older_than_two_periods() -> None:
    w = wheel()
    w.on_frame(encoder(20), 0.1)
    assert drives(w.on_frame(command(20, 7.0), 0.1)) == [7.0]
    assert drives(w.on_frame(command(18, 9.0), 0.1)) == [9.0]  # two periods: still fresh
    assert w.on_frame(command(17, 60.0), 0.1) == []  # three: stale
    assert w.on_frame(command(20, 60.0, age=0.06), 0.1) == []  # waited past the watchdog
    assert w.stale_commands == 2
    assert "CMD_BAD" not in w.active_faults()  # a stale frame behind a fresh one is no fault


def test_wheel_goes_safe_while_torque_cmd_is_invalid_and_says_why() -> None:
    w = wheel()
    w.on_frame(encoder(1), T)
    w.on_frame(command(1, 20.0), T)
    out = w.on_e2e_invalid("TORQUE_CMD", "wrong_sequence", 2 * T)
    assert drives(out) == [0.0]  # at once, not ramped
    assert emcy(out) == [("BAD_FRAME", "WRONG_SEQUENCE")]
    assert w.on_frame(command(2, 60.0, usable=False), 2 * T) == []
    assert w.on_frame(command(3, 60.0), 3 * T) == []  # usable, but the board is safe
    status = w.on_frame(encoder(4), 4 * T)
    assert status[0].signals["FAULT_CMD_BAD"] == 1 and drives(status) == [0.0]
    assert emcy(w.on_e2e_valid("TORQUE_CMD", 5 * T)) == [("NO_ERROR", "NONE")]
    assert drives(w.on_frame(command(5, 4.0), 5 * T)) == [4.0]


def test_wheel_with_its_own_id_taken_leaves_operational_and_stays_safe() -> None:
    w = wheel()
    w.on_frame(encoder(1), T)
    out = w.on_duplicate("WHEEL_STATUS_L", "WHEEL_L", T)
    assert emcy(out) == [("DUPLICATE_NODE_ID", "DUPLICATE_SENDER")]
    assert w.nmt is NmtState.PRE_OPERATIONAL and w.safe
    assert w.on_duplicate("WHEEL_STATUS_L", "WHEEL_L", 2 * T) == []  # reported once
    assert w.on_frame(command(2, 30.0), 2 * T) == []


def test_wheel_a_second_master_makes_it_safe() -> None:
    w = wheel()
    out = w.on_duplicate("HEARTBEAT_MASTER", "MASTER", 0.1)
    assert emcy(out) == [("DUPLICATE_NODE_ID", "DUPLICATE_SENDER")]
    assert [f.signals["FAULT_NODE"] for f in out if f.name == "EMCY_WHEEL_L"] == [1]
    assert w.safe and "MASTER_LOST" in w.active_faults() and w.nmt is NmtState.OPERATIONAL


def test_wheel_unauthenticated_frames_of_a_second_master_are_said_once_not_acted_on() -> None:
    """SecOC on: doubled master heartbeats alone prove no second master (a replay)."""
    w = wheel()
    out = w.on_duplicate("HEARTBEAT_MASTER", "MASTER", 0.1, proven=False)
    assert emcy(out) == [("DUPLICATE_NODE_ID", "AUTH")]
    assert w.on_duplicate("HEARTBEAT_MASTER", "MASTER", 0.2, proven=False) == []
    assert not w.safe and not w.duplicates and w.nmt is NmtState.OPERATIONAL


# -- the master ---------------------------------------------------------------------------


def master() -> MasterBoard:
    m = MasterBoard(MasterBoardConfig(MasterConfig(calibration_s=0.02)))
    m.start(0.0)
    return m


def samples(m: MasterBoard, k: int, age: float = 0.0) -> list[Frame]:
    out: list[Frame] = []
    for name, signals in (
        ("IMU_ACCEL", {"ACCEL_X": 0, "ACCEL_Y": 0, "ACCEL_Z": 8192}),
        ("IMU_GYRO", {"GYRO_X": 0, "GYRO_Y": 0, "GYRO_Z": 0}),
        ("POT_SAMPLE", {"POT_COUNTS": 2048}),
    ):
        out += m.on_frame(rx(IO, name, age, TICK_LOW=k, **signals), k * T)
    return out


def status(m: MasterBoard, side: str, k: int) -> list[Frame]:
    out = m.on_frame(
        rx(
            VEHICLE,
            f"WHEEL_STATUS_{side}",
            WHEEL_SPEED=0.0,
            WHEEL_TORQUE=0.0,
            WHEEL_STATUS_COUNTER=k % 16,
        ),
        k * T,
    )
    return out + m.on_frame(
        rx(VEHICLE, f"WHEEL_POS_{side}", WHEEL_ANGLE=0.0, WHEEL_POS_COUNTER=k % 16), k * T
    )


def ride(m: MasterBoard, ticks: range, sides=("L", "R")) -> list[Frame]:
    out: list[Frame] = []
    for k in ticks:
        out += samples(m, k)
        for side in sides:
            out += status(m, side, k)
    return out


def codes(frames: list[Frame]) -> list[str]:
    return [f.signals["ERROR_CODE"] for f in frames if f.name == "EMCY_MASTER"]


def test_master_times_out_a_silent_wheel_at_three_periods_not_its_heartbeat() -> None:
    m = master()
    assert codes(ride(m, range(0, 10))) == []
    assert m.output is not None
    out = ride(m, range(10, 13), sides=("L",))  # WHEEL_R quiet from tick 10
    out += m.on_timeout("WHEEL_STATUS_R", 9 * T + 3 * T)  # its watchdog, 3 periods on
    assert codes(out) == ["WHEEL_STATUS_TIMEOUT"]
    assert "WHEEL_R" in m.faults
    zero = [f for f in out if f.name == "TORQUE_CMD" and f.signals["MODE"] == 2]
    assert zero and all(f.signals["TORQUE_L"] == 0 == f.signals["TORQUE_R"] for f in zero)


def test_master_times_out_the_imu_while_the_wheels_answer_the_plant() -> None:
    m = master()
    ride(m, range(0, 10))
    out = m.on_timeout("IMU_ACCEL", 9 * T + 3 * T)  # the plant stopped too, as at the end
    assert codes(out) == []
    for k in range(10, 13):  # ... but no: the wheels still answer encoder samples
        out += status(m, "L", k) + status(m, "R", k)
    out += m.on_task("MASTER_STATUS", 12 * T)  # judged again at the next status task
    assert codes(out) == ["IMU_TIMEOUT"]
    assert m._status_frames()[0].signals["FAULT_IMU_TIMEOUT"] == 1


def test_a_watchdog_lapse_with_the_other_stream_behind_is_no_fault() -> None:
    """The wheels' statuses behind the IMU's tick (a backlog not placed) or ahead of it (a
    status read before its tick's sample) never count as the other stream running on."""
    m = master()
    ride(m, range(0, 10))
    status(m, "L", 10)
    status(m, "R", 10)  # a tick ahead of the IMU (9)
    m._last_frame_at = 0.06
    out = m.on_timeout("WHEEL_STATUS_L", 0.06) + m.on_timeout("IMU_ACCEL", 0.06)
    samples(m, 11, age=0.2)  # the IMU runs on in a backlog, the statuses not placed
    out += m.on_timeout("IMU_ACCEL", 0.065)
    assert codes(out) == []
    assert not {"IMU_TIMEOUT", "WHEEL_L", "WHEEL_R"} & m.faults


def test_the_end_of_the_plant_is_no_timeout() -> None:
    """Everything the master reads stops at once (the plant's end): no fault."""
    m = master()
    ride(m, range(0, 10))
    out = m.on_timeout("IMU_ACCEL", 0.06) + m.on_timeout("WHEEL_STATUS_L", 0.06)
    assert codes(out + m.on_timeout("WHEEL_STATUS_R", 0.06)) == [] and m.faults == set()


def test_master_skips_stale_periods_and_goes_safe_past_its_peers_timeout() -> None:
    m = master()
    ride(m, range(0, 10))
    commands = [f for f in samples(m, 10, age=0.012) if f.name == "TORQUE_CMD"]
    assert commands == [] and m.stale_periods == 1  # skipped, not run late
    assert [f.name for f in samples(m, 11)].count("TORQUE_CMD") == 1
    assert m.faults == set()  # a short stall: followed again
    out = samples(m, 12, age=0.35)  # stalled past the wheels' 300 ms
    assert codes(out) == ["CONTROL_STALL"] and "STALL" in m.faults


def test_master_goes_safe_on_an_invalid_wheel_status_and_shows_bad_frame() -> None:
    m = master()
    ride(m, range(0, 10))
    out = m.on_e2e_invalid("WHEEL_STATUS_L", "wrong_sequence", 0.05)
    assert codes(out) == ["BAD_FRAME"]
    assert [f.signals["FAULT_DETAIL"] for f in out if f.name == "EMCY_MASTER"] == ["WRONG_SEQUENCE"]
    frame = m._status_frames()[0].signals
    assert frame["FAULT_BAD_FRAME"] == 1 and frame["FAULT_WHEEL_L"] == 1


def test_master_unauthenticated_frames_with_its_id_are_said_once_not_acted_on() -> None:
    m = master()
    ride(m, range(0, 10))
    out = m.on_duplicate("HEARTBEAT_MASTER", "MASTER", 0.05, proven=False)
    assert codes(out) == ["DUPLICATE_NODE_ID"] and not m.faults
    assert [f.signals["FAULT_DETAIL"] for f in out if f.name == "EMCY_MASTER"] == ["AUTH"]
    assert m.on_duplicate("HEARTBEAT_MASTER", "MASTER", 0.06, proven=False) == []
    assert m.nmt is NmtState.OPERATIONAL and not [f for f in out if f.name == "TORQUE_CMD"]
    # The attack's emergency ends AUTH_QUIET_S after its last frame, and a new one is said.
    assert codes(m.on_task("MASTER_STATUS", 0.06 + AUTH_QUIET_S - 0.01)) == []
    assert codes(m.on_task("MASTER_STATUS", 0.06 + AUTH_QUIET_S)) == ["NO_ERROR"]
    assert codes(m.on_duplicate("HEARTBEAT_MASTER", "MASTER", 1.0, proven=False)) == [
        "DUPLICATE_NODE_ID"
    ]


def test_master_with_its_id_taken_goes_safe_and_pre_operational() -> None:
    m = master()
    ride(m, range(0, 10))
    out = m.on_duplicate("TORQUE_CMD", "MASTER", 0.05)
    assert codes(out) == ["DUPLICATE_NODE_ID"] and m.nmt is NmtState.PRE_OPERATIONAL
    assert [f for f in out if f.name == "TORQUE_CMD"][0].signals["TORQUE_L"] == 0.0
