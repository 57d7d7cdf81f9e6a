"""The boards as pure logic (frames in, frames out), and all of them on virtual buses."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from escooter.bench import LockstepBench, run_lockstep
from firmware.boards.base import IO, VEHICLE, Frame, Received
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.master import MasterConfig, MasterState
from firmware.runtime.clock import Mode
from firmware.runtime.lockstep.command_delay import CommandDelay
from firmware.runtime.lockstep.master import LockstepMaster
from firmware.runtime.lockstep.wheel import LockstepWheel
from firmware.wheel_driver import WheelDriverConfig
from plant.scenario import builtin


def wheel(mode: Mode, delay: int = 1) -> WheelBoard:
    config = WheelBoardConfig(WheelDriverConfig(side="left"))
    return LockstepWheel(config, delay) if mode is Mode.LOCKSTEP else WheelBoard(config)


def rx(bus: str, name: str, fault: str | None = None, **signals: float) -> Received:
    return Received(Frame(bus, name, signals), fault=fault)


def encoder(tick: int, count: int = 0) -> Received:
    return rx(IO, "ENCODER_L", ENCODER_COUNT=count, TICK_LOW=tick)


def command(counter: int, torque: float, mode: int = 1, fault: str | None = None) -> Received:
    return rx(
        VEHICLE,
        "TORQUE_CMD",
        fault,
        TORQUE_L=torque,
        TORQUE_R=-torque,
        MODE=mode,
        TORQUE_CMD_COUNTER=counter,
    )


def names(frames: list[Frame]) -> list[str]:
    return [f.name for f in frames]


def test_wheel_lockstep_drives_at_once_with_the_command_of_the_tick_before():
    w = wheel(Mode.LOCKSTEP, delay=1)
    out = w.on_frame(encoder(0), 0.0)
    assert names(out) == ["WHEEL_STATUS_L", "WHEEL_POS_L", "MOTOR_DRIVE_L"]
    assert out[0].signals["WHEEL_STATUS_COUNTER"] == 0
    assert out[-1].signals["DRIVE_TORQUE"] == 0.0  # nothing was commanded before tick 0
    assert w.on_frame(command(0, 12.5), 0.0) == []  # one period of bus delay: for tick 1
    assert not w.wake_on_background()
    out = w.on_frame(encoder(1, 10), 0.005)
    assert names(out) == ["WHEEL_STATUS_L", "WHEEL_POS_L", "MOTOR_DRIVE_L"]
    assert out[-1].signals == {"DRIVE_TORQUE": 12.5, "TICK_LOW": 1}


def test_wheel_lockstep_drive_waits_for_a_late_command_and_wakes_for_it():
    w = wheel(Mode.LOCKSTEP, delay=1)
    w.on_frame(encoder(0), 0.0)
    assert names(w.on_frame(encoder(1), 0.005)) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]
    assert w.wake_on_background()  # the command of tick 0 is not in yet
    drive = w.on_frame(command(0, -4.0), 0.005)
    assert drive[0].signals == {"DRIVE_TORQUE": -4.0, "TICK_LOW": 1}
    assert not w.wake_on_background()
    # The next command is early (the master may overtake the encoder): it waits its tick.
    assert w.on_frame(command(1, 2.0), 0.005) == []
    assert w.on_frame(encoder(2), 0.01)[-1].signals["DRIVE_TORQUE"] == 2.0


def test_wheel_lockstep_drives_the_latest_command_when_its_own_was_lost():
    w = wheel(Mode.LOCKSTEP, delay=1)
    w.on_frame(encoder(0), 0.0)
    w.on_frame(command(0, 3.0), 0.0)
    w.on_frame(encoder(1), 0.005)
    assert names(w.on_frame(encoder(2), 0.01)) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]
    again = w.on_frame(encoder(2), 0.01)  # the plant re-sent tick 2: command 1 was lost
    assert again[-1].signals == {"DRIVE_TORQUE": 3.0, "TICK_LOW": 2}
    assert w.stale_drives == 1 and not w.wake_on_background()


def test_wheel_answers_a_repeated_tick_from_its_cache():
    w = wheel(Mode.LOCKSTEP, delay=0)
    first = w.on_frame(encoder(0, 5), 0.0) + w.on_frame(command(0, 7.0), 0.0)
    assert first[-1].signals["DRIVE_TORQUE"] == 7.0  # no delay: this tick's own command
    again = w.on_frame(encoder(0, 5), 0.0)
    assert again == first
    assert w.on_frame(command(0, 7.0, fault="repeated"), 0.0) == []  # driven already


def test_wheel_ignores_and_counts_a_bad_command():
    w = wheel(Mode.LOCKSTEP, delay=0)
    w.on_frame(encoder(0), 0.0)
    assert w.on_frame(command(0, 50.0, fault="crc"), 0.0) == []
    assert w.bad_commands == 1
    assert w.on_frame(command(0, 5.0), 0.0)[0].signals["DRIVE_TORQUE"] == 5.0


def master_heartbeat(state: int = 5) -> Received:
    return rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=state)


def test_wheel_drives_zero_at_once_three_periods_after_the_last_command():
    w = wheel(Mode.REALTIME)
    assert w.watches() == {"TORQUE_CMD": pytest.approx(0.015)}  # 3 periods at 200 Hz
    w.on_frame(encoder(0), 0.0)
    drive = w.on_frame(command(0, 60.0), 0.0)  # real time: straight to the motor
    assert drive[0].signals == {"DRIVE_TORQUE": 60.0, "TICK_LOW": 0}
    assert w.on_frame(encoder(1), 0.005) == []  # its status waits for command 1...
    late = w.on_frame(encoder(2), 0.01)  # ...which never comes: it goes with the next sample
    assert names(late) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]
    assert late[0].signals["WHEEL_STATUS_COUNTER"] == 1
    # A heartbeat saying the master stopped carries no MAC: it disarms nothing.
    assert w.on_frame(master_heartbeat(4), 0.012) == []
    out = w.on_timeout("TORQUE_CMD", 0.015)
    assert names(out) == ["MOTOR_DRIVE_L", "EMCY_WHEEL_L"]
    assert out[0].signals["DRIVE_TORQUE"] == 0.0  # zero at once, not a ramp
    assert out[1].signals["ERROR_CODE"] == "TORQUE_CMD_TIMEOUT"
    assert out[1].signals["FAULT_NODE"] == 1  # about the master
    drives = [w.on_frame(encoder(k), 0.005 * k)[-1] for k in range(3, 12)]
    assert {d.signals["DRIVE_TORQUE"] for d in drives} == {0.0}
    timed_out = w.on_frame(encoder(50), 0.25)  # no command followed: status at the sample
    assert names(timed_out) == ["WHEEL_STATUS_L", "WHEEL_POS_L", "MOTOR_DRIVE_L"]
    assert timed_out[0].signals["WHEEL_STATUS_COUNTER"] == 50 % 16
    assert timed_out[0].signals["FAULT_CMD_TIMEOUT"] == 1


def test_only_an_authenticated_mode_off_disarms_the_wheels_watchdog():
    w = wheel(Mode.REALTIME)
    w.on_frame(encoder(0), 0.0)
    w.on_frame(command(0, 10.0), 0.0)
    assert w.armed and w.balancing
    w.on_frame(master_heartbeat(4), 0.001)  # STOPPED, from anyone
    w.on_frame(command(1, 0.0, mode=0, fault="auth"), 0.002)  # a forged MODE OFF
    assert w.armed
    w.on_frame(command(1, 0.0, mode=0), 0.003)
    assert not w.armed and not w.balancing
    assert w.on_timeout("TORQUE_CMD", 0.02) == []  # switched off in order: no fault


def test_wheel_status_goes_out_behind_the_drive_of_its_tick():
    """Real time: the master runs tick k + 1 with the statuses of k, so they leave after the
    drive answering k's command, not at k's sample when the master needs the core."""
    w = wheel(Mode.REALTIME)
    w.on_frame(master_heartbeat(), 0.0)
    # No command yet (power-up): the status goes out at the sample.
    assert names(w.on_frame(encoder(0, 40), 0.0)) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]
    assert names(w.on_frame(command(0, 5.0), 0.001)) == ["MOTOR_DRIVE_L"]
    assert w.on_frame(encoder(1, 80), 0.005) == []  # commands come: it waits for the drive
    out = w.on_frame(command(1, 6.0), 0.006)
    assert names(out) == ["MOTOR_DRIVE_L", "WHEEL_STATUS_L", "WHEEL_POS_L"]
    assert out[0].signals == {"DRIVE_TORQUE": 6.0, "TICK_LOW": 1}
    assert out[1].signals["WHEEL_STATUS_COUNTER"] == out[2].signals["WHEEL_POS_COUNTER"] == 1
    assert w.on_frame(command(1, 6.0, fault="repeated"), 0.007) == []  # sent once only
    assert w.on_frame(encoder(2, 120), 0.01) == []
    again = w.on_frame(encoder(2, 120), 0.011)  # the plant re-sent tick 2: answered at once
    assert names(again) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]
    assert names(w.on_frame(command(2, 6.0), 0.012)) == ["MOTOR_DRIVE_L"]  # not twice
    # Commands stop: held one period at most, then at the sample again.
    assert w.on_frame(encoder(3), 0.015) == []
    assert names(w.on_frame(encoder(4), 0.02)) == ["WHEEL_STATUS_L", "WHEEL_POS_L"]  # 3's
    four, five = w.on_frame(encoder(5), 0.025)[::2]
    assert [four.signals["WHEEL_STATUS_COUNTER"], five.signals["WHEEL_STATUS_COUNTER"]] == [4, 5]


def master() -> MasterBoard:
    return MasterBoard(MasterBoardConfig(MasterConfig(calibration_s=0.005)))


def feed_tick(m: MasterBoard, tick: int, accel_x: int = 0, gyro_y: int = 0) -> list[Frame]:
    out = m.on_frame(
        rx(IO, "IMU_ACCEL", ACCEL_X=accel_x, ACCEL_Y=0, ACCEL_Z=8192, TICK_LOW=tick), 0
    )
    out += m.on_frame(rx(IO, "IMU_GYRO", GYRO_X=0, GYRO_Y=gyro_y, GYRO_Z=0, TICK_LOW=tick), 0)
    return out + m.on_frame(rx(IO, "POT_SAMPLE", POT_COUNTS=2048, TICK_LOW=tick), 0)


def test_master_commands_once_per_tick_and_balances_after_calibration():
    m = master()
    assert names(feed_tick(m, 0)) == ["TORQUE_CMD"]
    assert m.output.state is MasterState.CALIBRATING  # its one calibration sample
    out = feed_tick(m, 1)
    assert m.output.state is MasterState.BALANCING
    assert feed_tick(m, 1) == out  # a repeated tick is answered, not re-run


def test_the_master_consumes_no_heartbeat_a_forged_one_changes_nothing():
    m = master()
    assert m.heartbeats() == {}  # a wheel is judged by its authenticated statuses
    feed_tick(m, 0)
    assert m.on_frame(rx(VEHICLE, "HEARTBEAT_WHEEL_L", NMT_STATE=4), 0.01) == []
    assert m.faults == set() and feed_tick(m, 1)[0].signals["MODE"] == 1


def test_the_master_refuses_nmt_while_balancing_and_resets_at_rest():
    m = master()
    m.start(0.0)
    feed_tick(m, 0)
    feed_tick(m, 1)
    assert m.balancing
    reset = rx(VEHICLE, "NMT_NODE_CONTROL", COMMAND=0x81, NODE_ID=0)
    out = m.on_frame(reset, 0.01)
    assert [(f.name, f.signals["ERROR_CODE"]) for f in out] == [("EMCY_MASTER", "NMT_REFUSED")]
    assert m.on_frame(reset, 0.02) == []  # once per flood
    assert feed_tick(m, 2)[0].signals["MODE"] == 1  # balancing on, nothing changed
    m.on_bus_lost(IO, 0.03)  # a latched FAULT: the scooter is at rest
    assert not m.balancing
    out = m.on_frame(reset, 0.6)
    assert [f.name for f in out] == ["HEARTBEAT_MASTER", "EMCY_MASTER"]
    assert out[0].signals["NMT_STATE"] == 0 and out[1].signals["ERROR_CODE"] == "NO_ERROR"
    assert m.faults == set() and m.output is None  # calibrating again from its next sample
    stop = rx(VEHICLE, "NMT_NODE_CONTROL", COMMAND=0x02, NODE_ID=1)
    feed_tick(m, 3)
    m.on_bus_lost(IO, 0.7)
    out = m.on_frame(stop, 0.71)
    assert [f.name for f in out] == ["TORQUE_CMD", "MASTER_STATUS", "MASTER_STATUS"]
    assert out[0].signals["MODE"] == 0 and feed_tick(m, 4) == []  # no process data


def test_master_switches_the_motors_off_beyond_45_degrees():
    m = master()
    feed_tick(m, 0)
    m.controller.pitch_filter.reset(math.radians(50.0))
    out = feed_tick(m, 1)
    assert names(out) == ["TORQUE_CMD", "EMCY_MASTER"]
    assert out[0].signals["TORQUE_L"] == 0.0 and out[0].signals["TORQUE_R"] == 0.0
    assert out[1].signals["ERROR_CODE"] == "TILT_CUTOFF"


def test_master_stop_commands_zero_torque_and_says_stopped():
    m = master()
    feed_tick(m, 0)
    out = m.stop(1.0)
    assert out[0].signals == {"TORQUE_L": 0.0, "TORQUE_R": 0.0, "MODE": 0}
    assert out[1].name == "MASTER_STATUS"
    assert out[1].signals["STATE"] == int(MasterState.STOPPED)


@pytest.fixture(scope="module")
def lockstep_push():
    scenario = replace(builtin("push"), duration_s=3.0)
    return scenario, run_lockstep(scenario)


def test_boards_on_virtual_buses_run_clean(lockstep_push):
    _, (traj, boards, nodes) = lockstep_push
    assert boards.plant.finished and not boards.plant.plant.fell
    assert boards.plant.resends == 0 and boards.master.waits == 0
    for node in nodes:
        stats = node.stats
        assert not stats.bad_by_reason(), (node.board.node, stats.bad)
        assert sum(stats.lost.values()) == 0
        assert sum(stats.encode_errors.values()) == 0
    sent = nodes[1].stats.frames_tx
    # One per tick, calibration included, and the zero-torque one of the clean stop.
    assert sent["TORQUE_CMD"] == boards.plant.plant.hold_ticks + len(traj) + 1


def test_wheel_keeps_a_command_that_overtakes_its_encoder_sample():
    """Two buses are two sockets: TORQUE_CMD(k) may be read before ENCODER(k)."""
    w = wheel(Mode.LOCKSTEP, delay=0)
    w.on_frame(encoder(0), 0.0)
    w.on_frame(command(0, 1.0), 0.0)
    assert w.on_frame(command(1, 4.0), 0.005) == []  # early: held, not dropped
    out = w.on_frame(encoder(1), 0.005)
    assert names(out) == ["WHEEL_STATUS_L", "WHEEL_POS_L", "MOTOR_DRIVE_L"]
    assert out[-1].signals == {"DRIVE_TORQUE": 4.0, "TICK_LOW": 1}


def test_master_reports_init_until_its_first_sample():
    m = master()
    status = m.on_task("MASTER_STATUS", 0.02)
    assert names(status) == ["MASTER_STATUS"]
    assert status[0].signals["STATE"] == int(MasterState.INIT)
    feed_tick(m, 0)
    assert m.on_task("MASTER_STATUS", 0.04)[0].signals["STATE"] == int(MasterState.CALIBRATING)


def test_wheel_drives_zero_at_once_when_a_bus_is_lost_and_follows_again_after():
    w = wheel(Mode.REALTIME)
    w.on_frame(encoder(0), 0.0)
    w.on_frame(command(0, 60.0), 0.0)
    out = w.on_bus_lost(VEHICLE, 0.01)
    assert names(out) == ["MOTOR_DRIVE_L", "EMCY_WHEEL_L"]
    assert out[0].signals["DRIVE_TORQUE"] == 0.0  # not ramped: a dead bus brings no news
    assert out[1].signals["ERROR_CODE"] == "BUS_ERROR"
    assert w.on_frame(command(1, 60.0), 0.012) == []  # not steered while it cannot report
    samples = [w.on_frame(encoder(k), 0.005 * k) for k in range(1, 4)]
    assert all(s[-1].signals["DRIVE_TORQUE"] == 0.0 for s in samples)
    assert samples[0][0].signals["FAULT_BUS_ERROR"] == 1
    back = w.on_bus_back(VEHICLE, 0.5)
    assert back[0].signals["ERROR_CODE"] == "BUS_OFF_RECOVERED"
    assert w.on_frame(command(5, 3.0), 0.51)[0].signals["DRIVE_TORQUE"] == 3.0
    assert w.on_frame(encoder(6), 0.515) == []  # following again: the status waits...
    status = w.on_frame(command(6, 3.0), 0.516)[1]  # ...for the drive of its tick
    assert status.name == "WHEEL_STATUS_L" and status.signals["FAULT_BUS_ERROR"] == 1  # latched


def test_master_faults_to_zero_torque_on_a_lost_bus_and_stays_there():
    m = master()
    feed_tick(m, 0)
    out = m.on_bus_lost(IO, 0.1)
    assert names(out) == ["TORQUE_CMD", "EMCY_MASTER"]
    assert out[0].signals == {"TORQUE_L": 0.0, "TORQUE_R": 0.0, "MODE": 2}
    assert out[1].signals["ERROR_CODE"] == "BUS_ERROR"
    assert m.on_bus_back(IO, 0.5)[0].signals["ERROR_CODE"] == "BUS_OFF_RECOVERED"
    later = feed_tick(m, 1, accel_x=-2000)
    assert later[0].signals["TORQUE_L"] == 0.0 and later[0].signals["MODE"] == 2
    status = m.on_task("MASTER_STATUS", 0.52)[0].signals
    assert status["STATE"] == int(MasterState.FAULT) and status["FAULT_BUS_ERROR"] == 1


def lockstep_master() -> LockstepMaster:
    return LockstepMaster(MasterBoardConfig(MasterConfig(calibration_s=0.005)))


def hear_wheels(m: MasterBoard, tick: int) -> list[Frame]:
    """Both wheels' status and position of `tick`, a speed that differs per tick."""
    out = []
    for side in ("L", "R"):
        out += m.on_frame(
            rx(
                VEHICLE,
                f"WHEEL_STATUS_{side}",
                WHEEL_SPEED=0.3 * tick,
                WHEEL_TORQUE=0.1 * tick,
                WHEEL_STATUS_COUNTER=tick % 16,
            ),
            0,
        )
        out += m.on_frame(
            rx(VEHICLE, f"WHEEL_POS_{side}", WHEEL_ANGLE=0.01 * tick, WHEEL_POS_COUNTER=tick % 16),
            0,
        )
    return out


