"""NMT node control (CiA 301's NMT_NODE_CONTROL, ID 0) carries no MAC: while the scooter
balances a wheel refuses it and says so once per flood; at rest it acts on it (a reset
clears the latched faults and restarts, STOP/START as CiA 301 says).

Board level: the frames go in as the runtime decodes them; what comes out is checked by
its DBC name (the NMT command's bytes by the DBC's own encoding)."""

from __future__ import annotations

import can
import pytest

from can_db import load_vehicle
from can_db.codec import Codec
from firmware.boards.base import IO, VEHICLE, Frame, NmtState, Received
from firmware.boards.hmi import HmiBoard
from firmware.boards.nmt_control import NMT_COMMAND
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.runtime.clock import Mode
from firmware.runtime.lockstep.wheel import LockstepWheel
from firmware.wheel_driver import WheelDriverConfig

T = 0.005  # the control period


def rx(bus: str, name: str, **signals) -> Received:
    return Received(Frame(bus, name, signals))


def nmt(command: str, node_id: int) -> Received:
    """The NMT command as it comes off the bus: encoded and decoded with the DBC."""
    codec = Codec(load_vehicle())
    frame = codec.encode(NMT_COMMAND, {"COMMAND": command, "NODE_ID": node_id})
    decoded = codec.decode_checked(frame)
    assert decoded is not None and decoded[2] is None
    return rx(VEHICLE, NMT_COMMAND, **decoded[1])


def command(k: int, torque: float = 5.0, mode: int = 1) -> Received:
    return rx(
        VEHICLE,
        "TORQUE_CMD",
        TORQUE_L=torque,
        TORQUE_R=torque,
        MODE=mode,
        TORQUE_CMD_COUNTER=k % 16,
    )


def encoder(k: int) -> Received:
    return rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=k)


def drives(frames: list[Frame]) -> list[float]:
    return [f.signals["DRIVE_TORQUE"] for f in frames if f.name == "MOTOR_DRIVE_L"]


def emcy(frames: list[Frame]) -> list[str]:
    return [f.signals["ERROR_CODE"] for f in frames if f.name == "EMCY_WHEEL_L"]


def tick(w: WheelBoard, k: int, torque: float = 5.0) -> list[Frame]:
    """One real-time control period: the encoder sample, then the master's command."""
    now = k * T
    return w.on_frame(encoder(k), now) + w.on_frame(command(k, torque), now)


def balancing_wheel() -> WheelBoard:
    """A real-time left wheel that rode 20 periods on the master's BALANCE commands."""
    w = WheelBoard(WheelBoardConfig(WheelDriverConfig(side="left")))
    w.start(0.0)
    for k in range(20):
        assert drives(tick(w, k)) == [pytest.approx(5.0)]
    assert w.armed and w.balancing
    return w


def latched_wheel() -> WheelBoard:
    """A wheel latched safe: another sender proved to use its id (authenticated frames)."""
    w = balancing_wheel()
    out = w.on_duplicate("WHEEL_STATUS_L", "WHEEL_L", 20 * T, proven=True)
    assert emcy(out) == ["DUPLICATE_NODE_ID"] and drives(out) == [0.0]
    assert w.safe and not w.balancing
    return w


