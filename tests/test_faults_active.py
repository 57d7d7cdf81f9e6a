"""The fault model (docs/faults.md): an active fault is what is wrong now (shown, and what
a board acts on), the history is what was sent (emergency frames, their count).

Board logic first (frames in, frames out); then whole rides: the in-process lock-step bench
and the multi-process real-time run, whose vehicle.log must hold no emergency frame at all
on a normal ride, and whose wheels must still catch a stalled master within the watchdog's
3 periods, measured from the frames' time stamps, and clear the fault when it is back.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

import can_db
from can_db.codec import Codec
from escooter.bench import LockstepBench
from escooter.recorder import read_log
from firmware.boards.base import IO, VEHICLE, Frame, Received
from firmware.boards.wheel import COMMAND_TIMEOUT_S, WheelBoard, WheelBoardConfig
from firmware.runtime.loopback import free_ports
from firmware.wheel_driver import WheelDriverConfig
from plant.scenario import builtin, with_overrides

ROOT = Path(__file__).resolve().parents[1]
OPERATIONAL, STOPPED = 5, 4
MODE_OFF, MODE_BALANCE = 0, 1
PERIOD_S = 0.005  # the wheels' 200 Hz


# -- the wheel's fault model, as logic ----------------------------------------------------


def rx(bus: str, name: str, fault: str | None = None, **signals: float) -> Received:
    return Received(Frame(bus, name, signals), fault=fault)


def heartbeat(state: int = OPERATIONAL) -> Received:
    return rx(VEHICLE, "HEARTBEAT_MASTER", NMT_STATE=state)


def command(counter: int, torque: float = 5.0, mode: int = MODE_BALANCE, fault=None) -> Received:
    return rx(
        VEHICLE,
        "TORQUE_CMD",
        fault,
        TORQUE_L=torque,
        TORQUE_R=-torque,
        MODE=mode,
        TORQUE_CMD_COUNTER=counter % 16,
    )


class Wheel:
    """A real-time left wheel driver fed by a script; time advances in encoder periods."""

    def __init__(self) -> None:
        config = WheelBoardConfig(WheelDriverConfig(side="left"))
        self.board = WheelBoard(config)
        self.board.start(0.0)
        self.tick = 0
        self.sent: list[Frame] = []

    @property
    def now(self) -> float:
        return self.tick * PERIOD_S

    def frame(self, received: Received) -> list[Frame]:
        out = self.board.on_frame(received, self.now)
        self.sent += out
        return out

    def run(self, periods: int, commands: bool = True, mode: int = MODE_BALANCE) -> None:
        """`periods` encoder samples, each followed by its command unless `commands` is off."""
        for _ in range(periods):
            self.tick += 1
            self.frame(rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=self.tick))
            if commands:
                self.frame(command(self.tick, mode=mode))

    def lapse(self) -> list[Frame]:
        """The runtime's watchdog: no good TORQUE_CMD for 3 periods."""
        out = self.board.on_timeout("TORQUE_CMD", self.now)
        self.sent += out
        return out

    def status(self) -> dict[str, float]:
        """The next sample's status: at the sample, or (commands coming) behind the drive
        of that sample's command, which is sent then."""
        self.tick += 1
        out = self.frame(rx(IO, "ENCODER_L", ENCODER_COUNT=0, TICK_LOW=self.tick))
        if not self._status_of_tick(out):
            out = self.frame(command(self.tick))
        (status,) = self._status_of_tick(out)
        return dict(status.signals)

    def _status_of_tick(self, frames: list[Frame]) -> list[Frame]:
        return [
            f
            for f in frames
            if f.name == "WHEEL_STATUS_L" and f.signals["WHEEL_STATUS_COUNTER"] == self.tick % 16
        ]

    def emergencies(self) -> list[str]:
        return [str(f.signals["ERROR_CODE"]) for f in self.sent if f.name == "EMCY_WHEEL_L"]


