"""Issue 12 §5: a wheel that declared its master lost stays safe until the master is back
and an NMT reset (CiA 301's NMT_NODE_CONTROL, ID 0) clears the fault, never silently.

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
LOST_AT = 0.5  # the master's heartbeat lapses here


def rx(bus: str, name: str, **signals) -> Received:
    return Received(Frame(bus, name, signals))


def heartbeat(state: NmtState = NmtState.OPERATIONAL) -> Received:
    return rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=int(state))


def nmt(command: str, node_id: int) -> Received:
    """The NMT command as it comes off the bus: encoded and decoded with the DBC."""
    codec = Codec(load_vehicle())
    frame = codec.encode(NMT_COMMAND, {"COMMAND": command, "NODE_ID": node_id})
    decoded = codec.decode_checked(frame)
    assert decoded is not None and decoded[2] is None
    return rx(VEHICLE, NMT_COMMAND, **decoded[1])


def command(k: int, torque: float = 5.0) -> Received:
    return rx(
        VEHICLE,
        "TORQUE_CMD",
        TORQUE_L=torque,
        TORQUE_R=torque,
        MODE=1,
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


def latched_wheel() -> WheelBoard:
    """A real-time left wheel that rode 20 periods, then lost its master's heartbeat."""
    w = WheelBoard(WheelBoardConfig(WheelDriverConfig(side="left")))
    w.start(0.0)
    w.on_frame(heartbeat(), 0.0)
    for k in range(20):
        assert drives(tick(w, k)) == [pytest.approx(5.0)]
    assert w.armed
    out = w.on_node_lost("MASTER", LOST_AT)
    assert emcy(out) == ["HEARTBEAT_LOST"] and drives(out) == [0.0]
    assert "MASTER_LOST" in w.active_faults() and w.safe
    return w


def test_a_wheel_latched_after_master_loss_stays_at_zero_with_valid_commands_back() -> None:
    w = latched_wheel()
    w.on_frame(heartbeat(), LOST_AT + 0.1)  # the master back from its stall
    w.on_node_back("MASTER", LOST_AT + 0.1)
    for k in range(120, 160):  # 200 ms of valid commands: none reaches the motor
        out = tick(w, k)
        assert drives(out) == [0.0], k
        status = next(f for f in out if f.name == "WHEEL_STATUS_L")
        assert status.signals["FAULT_MASTER_LOST"] == 1
    assert w.master_back and w.safe


def test_an_nmt_reset_with_the_master_back_clears_the_fault_and_restarts() -> None:
    w = latched_wheel()
    w.on_frame(heartbeat(), LOST_AT + 0.1)
    out = w.on_frame(nmt("RESET_NODE", 0), LOST_AT + 0.2)  # to all nodes: 000#8100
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
    # Armed again: a master that goes silent now is a command timeout, as before the loss.
    late = 200 * T + 0.06  # the encoder still sampling, no command for 60 ms
    out = w.on_frame(encoder(212), late) + w.on_timeout("TORQUE_CMD", late)
    assert emcy(out) == ["TORQUE_CMD_TIMEOUT"]


def test_an_nmt_reset_while_the_master_is_missing_is_refused_and_said() -> None:
    w = latched_wheel()
    for when, command_name in (
        (LOST_AT + 0.1, "RESET_NODE"),
        (LOST_AT + 0.2, "RESET_COMMUNICATION"),
    ):
        out = w.on_frame(nmt(command_name, 2), when)
        assert emcy(out) == ["HEARTBEAT_LOST"]  # said again: the fault is still active
        assert not [f for f in out if "HEARTBEAT_WHEEL" in f.name]  # no restart
    assert w.refused_resets == 2 and w.resets == 0
    assert "MASTER_LOST" in w.active_faults() and drives(tick(w, 300)) == [0.0]
    # A master that heartbeats but not OPERATIONAL (pre-operational) is not back either.
    w.on_frame(heartbeat(NmtState.PRE_OPERATIONAL), LOST_AT + 0.3)
    assert emcy(w.on_frame(nmt("RESET_NODE", 0), LOST_AT + 0.3)) == ["HEARTBEAT_LOST"]
    # Back and OPERATIONAL: the same command clears it.
    w.on_frame(heartbeat(), LOST_AT + 0.4)
    assert emcy(w.on_frame(nmt("RESET_COMMUNICATION", 2), LOST_AT + 0.4)) == ["NO_ERROR"]
    assert drives(tick(w, 400, torque=3.0)) == [0.0, pytest.approx(3.0)]


def test_an_nmt_reset_for_another_node_or_not_a_reset_is_ignored() -> None:
    w = latched_wheel()
    w.on_frame(heartbeat(), LOST_AT + 0.1)
    for command_name, node_id in (
        ("RESET_NODE", 3),  # the right wheel's
        ("RESET_NODE", 1),  # the master's
        ("START", 0),
        ("ENTER_PRE_OPERATIONAL", 2),
    ):
        assert w.on_frame(nmt(command_name, node_id), LOST_AT + 0.2) == []
    assert w.resets == w.refused_resets == 0 and w.safe
    assert drives(tick(w, 150)) == [0.0]
    # A corrupt NMT frame (a value outside the DBC's choices) is never acted on.
    bad = Received(Frame(VEHICLE, NMT_COMMAND, {}), fault="choice")
    assert w.on_frame(bad, LOST_AT + 0.3) == [] and w.safe


