"""Safety behaviour in real time, boards as nodes on virtual buses (one thread each).

A scripted plant feeds the wheel's encoder and the master's ADC at 200 Hz of wall time; a
recorder listens to the vehicle bus. Then a node is silenced mid-run and the others must
react as the firmware promises: a wheel driver without a valid TORQUE_CMD for 3 periods
drives zero and sends an emergency frame; the master without a wheel's statuses goes to
FAULT and commands zero torque. Times are the frames' own
time stamps (the virtual bus stamps each frame when it is sent).
"""

from __future__ import annotations

import threading
import time

import pytest
from conftest import wait_for

import can_db
from can_db.codec import Codec
from escooter.host_steal import StealMonitor, stalls_past_watchdog
from firmware.boards.master import MasterBoard, MasterBoardConfig
from firmware.boards.wheel import WheelBoard, WheelBoardConfig
from firmware.master import MasterConfig, MasterState
from firmware.runtime.clock import Mode
from firmware.runtime.node import Node
from firmware.runtime.scheduler import virtual_buses
from firmware.wheel_driver import WheelDriverConfig

PERIOD_S = 0.005
RIG_E2E = {"tolerance_periods": 20.0}


class Rig:
    """Master and both wheel drivers in real time, a scripted plant, a vehicle-bus recorder."""

    def __init__(self, plant_delay_s: float = 0.0, watch_host: bool = False) -> None:
        self.plant_delay_s = plant_delay_s  # the plant starts late, as the launcher's does
        # What the host took meanwhile (escooter/host_steal.py), for a test that asks: one
        # more thread taking the GIL every 20 ms, which the rig's timing feels.
        self.steal = StealMonitor() if watch_host else None
        self.buses = virtual_buses()
        # Threads of one process hold no 15 ms deadline (the GIL hands the core round in
        # slices of 5 ms and more): the timeouts on statuses and the E2E arrival
        # tolerance are widened here, and this rig checks what happens, not when (the
        # multi-process bus times them: tests/test_faults_active.py, escooter campaign).
        self.master = MasterBoard(
            MasterBoardConfig(
                MasterConfig(calibration_s=0.05),
                status_timeout_periods=8,
                freshness_periods=8,
            )
        )
        self.wheels = [
            WheelBoard(WheelBoardConfig(WheelDriverConfig(side=side), freshness_periods=8))
            for side in ("left", "right")
        ]
        self.nodes = [
            Node(b, self.buses(), Mode.REALTIME, e2e_overrides=RIG_E2E)
            for b in (self.master, *self.wheels)
        ]
        self.stops = {node.board.node: threading.Event() for node in self.nodes}
        self.io = Codec(can_db.load_io())
        self.vehicle = Codec(can_db.load_vehicle())
        self.plant_bus = self.buses(["io"])["io"]
        self.sniffer = self.buses(["vehicle"])["vehicle"]
        self.seen: list[tuple[float, str, dict]] = []
        self._done = threading.Event()
        self.t0 = time.monotonic()
        self.wall_t0 = time.time()  # the time base of the frames' time stamps

    def _plant(self) -> None:
        if self._done.wait(self.plant_delay_s):
            return
        tick = 0
        next_t = time.monotonic()
        while not self._done.is_set():
            low = tick % 65536
            for name, signals in (
                ("ENCODER_L", {"ENCODER_COUNT": 0, "TICK_LOW": low}),
                ("ENCODER_R", {"ENCODER_COUNT": 0, "TICK_LOW": low}),
                ("IMU_ACCEL", {"ACCEL_X": 0, "ACCEL_Y": 0, "ACCEL_Z": 8192, "TICK_LOW": low}),
                ("IMU_GYRO", {"GYRO_X": 0, "GYRO_Y": 0, "GYRO_Z": 0, "TICK_LOW": low}),
                ("POT_SAMPLE", {"POT_COUNTS": 2048, "TICK_LOW": low}),
            ):
                self.plant_bus.send(self.io.encode(name, signals))
            tick += 1
            next_t += PERIOD_S
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _record(self) -> None:
        while not self._done.is_set():
            msg = self.sniffer.recv(0.01)
            if msg is None:
                continue
            decoded = self.vehicle.decode(msg)
            if decoded is not None:
                self.seen.append((msg.timestamp - self.wall_t0, *decoded))

    def __enter__(self) -> Rig:
        if self.steal is not None:
            self.steal.start()
        self.threads = [threading.Thread(target=self._plant), threading.Thread(target=self._record)]
        for node in self.nodes:
            node.start()
            self.threads.append(
                threading.Thread(target=node.run, args=(self.stops[node.board.node],))
            )
        for t in self.threads:
            t.start()
        return self

    def silence(self, node_name: str) -> float:
        """Kill a node the hard way: it stops mid-run without its clean shutdown."""
        node = next(n for n in self.nodes if n.board.node == node_name)
        node.stop_node = lambda: None  # no last frames: it just goes quiet
        self.stops[node_name].set()
        return time.monotonic() - self.t0

    def stall(self, node_name: str, seconds: float) -> None:
        """The node hangs for `seconds` at its next poll (frames queue meanwhile), then
        goes on, as a process that was stopped for a moment."""
        node = next(n for n in self.nodes if n.board.node == node_name)
        poll = node.poll

        def stalled(timeout: float | None = 0.0) -> int:
            node.poll = poll  # type: ignore[method-assign]
            time.sleep(seconds)
            return poll(timeout)

        node.poll = stalled  # type: ignore[method-assign]

    def codes(self, name: str) -> list[str]:
        choices = self.vehicle.message(name).get_signal_by_name("ERROR_CODE").choices
        return [str(choices[int(s["ERROR_CODE"])]) for _, n, s in list(self.seen) if n == name]

    def __exit__(self, *exc: object) -> None:
        for event in self.stops.values():
            event.set()
        self._done.set()
        for t in self.threads:
            t.join(5.0)
        if self.steal is not None:
            self.steal.stop()

    def host_stalled(self) -> bool:
        """The host stopped a CPU of this VM for the wheels' command timeout or longer
        while the rig ran: every board in it stood still that long, whatever it does."""
        assert self.steal is not None, "Rig(watch_host=True) measures the host"
        stalls = [[s.at, s.cpu, s.ms] for s in self.steal.reported()]
        return bool(stalls_past_watchdog({"host_stalls": stalls}))

    def first(self, name: str, after: float, **match: object) -> float | None:
        for t, n, signals in list(self.seen):
            if n == name and t >= after and all(signals.get(k) == v for k, v in match.items()):
                return t
        return None