def test_the_watchdog_is_not_armed_at_power_up():
    """Boot: the master calibrates, or is not up yet; the watchdog lapses, nothing is wrong."""
    w = Wheel()
    w.run(12, commands=False)
    assert w.lapse() == [] and not w.board.armed
    w.frame(heartbeat())  # a heartbeat arms nothing: it carries no MAC
    w.run(12, commands=False)
    assert w.lapse() == [] and not w.board.armed
    assert w.status()["FAULT_CMD_TIMEOUT"] == 0 and w.board.active_faults() == []
    assert w.emergencies() == []


def test_only_a_valid_balance_command_arms_the_watchdog():
    w = Wheel()
    w.frame(command(1, fault="auth"))  # forged: fails its MAC
    w.run(3, commands=False)
    assert w.lapse() == [] and not w.board.armed
    w.run(1)  # the master's first authenticated BALANCE command
    assert w.board.armed
    w.run(3, commands=False)
    assert w.lapse()[-1].signals["ERROR_CODE"] == "TORQUE_CMD_TIMEOUT"


def test_a_stall_is_active_while_it_lasts_and_stays_in_the_history():
    w = Wheel()
    w.run(5)
    w.run(3, commands=False)  # the master stalls
    emcy = [f for f in w.lapse() if f.name == "EMCY_WHEEL_L"]
    assert [f.signals["ERROR_CODE"] for f in emcy] == ["TORQUE_CMD_TIMEOUT"]
    assert w.board.active_faults() == ["CMD_TIMEOUT"]
    status = w.status()
    assert status["FAULT_CMD_TIMEOUT"] == 1 and status["DRIVE_MODE"] == 0
    w.run(1)  # it is back
    assert w.emergencies() == ["TORQUE_CMD_TIMEOUT", "NO_ERROR"]
    no_error = [f for f in w.sent if f.name == "EMCY_WHEEL_L"][-1].signals
    assert no_error["ERROR_REGISTER"] == 0
    status = w.status()
    assert status["FAULT_CMD_TIMEOUT"] == 0 and status["DRIVE_MODE"] == MODE_BALANCE
    assert w.board.active_faults() == [] and w.board.armed
    assert w.board.fault_history == {"TORQUE_CMD_TIMEOUT": 1}
    drive = w.frame(command(w.tick + 1, torque=7.0))[0]
    assert drive.signals["DRIVE_TORQUE"] == 7.0  # followed again


@pytest.mark.parametrize("how", ["mode off", "board stopped"])
def test_an_orderly_stop_disarms_the_watchdog(how: str):
    w = Wheel()
    w.run(5)
    if how == "mode off":
        w.run(1, mode=MODE_OFF)  # the master's last word, authenticated: the bridge off
    else:
        w.board.stop(w.now)
    w.run(12, commands=False)
    assert w.lapse() == [] and not w.board.armed and w.emergencies() == []


def test_a_heartbeat_saying_stopped_disarms_nothing():
    """A dead master's heartbeat forged STOPPED: the wheel still goes to zero and says so."""
    w = Wheel()
    w.run(5, commands=True)
    w.frame(heartbeat(STOPPED))
    w.run(3, commands=False)
    emcy = w.lapse()
    assert [f.signals["ERROR_CODE"] for f in emcy if f.name == "EMCY_WHEEL_L"] == [
        "TORQUE_CMD_TIMEOUT"
    ]
    drives = [f.signals["DRIVE_TORQUE"] for f in emcy if f.name == "MOTOR_DRIVE_L"]
    assert drives == [0.0]


def test_no_fault_when_the_drive_loop_itself_stopped():
    """The watchdog is checked by the drive loop, clocked by the encoder: when the plant's
    samples stop (the end of a real-time run) nothing is driven and nothing is missed."""
    w = Wheel()
    w.frame(heartbeat())
    w.run(5)
    late = w.now + COMMAND_TIMEOUT_S
    assert w.board.on_timeout("TORQUE_CMD", late) == []
    assert w.board.armed and w.board.active_faults() == []