def test_a_lockstep_wheel_restarts_as_at_power_up() -> None:
    """Lock-step (d = 1): after the reset the first drive is zero, then each tick drives
    the command of the tick before, and the loop never waits for a command it discarded."""
    w = LockstepWheel(WheelBoardConfig(WheelDriverConfig(side="left")), 1)
    w.start(0.0)
    w.on_frame(heartbeat(), 0.0)
    for k in range(10):
        w.on_frame(encoder(k), k * T)
        w.on_frame(command(k), k * T)
    w.on_node_lost("MASTER", 10 * T)
    w.on_frame(heartbeat(), 11 * T)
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


def test_the_hmis_reset_clears_a_latched_wheel_once_the_master_is_back() -> None:
    """The whole procedure at board level: the HMI's frame, through the DBC, to the wheel."""
    codec = Codec(load_vehicle())
    hmi = HmiBoard()
    hmi.start(0.0)
    w = latched_wheel()
    w.on_frame(heartbeat(), LOST_AT + 0.1)
    (frame,) = hold(hmi, LOST_AT + 0.2, 2.1)
    decoded = codec.decode_checked(codec.encode(NMT_COMMAND, dict(frame.signals)))
    assert decoded is not None
    out = w.on_frame(rx(VEHICLE, NMT_COMMAND, **decoded[1]), LOST_AT + 2.2)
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
    a time), a bench playing the master and the plant: the master goes silent for 400 ms,
    comes back, the rider holds the button for 2 s. On the vehicle bus, decoded with the
    DBC: HEARTBEAT_LOST, a reset refused while the master is missing, zero torque with valid
    commands back, the HMI's NMT frame, the wheel's boot-up heartbeat and NO_ERROR, torque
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
    silent = (0.5, 0.9)  # the master stalls: no heartbeat, no command
    press = (1.2, 3.4)  # the rider holds the button
    refused_at = 0.85  # a host's `cansend vcan0 000#8100` while the master is missing
    timeline: list[tuple[float, str, dict]] = []
    drive_at: list[tuple[float, float]] = []
    for node in nodes:
        node.start()
    try:
        for k in range(800):  # 4 s
            t = clock.t = k * T
            master_up = not silent[0] <= t < silent[1]
            bench_io.send(iocodec.encode("ENCODER_L", {"ENCODER_COUNT": 0, "TICK_LOW": k}))
            if master_up:
                torque = {"TORQUE_L": 5.0, "TORQUE_R": 5.0, "MODE": 1}
                bench_v.send(vcodec.encode("TORQUE_CMD", {**torque, "TORQUE_CMD_COUNTER": k % 16}))
                if k % 20 == 0:
                    bench_v.send(vcodec.encode("HEARTBEAT_MASTER", {"NMT_STATE": 5}))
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

    lost = first("EMCY_WHEEL_L", ERROR_CODE="HEARTBEAT_LOST")
    assert 0.5 + 0.2 <= lost <= 0.5 + 0.3 + 2 * T  # 300 ms after the last heartbeat (0.4 s)
    refused = [t for t, n, s in timeline if n == "EMCY_WHEEL_L" and t == refused_at]
    assert refused, "the refused reset is said again on the bus"
    sent = first("NMT_NODE_CONTROL", press[0], COMMAND="RESET_NODE", NODE_ID="ALL")
    assert press[0] + 2.0 <= sent <= press[0] + 2.0 + 0.03  # at 2 s, by the 20 ms samples
    boot = first("HEARTBEAT_WHEEL_L", NMT_STATE="BOOT")
    cleared = first("EMCY_WHEEL_L", ERROR_CODE="NO_ERROR")
    assert sent <= boot <= sent + T and sent <= cleared <= sent + T
    # Zero torque from the loss to the reset, though valid commands came from 0.9 s on.
    assert all(d == 0.0 for t, d in drive_at if lost + T <= t < sent)
    assert [d for t, d in drive_at if t >= sent + 2 * T][:1] == [pytest.approx(5.0)]
    operational = [t for t, n, s in timeline if n == "HEARTBEAT_WHEEL_L" and t > boot]
    assert operational and all(
        s["NMT_STATE"] == "OPERATIONAL"
        for t, n, s in timeline
        if n == "HEARTBEAT_WHEEL_L" and t > boot
    )
    print(
        f"master silent {silent[0]:.3f}-{silent[1]:.3f} s; HEARTBEAT_LOST {lost:.3f} s; "
        f"reset refused {refused_at:.3f} s; button down {press[0]:.3f} s; NMT sent {sent:.3f} s; "
        f"boot-up {boot:.3f} s; NO_ERROR {cleared:.3f} s; "
        f"torque back {next(t for t, d in drive_at if t > sent and d > 0):.3f} s"
    )