def test_lockstep_master_runs_each_tick_with_the_status_of_the_tick_before_in_any_order():
    """The plant may publish k + 1 before the master has read the wheels' status of k − 1
    (they come on the other bus): the periods still run in order, with the same inputs."""

    def commands(steps: list[tuple[str, int]]) -> tuple[list[Frame], list[Frame]]:
        m = lockstep_master()
        out = []
        for kind, tick in steps:
            if kind == "samples":
                out += feed_tick(m, tick, accel_x=40 * tick, gyro_y=25 * tick)
            else:
                out += hear_wheels(m, tick)
        return [f for f in out if f.name == "TORQUE_CMD"], out

    in_order, _ = commands(
        [("samples", 0), ("status", 0), ("samples", 1), ("status", 1), ("samples", 2)]
    )
    m = lockstep_master()
    feed_tick(m, 0)
    feed_tick(m, 1)
    assert m.wake_on_background()  # tick 1 is in and waits for the wheels' status of 0
    late, frames = commands(
        [("samples", 0), ("samples", 1), ("samples", 2), ("status", 0), ("status", 1)]
    )
    assert [f.signals["TORQUE_CMD_COUNTER"] for f in late] == [0, 1, 2]
    assert late == in_order
    # Status frames go with every fourth period, before its command: tick 0 here.
    assert names(frames)[:3] == ["MASTER_STATUS", "MASTER_ADAPT", "TORQUE_CMD"]