def test_a_bad_command_shows_in_the_next_status_only():
    w = Wheel()
    w.frame(heartbeat())
    w.run(2)
    assert w.frame(command(w.tick, fault="crc")) == []
    assert w.status()["FAULT_CMD_BAD"] == 1
    assert w.status()["FAULT_CMD_BAD"] == 0
    assert w.board.bad_commands == 1


# -- a whole ride, in process -------------------------------------------------------------


def test_a_lockstep_ride_has_no_emergency_and_no_fault_on_the_screen_from_start_to_end():
    scenario = with_overrides(builtin("ride"), duration_s=2.0)
    bench = LockstepBench(scenario)
    hmi = bench.boards.hmi
    shown: list[tuple[float, list[str], str | None]] = []
    plant = bench.boards.plant
    while not bench.finished:
        bench.advance_to(plant.tick + 20)  # every 0.1 s, the HMI's own refresh
        view = hmi.view()
        shown.append((plant.plant.t, view.faults, view.master_state))
    # The watchdogs were live all along (armed), they just had nothing to report.
    assert bench.boards.wheel_left.armed and bench.boards.wheel_right.armed
    bench.stop()  # in order: the HMI, last, sees the others' STOPPED heartbeats
    view = hmi.view()
    shown.append((plant.plant.t, view.faults, view.master_state))
    emergencies = {
        (node.board.node, name): count
        for node in bench.nodes
        for name, count in node.stats.frames_tx.items()
        if name.startswith("EMCY_")
    }
    assert emergencies == {}
    assert [(t, faults) for t, faults, _ in shown if faults] == []
    assert shown[-1][2] == "STOPPED" and "BALANCING" in {s for _, _, s in shown}


# -- a whole ride, as processes in real time ----------------------------------------------


@dataclass(frozen=True)
class LogFrame:
    t: float
    name: str
    signals: dict[str, float]


def read_vehicle_log(path: Path) -> list[LogFrame]:
    return [LogFrame(*frame) for frame in read_log(path, Codec(can_db.load_vehicle()))]


def children_of(pid: int) -> dict[str, int]:
    """The launcher's nodes by their `escooter node` kind (with the side for wheels)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != pid or b"node" not in argv:
            continue
        args = [a.decode() for a in argv[argv.index(b"node") + 1 :]]
        kind = args[0] + (f"_{args[args.index('--side') + 1]}" if "--side" in args else "")
        found[kind] = int(entry.name)
    return found


def realtime_ride(log_dir: Path, duration_s: float, stall_s: float | None = None) -> list[LogFrame]:
    """`escooter run --mode realtime` of `ride`; with `stall_s`, the master is stopped
    (SIGSTOP) for that long once it balances, as a master that hangs for a moment. Once
    more if, and only if, the first ride failed while the host stopped a CPU past the
    wheels' command timeout (`escooter run` names such a stall); the second counts."""
    returncode, err = _ride_once(log_dir, duration_s, stall_s)
    if returncode != 0 and "the host stopped this machine's CPU" in err:
        shutil.rmtree(log_dir)
        log_dir.mkdir()
        returncode, err = _ride_once(log_dir, duration_s, stall_s)
    # A stall the boards report is a safety stop (escooter.exit_codes, issue 12 §7).
    safety_stop = getattr(importlib.import_module("escooter.exit_codes"), "EXIT_SAFETY_STOP", 0)
    allowed = {0} if stall_s is None else {0, safety_stop}
    assert returncode in allowed, err
    return read_vehicle_log(log_dir / "vehicle.log")