@pytest.mark.slow
def test_wheel_watchdog_fires_when_the_master_goes_silent():
    with Rig() as rig:
        assert wait_for(lambda: rig.first("TORQUE_CMD", 0.0) is not None)
        time.sleep(0.3)
        killed = rig.silence("MASTER")
        assert wait_for(lambda: rig.first("EMCY_WHEEL_L", killed) is not None)
        emcy = rig.first("EMCY_WHEEL_L", killed)
        # 50 ms of watchdog, plus one 20 ms poll slice of the virtual bus and thread jitter.
        # (Threads of one process: a frame's stamp is taken before the GIL lets it reach
        # its receivers, so the bus's own detection time is measured on the multi-process
        # bus instead, tests/test_faults_active.py.)
        assert emcy - killed < 0.05 + 0.08
        assert rig.codes("EMCY_WHEEL_L")[:1] == ["TORQUE_CMD_TIMEOUT"]  # none at boot
        code = next(s for t, n, s in rig.seen if n == "EMCY_WHEEL_L" and t >= killed)
        choices = rig.vehicle.message("EMCY_WHEEL_L").get_signal_by_name("ERROR_CODE").choices
        assert str(choices[int(code["ERROR_CODE"])]) == "TORQUE_CMD_TIMEOUT"
        assert wait_for(
            lambda: rig.first("WHEEL_STATUS_L", emcy + 0.02, FAULT_CMD_TIMEOUT=1) is not None
        )


@pytest.mark.slow
def test_master_faults_when_a_wheel_goes_quiet_by_its_status_not_its_heartbeat():
    """Issue 12 §3: the wheel's status (3 periods), not its heartbeat (300 ms), finds it."""
    with Rig() as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        time.sleep(0.3)
        killed = rig.silence("WHEEL_R")
        assert wait_for(lambda: rig.first("EMCY_MASTER", killed) is not None)
        assert wait_for(lambda: rig.first("TORQUE_CMD", rig.first("EMCY_MASTER", killed)))
        fault_at = rig.first("EMCY_MASTER", killed)
        # 15 ms of watchdog; threads on virtual buses time no better than tens of ms.
        assert fault_at - killed < 0.3 - 0.11  # well before the heartbeat could
        assert rig.codes("EMCY_MASTER")[0] == "WHEEL_STATUS_TIMEOUT"
        first = next(s for t, n, s in rig.seen if n == "EMCY_MASTER" and t >= killed)
        assert first["FAULT_NODE"] == can_db.NODE_IDS["WHEEL_R"]
        assert wait_for(lambda: rig.first("TORQUE_CMD", fault_at, MODE=2) is not None)
        assert "WHEEL_R" in rig.master.faults
        # Zero to both wheels from the fault on.
        after = [s for t, n, s in list(rig.seen) if n == "TORQUE_CMD" and t > fault_at]
        assert after and all(s["TORQUE_L"] == 0 and s["TORQUE_R"] == 0 for s in after)