def test_lockstep_master_skips_a_tick_whose_sample_was_lost_when_the_plant_moves_on():
    m = lockstep_master()
    feed_tick(m, 0)
    hear_wheels(m, 0)
    m.on_frame(rx(IO, "IMU_ACCEL", ACCEL_X=0, ACCEL_Y=0, ACCEL_Z=8192, TICK_LOW=1), 0)
    assert feed_tick(m, 2) == []  # tick 1 lost its gyro and pot samples: 2 waits behind it
    again = feed_tick(m, 2)  # the plant re-sent tick 2 (the wheels lacked command 1)
    assert [f.signals["TORQUE_CMD_COUNTER"] for f in again if f.name == "TORQUE_CMD"] == [2]
    assert m.skipped == 1 and m.waits == 1  # tick 2 ran with the latest status


def test_the_lockstep_record_does_not_depend_on_which_board_runs_first_or_late():
    """What a process reads first, and how far the master lags, is up to the OS: orders of
    the scheduler and a master that runs only every third round stand for it."""
    scenario = replace(builtin("push"), duration_s=1.0)

    def record(order: list[int], master_every: int = 1) -> list[tuple[float, ...]]:
        bench = LockstepBench(scenario)
        nodes = [bench.nodes[i] for i in order]
        master, plant = bench.nodes[1], bench.boards.plant
        rounds = 0
        while not plant.finished:
            rounds += 1
            for node in nodes:
                if node is not master or rounds % master_every == 0:
                    node.drain()
        bench.stop()
        return plant.trajectory.rows

    reference = record([0, 1, 2, 3, 4])  # plant, master, wheels, HMI
    assert record([4, 3, 2, 1, 0]) == reference
    assert record([2, 0, 4, 1, 3]) == reference
    assert record([0, 1, 2, 3, 4], master_every=3) == reference


def test_the_command_delay_drives_the_command_of_d_ticks_before() -> None:
    delay = CommandDelay(delay_periods=1)
    assert delay.sample(100) == 0.0 and not delay.pending  # nothing could be sent before
    delay.command(100 % 16, 1.5)
    assert delay.sample(101) == 1.5  # tick 101 drives the command of tick 100
    assert delay.sample(102) is None and delay.pending  # the command of 101 is late
    assert delay.command(0, 9.0) is False  # not the one it waits for
    assert delay.command(101 % 16, 2.5) is True and not delay.pending
    delay.command(102 % 16, 3.0)
    delay.clear(restart=True)  # a reset: as at power-up, and every command forgotten
    assert delay.sample(103) == 0.0
    assert delay.sample(104) is None  # 103's command was never sent after the reset
    delay.give_up()
    assert not delay.pending