def _ride_once(log_dir: Path, duration_s: float, stall_s: float | None) -> tuple[int, str]:
    vehicle_port, io_port = free_ports(2)
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "ride",
         "--duration", str(duration_s), "--log-dir", str(log_dir),
         "--vehicle", f"loopback:239.74.67.71,port={vehicle_port}",
         "--io", f"loopback:239.74.67.72,port={io_port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        if stall_s is not None:
            end = time.monotonic() + 180  # a loaded machine starts five processes slowly
            while "BALANCING" not in _read(log_dir / "hmi.out"):
                assert run.poll() is None, run.communicate()
                assert time.monotonic() < end, "the ride never got to BALANCING"
                time.sleep(0.05)
            master = children_of(run.pid)["master"]
            time.sleep(0.5)
            os.kill(master, signal.SIGSTOP)
            time.sleep(stall_s)
            os.kill(master, signal.SIGCONT)
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    return run.returncode, err.decode()


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def hmi_faults(log_dir: Path) -> list[str]:
    """The HMI's fault list of every line it wrote (plain mode: at once on a change)."""
    return [
        line.split(" faults=")[1].split()[0]
        for line in (log_dir / "hmi.out").read_text().splitlines()
        if " faults=" in line
    ]


TIMEOUT_CODE, HEARTBEAT_LOST_CODE, NO_ERROR_CODE = 0x8250, 0x8130, 0  # the DBC's codes
# Beyond a watchdog's timeout the emergency may come this much later (scheduling).
SLACK_S = 0.03


def times(frames: list[LogFrame], name: str) -> list[float]:
    return [f.t for f in frames if f.name == name]


def gap_around(stamps: list[float], t: float) -> tuple[float, float] | None:
    """(last stamp before t, first after it), or None when t is not between two."""
    before = [s for s in stamps if s < t]
    after = [s for s in stamps if s > t]
    return (before[-1], after[0]) if before and after else None


def unexplained(frames: list[LogFrame]) -> list[tuple[float, str, int]]:
    """The emergency frames that the bus itself does not explain: a TORQUE_CMD_TIMEOUT
    needs the master's commands to have stopped for the watchdog's 15 ms and to have come
    back (the old boards fired before the first command and after the last), a
    HEARTBEAT_LOST the master's heartbeat to have stopped for 300 ms, and a NO_ERROR an
    explained fault of the same node before it. On a machine that stalls a process now and
    then (CPU starved), the ride may have real faults; never a false one."""
    commands = times(frames, "TORQUE_CMD")
    heartbeats = times(frames, "HEARTBEAT_MASTER")
    explained: set[str] = set()
    out = []
    for f in frames:
        if not f.name.startswith("EMCY_WHEEL_"):
            if f.name.startswith("EMCY_"):
                out.append((f.t, f.name, int(f.signals["ERROR_CODE"])))
            continue
        code = int(f.signals["ERROR_CODE"])
        watched, timeout = {
            TIMEOUT_CODE: (commands, COMMAND_TIMEOUT_S),
            HEARTBEAT_LOST_CODE: (heartbeats, 0.3),
        }.get(code, (None, 0.0))
        if watched is not None:
            gap = gap_around(watched, f.t)
            if gap is not None and timeout - 1e-3 <= f.t - gap[0] < timeout + SLACK_S:
                explained.add(f.name)
                continue
        elif code == NO_ERROR_CODE and f.name in explained:
            continue
        out.append((f.t, f.name, code))
    return out


def disturbed(frames: list[LogFrame]) -> bool:
    """Whether the machine stalled a board during the ride: its periodic frames show a gap
    as long as a watchdog's timeout (the boards then must and do report it)."""
    limits = {"TORQUE_CMD": COMMAND_TIMEOUT_S, "HEARTBEAT_MASTER": 0.3, "MASTER_STATUS": 0.1}
    limits |= {"WHEEL_STATUS_L": 0.1, "WHEEL_STATUS_R": 0.1}
    end = max(times(frames, "TORQUE_CMD"))
    for name, limit in limits.items():
        stamps = [t for t in times(frames, name) if t <= end]
        if any(b - a >= limit - 1e-3 for a, b in zip(stamps, stamps[1:], strict=False)):
            return True
    return False