@pytest.mark.slow
def test_a_spoofed_heartbeat_does_not_keep_a_dead_wheel_alive():
    """A 1-byte HEARTBEAT_WHEEL_R from someone else while WHEEL_R is dead: found anyway."""
    with Rig() as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        spoofer = rig.buses(["vehicle"])["vehicle"]
        stop = threading.Event()

        def spoof() -> None:
            while not stop.wait(0.1):
                spoofer.send(rig.vehicle.encode("HEARTBEAT_WHEEL_R", {"NMT_STATE": 5}))

        thread = threading.Thread(target=spoof)
        time.sleep(0.2)
        killed = rig.silence("WHEEL_R")
        thread.start()  # the dead wheel's heartbeat goes on, from someone else
        try:
            assert wait_for(lambda: rig.codes("EMCY_MASTER"), timeout=2.0)
            assert rig.codes("EMCY_MASTER")[0] == "WHEEL_STATUS_TIMEOUT"
            assert "WHEEL_R" in rig.master.faults
            assert rig.first("EMCY_MASTER", killed) - killed < 0.15
        finally:
            stop.set()
            thread.join(2.0)


@pytest.mark.slow
def test_no_emergency_at_power_up_while_the_master_waits_for_its_samples():
    """The wheels are up 0.3 s before the plant ticks and the master commands anything."""
    with Rig(plant_delay_s=0.3) as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        time.sleep(0.3)
        emcy = [(round(t, 3), n, s) for t, n, s in list(rig.seen) if n.startswith("EMCY_")]
        assert emcy == []
        assert all(w.active_faults() == [] and w.armed for w in rig.wheels)


@pytest.mark.slow
def test_a_master_stall_is_an_active_fault_until_its_commands_are_back():
    with Rig() as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        time.sleep(0.2)
        stalled = time.time() - rig.wall_t0
        rig.stall("MASTER", 0.1)  # within the 300 ms heartbeat, even on a loaded machine
        assert wait_for(lambda: rig.codes("EMCY_WHEEL_L")[-1:] == ["NO_ERROR"])
        emcy = rig.first("EMCY_WHEEL_L", stalled)
        assert rig.codes("EMCY_WHEEL_L")[:2] == ["TORQUE_CMD_TIMEOUT", "NO_ERROR"]
        assert rig.first("WHEEL_STATUS_L", emcy, FAULT_CMD_TIMEOUT=1) is not None
        time.sleep(0.05)
        assert rig.wheels[0].active_faults() == []  # cleared ...
        history = rig.wheels[0].fault_history  # ... and kept
        assert set(history) == {"TORQUE_CMD_TIMEOUT"} and history["TORQUE_CMD_TIMEOUT"] >= 1
        assert rig.master.faults == set()  # 100 ms is well within its 300 ms heartbeat


class Sender:
    """A second sender on the vehicle bus, in a thread, at `period_s`, for the rig."""

    def __init__(self, rig: Rig, name: str, signals: dict, period_s: float = PERIOD_S) -> None:
        self.bus = rig.buses(["vehicle"])["vehicle"]
        self.rig, self.name, self.signals, self.period_s = rig, name, signals, period_s
        self.sent: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        counter = 7
        codec = self.rig.vehicle
        while not self._stop.wait(self.period_s):
            signals = dict(self.signals)
            if codec.counter_signal(self.name):
                signals[codec.counter_signal(self.name)] = counter % 16
                counter += 1
            # Stamped before the send, as the bus stamps the frame: a wheel's answer can then
            # never look older than the frame it answers.
            sent = time.time() - self.rig.wall_t0
            self.bus.send(codec.encode(self.name, signals))
            self.sent.append(sent)

    def __enter__(self) -> Sender:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)


def detail_name(rig: Rig, signals: dict) -> str:
    choices = rig.vehicle.message("EMCY_WHEEL_L").get_signal_by_name("FAULT_DETAIL").choices
    return str(choices[int(signals["FAULT_DETAIL"])])


def _rogue_beside_the_master() -> tuple[Rig, float]:
    """A rig balancing, then a rogue TORQUE_CMD stream (60 N·m, CRC right, its own counter)
    until both wheels are safe: the rig, stopped, and when the rogue's first frame went out."""
    with Rig(watch_host=True) as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        time.sleep(0.2)
        rogue = {"TORQUE_L": 60.0, "TORQUE_R": 60.0, "MODE": 1}
        with Sender(rig, "TORQUE_CMD", rogue) as sender:
            assert wait_for(lambda: all(w.safe for w in rig.wheels), timeout=2.0)
            start = sender.sent[0]
            time.sleep(0.1)
    return rig, start