def test_an_nmt_flood_while_balancing_is_refused_reported_once_and_changes_no_drive(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """An NMT frame carries no MAC: 200 Hz of resets to this wheel for 2 s while it
    balances are all refused, said once on the bus, and every drive is the command's; the
    log has a line a second, each saying how many refusals it stands for."""
    caplog.set_level("WARNING", logger="firmware.boards.nmt_control")
    w = balancing_wheel()
    said = []
    for k in range(20, 420):
        out = tick(w, k, torque=4.0 + 0.01 * (k % 7))
        assert drives(out) == [pytest.approx(4.0 + 0.01 * (k % 7))], k
        out = w.on_frame(nmt("RESET_NODE" if k % 2 else "STOP", 2), k * T + 0.001)
        said += emcy(out)
        assert not [f for f in out if f.name.startswith(("HEARTBEAT", "MOTOR"))]
    assert said == ["NMT_REFUSED"]
    assert w.refused_resets == 400 and w.resets == 0 and w.nmt is NmtState.OPERATIONAL
    lines = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert 2 <= len(lines) <= 3, lines
    assert "(and 199 times more in the 1.0 s" in lines[1], lines
    assert w.active_faults() == [] and w.balancing
    # The flood over: NO_ERROR 0.5 s after its last frame, so the report does not stay.
    after = [code for k in range(420, 540) for code in emcy(tick(w, k))]
    assert after == ["NO_ERROR"]


def test_at_rest_a_reset_clears_the_latched_faults_and_restarts() -> None:
    w = latched_wheel()
    for k in range(21, 40):  # latched: commands come, none reaches the motor
        assert drives(tick(w, k)) == [0.0], k
    out = w.on_frame(nmt("RESET_NODE", 0), 40 * T)  # to all nodes: 000#8100
    assert [(f.name, f.signals.get("NMT_STATE")) for f in out if "HEARTBEAT" in f.name] == [
        ("HEARTBEAT_WHEEL_L", NmtState.BOOT)  # CiA 301's boot-up message ...
    ]
    assert w.nmt is NmtState.OPERATIONAL  # ... then autostart
    assert emcy(out) == ["NO_ERROR"] and w.active_faults() == [] and not w.safe
    assert not w.armed  # the watchdog waits for the next valid command
    assert w.resets == 1 and w.refused_resets == 0
    first = tick(w, 200, torque=7.0)
    # Zero at the encoder sample (no command since the reset), then the command at once.
    assert drives(first) == [0.0, pytest.approx(7.0)] and w.armed
    # Armed again: a master that goes silent now is a command timeout.
    late = 200 * T + w.command_timeout_s
    out = w.on_frame(encoder(203), late) + w.on_timeout("TORQUE_CMD", late)
    assert emcy(out) == ["TORQUE_CMD_TIMEOUT"]


def test_a_wheel_whose_master_went_silent_is_at_rest_and_takes_a_reset() -> None:
    w = balancing_wheel()
    out = w.on_frame(encoder(22), 22 * T) + w.on_timeout("TORQUE_CMD", 22 * T)
    assert emcy(out) == ["TORQUE_CMD_TIMEOUT"] and not w.balancing
    assert emcy(w.on_frame(nmt("RESET_COMMUNICATION", 2), 23 * T)) == ["NO_ERROR"]
    assert w.resets == 1 and drives(tick(w, 24, torque=3.0)) == [0.0, pytest.approx(3.0)]


def test_at_rest_stop_and_start_work_as_cia_301_says() -> None:
    w = balancing_wheel()
    w.on_frame(command(20, 0.0, mode=0), 20 * T)  # the master switches the wheels off
    assert not w.balancing
    out = w.on_frame(nmt("STOP", 2), 21 * T)
    assert w.nmt is NmtState.STOPPED and emcy(out) == []
    assert drives(tick(w, 22)) == [0.0]  # no process data: commands are not followed
    w.on_frame(nmt("START", 0), 23 * T)
    assert w.nmt is NmtState.OPERATIONAL
    # Zero at the sample (no command since the stop), then the command at once.
    assert drives(tick(w, 24)) == [0.0, pytest.approx(5.0)]


def test_an_nmt_command_for_another_node_or_a_bad_one_is_ignored() -> None:
    w = latched_wheel()
    for command_name, node_id in (
        ("RESET_NODE", 3),  # the right wheel's
        ("RESET_NODE", 1),  # the master's
    ):
        assert w.on_frame(nmt(command_name, node_id), 21 * T) == []
    assert w.resets == w.refused_resets == 0 and w.safe
    assert drives(tick(w, 150)) == [0.0]
    # A corrupt NMT frame (a value outside the DBC's choices) is never acted on.
    bad = Received(Frame(VEHICLE, NMT_COMMAND, {}), fault="choice")
    assert w.on_frame(bad, 22 * T) == [] and w.safe


def test_a_lockstep_wheel_restarts_as_at_power_up() -> None:
    """Lock-step (d = 1): after the reset the first drive is zero, then each tick drives
    the command of the tick before, and the loop never waits for a command it discarded."""
    w = LockstepWheel(WheelBoardConfig(WheelDriverConfig(side="left")), 1)
    w.start(0.0)
    for k in range(10):
        w.on_frame(encoder(k), k * T)
        w.on_frame(command(k), k * T)
    w.on_duplicate("WHEEL_STATUS_L", "WHEEL_L", 10 * T, proven=True)
    for k in range(10, 14):  # latched: zero, commands ignored
        assert drives(w.on_frame(encoder(k), k * T)) == [0.0]
        w.on_frame(command(k), k * T)
    assert emcy(w.on_frame(nmt("RESET_NODE", 2), 14 * T)) == ["NO_ERROR"]
    assert drives(w.on_frame(encoder(14), 14 * T)) == [0.0]  # the first, as at power-up
    assert w.on_frame(command(14, 6.0), 14 * T) == []
    assert drives(w.on_frame(encoder(15), 15 * T)) == [pytest.approx(6.0)]  # no wait


def test_the_nmt_command_on_the_wire_is_cansends() -> None:
    """`cansend vcan0 000#8100` is RESET_NODE to all nodes, as the DBC decodes it."""
    codec = Codec(load_vehicle())
    msg = can.Message(arbitration_id=0x000, data=bytes.fromhex("8100"), is_extended_id=False)
    decoded = codec.decode_checked(msg)
    assert decoded is not None
    name, signals, fault = decoded
    assert (name, fault) == (NMT_COMMAND, None)
    assert signals == {"COMMAND": 0x81, "NODE_ID": 0}


# --- who sends it: the HMI on a long press ------------------------------------------------

BUTTON_PERIOD_S = 0.02  # HMI_BUTTON's GenMsgCycleTime


def hold(hmi: HmiBoard, start: float, seconds: float) -> list[Frame]:
    """The button pressed for `seconds` from `start`, sampled every 20 ms, then released."""
    out: list[Frame] = []
    steps = round(seconds / BUTTON_PERIOD_S)
    for i in range(steps + 1):
        level = 1 if i < steps else 0
        frame = rx(IO, "HMI_BUTTON", BUTTON=level, TICK_LOW=i)
        out += hmi.on_frame(frame, start + i * BUTTON_PERIOD_S)
    return out


def test_the_hmi_sends_one_reset_to_all_nodes_on_a_2_s_press() -> None:
    codec = Codec(load_vehicle())
    hmi = HmiBoard()
    hmi.start(0.0)
    assert hold(hmi, 1.0, 1.9) == []  # a short press counts, resets nothing
    out = hold(hmi, 5.0, 3.0)  # held 3 s: one command, at 2 s
    assert [f.name for f in out] == [NMT_COMMAND] and hmi.resets_sent == 1
    wire = codec.encode(NMT_COMMAND, dict(out[0].signals))
    assert (wire.arbitration_id, bytes(wire.data)) == (0x000, bytes.fromhex("8100"))
    assert len(hold(hmi, 10.0, 2.5)) == 1 and hmi.resets_sent == 2  # each long press
    assert hmi.view().button_presses == 3


def test_the_hmis_reset_clears_a_latched_wheel_at_rest() -> None:
    """The whole procedure at board level: the HMI's frame, through the DBC, to the wheel."""
    codec = Codec(load_vehicle())
    hmi = HmiBoard()
    hmi.start(0.0)
    w = latched_wheel()
    (frame,) = hold(hmi, 0.2, 2.1)
    decoded = codec.decode_checked(codec.encode(NMT_COMMAND, dict(frame.signals)))
    assert decoded is not None
    out = w.on_frame(rx(VEHICLE, NMT_COMMAND, **decoded[1]), 2.4)
    assert emcy(out) == ["NO_ERROR"] and not w.safe


# --- who sends it: the host ---------------------------------------------------------------


def test_escooter_nmt_reset_puts_cias_frame_on_the_vehicle_bus() -> None:
    """`escooter nmt reset WHEEL_L --vehicle SPEC`: one frame 000#8102 on that bus."""
    from escooter.cli import main
    from firmware.runtime.loopback import LoopbackMulticastBus, free_ports

    (port,) = free_ports(1)
    group = "239.74.67.9"
    listener = LoopbackMulticastBus(group, port=port)
    try:
        spec = f"loopback:{group},port={port}"
        assert main(["nmt", "reset", "WHEEL_L", "--vehicle", spec]) == 0
        assert main(["nmt", "reset", "--communication", "--vehicle", spec]) == 0
        got = [listener.recv(2.0) for _ in range(2)]
    finally:
        listener.shutdown()
    assert [(m.arbitration_id, bytes(m.data).hex()) for m in got if m] == [
        (0, "8102"),
        (0, "8200"),
    ]
    assert main(["nmt", "reset", "WHEEL_X", "--vehicle", spec]) == 2  # argparse's usage error


# --- the whole sequence on the buses, decoded with the DBC ---------------------------------


def test_the_reset_sequence_on_the_bus() -> None:
    """A wheel and the HMI as runtime nodes (real-time logic, a clock the test steps 5 ms at
    a time), a bench playing the master and the plant: the master goes silent for 400 ms
    and comes back; a host's reset while it balances; the master switches the wheels off
    and the rider holds the button for 2 s; the master commands again. On the vehicle bus,
    decoded with the DBC: TORQUE_CMD_TIMEOUT within 3 periods, torque back with the
    commands, NMT_REFUSED, the HMI's NMT frame, the wheel's boot-up heartbeat, torque
    again. Prints the timeline."""
    import uuid

    from firmware.runtime.node import Node

    class Clock:
        t = 0.0

        def __call__(self) -> float:
            return self.t

    clock = Clock()
    vehicle_ch, io_ch = f"nmt-v-{uuid.uuid4().hex}", f"nmt-io-{uuid.uuid4().hex}"

    def bus(channel: str) -> can.BusABC:
        return can.Bus(interface="virtual", channel=channel)

    vcodec, iocodec = Codec(load_vehicle()), Codec(__import__("can_db").load_io())
    wheel = WheelBoard(WheelBoardConfig(WheelDriverConfig(side="left")))
    hmi = HmiBoard()
    nodes = [
        Node(b, {VEHICLE: bus(vehicle_ch), IO: bus(io_ch)}, Mode.REALTIME, clock=clock)
        for b in (wheel, hmi)
    ]
    bench_v, bench_io, rec_v, rec_io = bus(vehicle_ch), bus(io_ch), bus(vehicle_ch), bus(io_ch)
    silent = (0.5, 0.9)  # the master stalls: no command
    refused_at = 0.95  # a host's `cansend vcan0 000#8100` while the scooter balances
    off = (1.0, 3.5)  # the master switches the wheels off: the scooter at rest
    press = (1.2, 3.4)  # the rider holds the button
    timeline: list[tuple[float, str, dict]] = []
    drive_at: list[tuple[float, float]] = []
    for node in nodes:
        node.start()
    try:
        for k in range(800):  # 4 s
            t = clock.t = k * T
            bench_io.send(iocodec.encode("ENCODER_L", {"ENCODER_COUNT": 0, "TICK_LOW": k}))
            if not silent[0] <= t < silent[1]:
                mode = 0 if off[0] <= t < off[1] else 1
                torque = {"TORQUE_L": 5.0 * mode, "TORQUE_R": 5.0 * mode, "MODE": mode}
                bench_v.send(vcodec.encode("TORQUE_CMD", {**torque, "TORQUE_CMD_COUNTER": k % 16}))
            if k % 4 == 0:
                pressed = int(press[0] <= t < press[1])
                bench_io.send(iocodec.encode("HMI_BUTTON", {"BUTTON": pressed, "TICK_LOW": k}))
            if k == round(refused_at / T):
                bench_v.send(can.Message(arbitration_id=0, data=b"\x81\x00", is_extended_id=False))
            for node in nodes:
                node.poll(0)
            while (msg := rec_v.recv(0)) is not None:
                name, signals = vcodec.decode(msg)
                if name.startswith(("EMCY_", "NMT_", "HEARTBEAT_WHEEL")):
                    timeline.append((t, name, vcodec.message(name).decode(msg.data)))
            while (msg := rec_io.recv(0)) is not None:
                if msg.arbitration_id == iocodec.message("MOTOR_DRIVE_L").frame_id:
                    drive_at.append((t, iocodec.decode(msg)[1]["DRIVE_TORQUE"]))
    finally:
        for node in nodes:
            node.stop_node()
        for b in (bench_v, bench_io, rec_v, rec_io):
            b.shutdown()
    for t, name, signals in timeline:
        print(f"{t:6.3f} s  {name:18s} {signals}")

    def first(name: str, after: float = 0.0, **want) -> float:
        return next(
            t
            for t, n, s in timeline
            if t >= after and n == name and all(s[k] == v for k, v in want.items())
        )

    lost = first("EMCY_WHEEL_L", ERROR_CODE="TORQUE_CMD_TIMEOUT")
    last_command = silent[0] - T
    assert last_command + 3 * T <= lost <= last_command + 4 * T  # 3 periods, whatever else
    assert all(d == 0.0 for t, d in drive_at if lost <= t < silent[1])  # zero at once
    # The commands back: zero at the first sample, then followed at once (not latched).
    back = [d for t, d in drive_at if silent[1] <= t < refused_at]
    assert back[:2] == [0.0, pytest.approx(5.0)]
    refused = first("EMCY_WHEEL_L", refused_at, ERROR_CODE="NMT_REFUSED")
    assert refused == pytest.approx(refused_at)  # at once
    assert all(d == pytest.approx(5.0) for t, d in drive_at if silent[1] + T <= t < off[0])
    sent = first("NMT_NODE_CONTROL", press[0], COMMAND="RESET_NODE", NODE_ID="ALL")
    assert press[0] + 2.0 <= sent <= press[0] + 2.0 + 0.03  # at 2 s, by the 20 ms samples
    boot = first("HEARTBEAT_WHEEL_L", NMT_STATE="BOOT")
    assert sent <= boot <= sent + T  # at rest: acted on
    assert wheel.resets == 1 and wheel.refused_resets == 1
    assert [d for t, d in drive_at if t >= off[1] + 2 * T][:1] == [pytest.approx(5.0)]
    operational = [t for t, n, s in timeline if n == "HEARTBEAT_WHEEL_L" and t > boot]
    assert operational and all(
        s["NMT_STATE"] == "OPERATIONAL"
        for t, n, s in timeline
        if n == "HEARTBEAT_WHEEL_L" and t > boot
    )
    print(
        f"master silent {silent[0]:.3f}-{silent[1]:.3f} s; TORQUE_CMD_TIMEOUT {lost:.3f} s; "
        f"reset refused {refused:.3f} s; button down {press[0]:.3f} s; NMT sent {sent:.3f} s; "
        f"boot-up {boot:.3f} s"
    )