@pytest.mark.slow
def test_a_realtime_ride_has_no_emergency_frame_and_no_fault_on_the_screen(tmp_path: Path):
    frames = realtime_ride(tmp_path, duration_s=3.0)
    assert sum(f.name == "TORQUE_CMD" for f in frames) > 400  # it did ride
    assert unexplained(frames) == []  # no false fault, whatever the machine's load
    if disturbed(frames):
        pytest.skip("the machine stalled a board during the ride: not a normal ride")
    assert [(f.t, f.name, f.signals) for f in frames if f.name.startswith("EMCY_")] == []
    shown = hmi_faults(tmp_path)
    assert len(shown) >= 3 and set(shown) == {"none"}
    for name in ("wheel_left", "wheel_right", "master"):
        stats = json.loads((tmp_path / f"{name}.json").read_text())["stats"]
        assert not any(k.startswith("EMCY_") for k in stats["frames_tx"]), (name, stats)


@pytest.mark.slow
def test_a_stalled_master_is_caught_within_the_watchdog_and_cleared_when_it_is_back(
    tmp_path: Path,
):
    frames = realtime_ride(tmp_path, duration_s=8.0, stall_s=0.15)
    assert unexplained(frames) == []
    commands = times(frames, "TORQUE_CMD")
    # The stall: the master's silence around the first emergency (a loaded machine may
    # stall the whole bench too, the plant with it: then nothing is driven, and rightly
    # nothing is reported).
    first = min(f.t for f in frames if f.name.startswith("EMCY_WHEEL_"))
    gap = gap_around(commands, first)
    assert gap is not None and gap[1] - gap[0] >= 0.14, gap
    for wheel in ("WHEEL_L", "WHEEL_R"):
        emcy = [f for f in frames if f.name == f"EMCY_{wheel}" and gap[0] < f.t]
        fired, cleared = emcy[0], emcy[1]
        assert int(fired.signals["ERROR_CODE"]) == TIMEOUT_CODE and fired.t < gap[1]
        assert int(cleared.signals["ERROR_CODE"]) == NO_ERROR_CODE
        detect = fired.t - gap[0]
        # 15 ms of watchdog; the rest is the poll and the scheduling of a shared machine.
        assert COMMAND_TIMEOUT_S <= detect < COMMAND_TIMEOUT_S + SLACK_S, (wheel, detect)
        assert 0 <= cleared.t - gap[1] < 0.1, (wheel, cleared.t - gap[1])
        statuses = [f for f in frames if f.name == f"WHEEL_STATUS_{wheel[-1]}"]
        during = [f for f in statuses if fired.t < f.t < gap[1]]
        assert during and all(f.signals["FAULT_CMD_TIMEOUT"] == 1 for f in during)  # active
        assert statuses[-1].signals["FAULT_CMD_TIMEOUT"] == 0  # and then not
    # The screen: the fault off the active list at the end, and in the history. (While it
    # was active, for 0.1 s, the HMI, at a low priority on a loaded machine, may not have
    # drawn at all; tests/test_hmi.py shows the board lists it while the bit is set.)
    shown = hmi_faults(tmp_path)
    last = (tmp_path / "hmi.out").read_text().splitlines()[-1]
    assert shown[-1] == "none", shown
    assert "WHEEL_L:NO_ERROR:x1" in last and "WHEEL_R:NO_ERROR:x1" in last, last
    history = json.loads((tmp_path / "wheel_left.json").read_text())["stats"]["frames_tx"]
    # The history keeps it: every emergency frame is counted, the fault and its clear.
    assert history["EMCY_WHEEL_L"] == len(times(frames, "EMCY_WHEEL_L")) >= 2