@pytest.mark.slow
def test_an_interleaved_second_torque_sender_makes_the_command_invalid():
    """Issue 12 §1: a rogue TORQUE_CMD stream beside the master's: the wheels' E2E
    supervision sees wrong sequences, TORQUE_CMD goes INVALID, each wheel goes safe (zero
    torque) with EMCY BAD_FRAME naming the cause and FAULT_CMD_BAD in its status; the
    rogue's torque is never what the wheel holds. (With authentication off, as here, the
    rogue's frames are as good as the master's: a burst of them in sequence may bring the
    stream back VALID for a moment, NO_ERROR, and INVALID again, BAD_FRAME. With the key
    they fail their MAC and never reach the check: tests/test_secoc.py.)

    Once more if, and only if, a wheel went safe before the rogue began while the host
    stopped a CPU of this VM past the command timeout (a master silent for 16 periods sends
    its next command with the same counter: "repeated"); the second run counts."""
    for _attempt in ("first", "again"):
        rig, start = _rogue_beside_the_master()
        early = [rig.first(f"EMCY_WHEEL_{side}", float("-inf")) for side in ("L", "R")]
        if all(t >= start for t in early if t is not None) or not rig.host_stalled():
            break
    for side in ("L", "R"):
        emcy = rig.first(f"EMCY_WHEEL_{side}", start)
        assert emcy is not None and emcy - start < 0.1
        codes = rig.codes(f"EMCY_WHEEL_{side}")
        assert codes[0] == "BAD_FRAME" and set(codes) <= {"BAD_FRAME", "NO_ERROR"}, codes
        signals = next(s for t, n, s in rig.seen if n == f"EMCY_WHEEL_{side}")
        assert detail_name(rig, signals) in {"WRONG_SEQUENCE", "COUNTER_REPEATED", "AUTH"}
        assert rig.first(f"WHEEL_STATUS_{side}", emcy, FAULT_CMD_BAD=1) is not None
    for wheel in rig.wheels:
        assert wheel.driver.command(0.0) == 0.0 and wheel._command == 0.0
        assert "CMD_BAD" in wheel.active_faults()


@pytest.mark.slow
def test_a_master_stalled_past_the_stall_limit_goes_safe_and_the_wheels_follow_its_zero():
    """A 0.4 s stall of the master: the wheels drive zero within their command timeout and
    say so; the master, back, skips the periods it missed instead of running them late and
    goes safe (CONTROL_STALL): from then on it commands zero, which the wheels follow."""
    with Rig() as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        time.sleep(0.2)
        stalled = time.time() - rig.wall_t0
        rig.stall("MASTER", 0.4)
        assert wait_for(lambda: rig.first("EMCY_MASTER", stalled) is not None, timeout=3.0)
        assert "CONTROL_STALL" in rig.codes("EMCY_MASTER")
        assert rig.master.stale_periods >= 10  # skipped, not sent in a burst
        back = rig.first("EMCY_MASTER", stalled)
        time.sleep(0.2)
        for side in ("L", "R"):
            assert "TORQUE_CMD_TIMEOUT" in rig.codes(f"EMCY_WHEEL_{side}")
        after = [s for t, n, s in list(rig.seen) if n == "TORQUE_CMD" and t > back]
        assert after and all(s["TORQUE_L"] == 0 and s["TORQUE_R"] == 0 for s in after)


@pytest.mark.slow
def test_a_second_master_heartbeat_is_a_duplicate_node_id():
    """Another MASTER heartbeating beside the real one (here saying STOPPED), with
    authentication off, where nothing tells an impostor from a second board: the master,
    whose id it is, goes safe (DUPLICATE_NODE_ID, pre-operational) and commands zero. The
    wheels consume no heartbeat: they follow the master's zero."""
    with Rig() as rig:
        assert wait_for(lambda: rig.master.output is not None)
        assert wait_for(lambda: rig.master.output.state is MasterState.BALANCING)
        start = time.time() - rig.wall_t0
        with Sender(rig, "HEARTBEAT_MASTER", {"NMT_STATE": 4}, period_s=0.1):
            assert wait_for(lambda: "MASTER" in rig.master.duplicates, timeout=3.0)
        assert "DUPLICATE_NODE_ID" in rig.codes("EMCY_MASTER")
        said = rig.first("EMCY_MASTER", start)
        time.sleep(0.1)
        after = [s for t, n, s in list(rig.seen) if n == "TORQUE_CMD" and t > said]
        assert after and all(s["TORQUE_L"] == 0 and s["TORQUE_R"] == 0 for s in after)
        assert not any(w.duplicates for w in rig.wheels)
