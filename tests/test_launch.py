"""`escooter node` and `escooter run`: the boards and the plant as processes on the loopback
fallback bus. Every test uses its own random free ports (never the default ones), so
parallel runs cannot hear each other, and nothing leaves this host."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import pytest

from escooter.bench import run_lockstep
from escooter.recorder import Recorder
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import open_bus, parse_spec
from firmware.runtime.loopback import free_ports
from plant.scenario import load, with_overrides

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 1.0
PLANT_COLUMNS = ("x", "v", "theta", "theta_dot", "delta", "delta_dot", "C_L", "C_R")
BOARD_ARGS = {
    "master": ["master"],
    "wheel_left": ["wheel", "--side", "left"],
    "wheel_right": ["wheel", "--side", "right"],
    "hmi": ["hmi"],
}


@pytest.fixture
def specs() -> tuple[str, str]:
    vehicle_port, io_port = free_ports(2)
    return (
        f"loopback:239.74.67.1,port={vehicle_port}",
        f"loopback:239.74.67.2,port={io_port}",
    )


def node_cmd(kind: list[str], vehicle: str, io: str, log_dir: Path) -> list[str]:
    return [
        sys.executable, "-m", "escooter", "node", *kind,
        "--vehicle", vehicle, "--io", io, "--mode", "lockstep", "--scenario", "push",
        "--duration", str(DURATION_S), "--log-dir", str(log_dir),
    ]  # fmt: skip


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return [h.split("[")[0] for h in rows[0]], rows[1:]


def running(pid: int) -> bool:
    """Neither gone nor a zombie (an orphan's zombie waits for init to reap it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def assert_gone(pids: list[int]) -> None:
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[str], list[list[str]]]:
    scenario = with_overrides(load("push"), duration_s=DURATION_S)
    traj, _, _ = run_lockstep(scenario)
    path = tmp_path_factory.mktemp("ref") / "trajectory.csv"
    traj.write_csv(path)
    return read_csv(path)


def test_five_processes_in_lockstep(tmp_path: Path, specs: tuple[str, str], reference) -> None:
    vehicle, io = specs
    ready = tmp_path / "ready"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["plant"] = subprocess.Popen(
            [*node_cmd(["plant"], vehicle, io, tmp_path), "--ready-file", str(ready)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        end = time.monotonic() + 60
        while not ready.exists():
            assert procs["plant"].poll() is None, procs["plant"].communicate()
            assert time.monotonic() < end, "the plant never got ready"
            time.sleep(0.05)
        for name, kind in BOARD_ARGS.items():
            procs[name] = subprocess.Popen(
                node_cmd(kind, vehicle, io, tmp_path),
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            )  # fmt: skip
        out, err = procs["plant"].communicate(timeout=90)
        assert procs["plant"].returncode == 0, err.decode()
        for name in BOARD_ARGS:
            assert procs[name].poll() is None, f"{name} died: {procs[name].communicate()}"
            procs[name].send_signal(signal.SIGTERM)
        outputs = {}
        for name in BOARD_ARGS:
            outputs[name], err = procs[name].communicate(timeout=10)
            assert procs[name].returncode == 0, f"{name}: {err.decode()}"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    assert_gone([p.pid for p in procs.values()])

    report = json.loads((tmp_path / "plant.json").read_text())
    assert report["finished"] and report["metrics"]["rows"] > 0
    assert report["latency_ms"]["p50"] is not None and report["realtime_factor"] > 0
    for name in BOARD_ARGS:
        assert "frames_tx" in json.loads((tmp_path / f"{name}.json").read_text())["stats"]
    assert "MASTER:up" in outputs["hmi"].decode()  # the LCD, as plain lines (no tty)

    header, rows = read_csv(tmp_path / "trajectory.csv")
    ref_header, ref_rows = reference
    assert header == ref_header and len(rows) == len(ref_rows)
    # Float for float: the boards answer in an order the two sockets cannot change.
    cols = [header.index(c) for c in PLANT_COLUMNS]
    assert [[r[i] for i in cols] for r in rows] == [[r[i] for i in cols] for r in ref_rows]


@pytest.fixture(scope="module")
def escooter_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One `escooter run` in lock-step, shared by the tests that read its outputs."""
    log_dir = tmp_path_factory.mktemp("run")
    vehicle_port, io_port = free_ports(2)
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "run",
         "--vehicle", f"loopback:239.74.67.1,port={vehicle_port}",
         "--io", f"loopback:239.74.67.2,port={io_port}",
         "--duration", str(DURATION_S), "--log-dir", str(log_dir), "--json"],
        cwd=ROOT, capture_output=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr.decode()
    return log_dir, json.loads(result.stdout)


def test_plant_columns_match_in_process_run(escooter_run, reference) -> None:
    log_dir, _ = escooter_run
    header, rows = read_csv(log_dir / "trajectory.csv")
    ref_header, ref_rows = reference
    cols = [header.index(c) for c in PLANT_COLUMNS]
    assert [[r[i] for i in cols] for r in rows] == [[r[i] for i in cols] for r in ref_rows]


def test_unopenable_bus_is_one_line(tmp_path: Path, specs: tuple[str, str]) -> None:
    _, io = specs
    result = subprocess.run(
        node_cmd(["master"], "socketcan:vcan0", io, tmp_path),
        cwd=ROOT, capture_output=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 1
    lines = result.stderr.decode().strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("escooter node master: ") and "socketcan:vcan0" in lines[0]


def test_node_help_names_buses_and_sniffing() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "node", "--help"],
        cwd=ROOT, capture_output=True, timeout=60, text=True,
    )  # fmt: skip
    assert result.returncode == 0
    text = " ".join(result.stdout.split())
    assert "candump -L vcan0" in text and "-i loopback" in text and "io bus" in text


def test_escooter_run_records_both_buses(escooter_run) -> None:
    tmp_path, metrics = escooter_run
    for name in ("TORQUE_CMD", "WHEEL_STATUS_L", "WHEEL_STATUS_R", "PLANT_TICK"):
        assert metrics["frames"].get(name, 0) > 0, name
    assert metrics["period_jitter_ms"] is None  # lock-step
    assert 0 < metrics["bus_load_percent"] < 100
    assert metrics["latency_ms"]["p99"] is not None and metrics["rows"] > 0
    assert set(metrics["nodes"]) == {"plant", "master", "wheel_left", "wheel_right", "hmi"}
    assert all(n["exit_code"] == 0 for n in metrics["nodes"].values())
    assert_gone([n["pid"] for n in metrics["nodes"].values()])
    # Each node's CPU per tick over the plant's run: every node worked, and no more CPU was
    # counted than the machine's cores had in that window (with start-up, a second or more
    # of imports per node, five nodes would count several times that).
    cpu = metrics["cpu_ms_per_tick"]
    assert set(cpu) == {*metrics["nodes"], "total"}
    assert all(cpu[name] > 0 for name in ("plant", "master", "wheel_left", "wheel_right"))
    assert cpu["total"] == pytest.approx(sum(v for k, v in cpu.items() if k != "total"))
    plant = json.loads((tmp_path / "plant.json").read_text())
    start, end = plant["run_window"]
    ticks = round(plant["simulated_s"] / plant["control_period_s"])
    slack_s = 5 * 0.01 + 0.02 * (os.cpu_count() or 1)  # a clock tick per node, a sample
    assert 1e-3 * cpu["total"] * ticks <= (os.cpu_count() or 1) * (end - start) + slack_s

    db = cantools.database.load_file(str(ROOT / "can_db" / "escooter.dbc"))
    lines = (tmp_path / "vehicle.log").read_text().splitlines()
    assert len(lines) == sum(
        n for name, n in metrics["frames"].items() if name in {m.name for m in db.messages}
    )
    for line in lines:
        stamp, channel, frame = line.split()
        assert stamp.startswith("(") and channel == "vcan0"
        ident, data = frame.split("#")
        db.decode_message(int(ident, 16), bytes.fromhex(data))
    io_line = (tmp_path / "io.log").read_text().splitlines()[0]
    assert io_line.split()[1] == "vcan1"


def children_of(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def start_run(tmp_path: Path, specs: tuple[str, str]) -> tuple[subprocess.Popen[bytes], list[int]]:
    """`escooter run` of a long scenario, once all five nodes are up."""
    vehicle, io = specs
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--vehicle", vehicle, "--io", io,
         "--duration", "30", "--log-dir", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    end = time.monotonic() + 60
    while len(kids := children_of(run.pid)) < 5:
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < end, "the nodes did not start"
        time.sleep(0.1)
    time.sleep(1.0)
    return run, kids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_run_stops_everything_when_a_node_dies(tmp_path: Path, specs) -> None:
    run, kids = start_run(tmp_path, specs)
    victim = kids[1]  # the first board started after the plant: the master
    os.kill(victim, signal.SIGKILL)
    _, err = run.communicate(timeout=30)
    assert run.returncode == 1
    assert "node master" in err.decode() and "exited early" in err.decode()
    assert_gone(kids)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_run_ctrl_c_stops_everything(tmp_path: Path, specs) -> None:
    run, kids = start_run(tmp_path, specs)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=30)
    assert run.returncode == 130, err.decode()
    assert_gone(kids)
    report = json.loads((tmp_path / "plant.json").read_text())
    assert report["finished"] is False  # stopped, but it wrote what it had


def test_run_rejects_unknown_nodes(tmp_path: Path, specs) -> None:
    vehicle, io = specs
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "run", "--vehicle", vehicle, "--io", io,
         "--log-dir", str(tmp_path), "--nodes", "master,bogus"],
        cwd=ROOT, capture_output=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2  # bad input (escooter.exit_codes)
    assert "bogus" in result.stderr.decode()


def test_the_four_node_bus_script_runs_and_keeps_stdout_for_the_metrics(tmp_path: Path) -> None:
    """scripts/launch_bus.sh, the README's main job, short: vcan0/vcan1 where they can be
    made, else the fallback said in one line (private ports here, as a later option wins)."""
    vehicle_port, io_port = free_ports(2)
    result = subprocess.run(
        ["scripts/launch_bus.sh", "--scenario", "push", "--duration", "0.5",
         "--log-dir", str(tmp_path), "--json",
         "--vehicle", f"loopback:239.74.67.61,port={vehicle_port}",
         "--io", f"loopback:239.74.67.62,port={io_port}"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)  # the HMI went to hmi.out: stdout is not a terminal
    assert not metrics["fell"] and metrics["deadline_misses"] is not None
    assert "MASTER:up" in (tmp_path / "hmi.out").read_text()
    assert f"logs: {tmp_path}/vehicle.log" in result.stderr
    if not Path("/sys/class/net/vcan0").exists():
        assert "loopback multicast fallback" in result.stderr
    assert (tmp_path / "vehicle.log").stat().st_size > 0


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_a_sigterm_of_launch_bus_stops_every_node_within_2_s(tmp_path: Path, specs) -> None:
    """`kill -TERM` of the script's own pid, not of the launcher it started."""
    vehicle, io = specs
    script = subprocess.Popen(
        ["scripts/launch_bus.sh", "--scenario", "ride", "--duration", "30",
         "--log-dir", str(tmp_path), "--vehicle", vehicle, "--io", io],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    log, end = tmp_path / "vehicle.log", time.monotonic() + 90
    # Up: every board's boot-up heartbeat (0x701-0x704) and the master's commands are out.
    up = (" 701#", " 702#", " 703#", " 704#", " 110#")
    while not log.exists() or not all(frame in log.read_text() for frame in up):
        assert script.poll() is None, script.communicate()
        assert time.monotonic() < end, "the nodes did not start"
        time.sleep(0.2)
    launchers = children_of(script.pid)
    nodes = [pid for launcher in launchers for pid in children_of(launcher)]
    assert len(launchers) == 1 and len(nodes) == 5, (launchers, nodes)
    os.kill(script.pid, signal.SIGTERM)
    sent, ours = time.monotonic(), (*launchers, *nodes)
    while (alive := [p for p in ours if running(p)]) and time.monotonic() - sent < 2:
        time.sleep(0.02)
    stopped_after = time.monotonic() - sent
    for pid in alive:  # leave nothing behind, whatever the verdict
        os.kill(pid, signal.SIGKILL)
    script.communicate(timeout=30)
    assert not alive, f"still running {stopped_after:.2f} s after the SIGTERM: {alive}"
    master = json.loads((tmp_path / "master.json").read_text())  # a clean stop: it reported
    assert master["node"] == "master"


def test_the_recorder_logs_what_is_still_queued_when_it_stops(
    tmp_path: Path, specs: tuple[str, str]
) -> None:
    """A recorder that lags (it reads in batches, at a low priority) loses nothing."""
    vehicle, io = (parse_spec(s) for s in specs)
    recorder = Recorder({VEHICLE: vehicle, IO: io}, tmp_path)
    recorder.start()
    sender = open_bus(vehicle, VEHICLE)
    try:
        time.sleep(0.1)
        for counter in range(200):
            sender.send(
                can.Message(arbitration_id=0x110, data=bytes([counter]), is_extended_id=False)
            )
        recorder.close()  # at once: most of them are still in the socket
    finally:
        sender.shutdown()
    lines = (tmp_path / "vehicle.log").read_text().splitlines()
    assert [bytes.fromhex(line.split("#")[1])[0] for line in lines] == list(range(200))


def test_real_time_chain_runs_fifo_or_else_at_a_raised_priority(monkeypatch) -> None:
    from escooter import process_priority
    from firmware.runtime.clock import Mode

    calls: list[tuple] = []

    def fifo(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append(("fifo", policy, param.sched_priority))
        if refuse:
            raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(process_priority.os, "sched_setscheduler", fifo)
    monkeypatch.setattr(
        process_priority.os, "nice", lambda increment: calls.append(("nice", increment))
    )
    refuse = False
    process_priority.prioritise("master", Mode.REALTIME)
    assert calls == [("fifo", os.SCHED_FIFO, 11)]  # the chain's first link, above the wheels
    calls.clear()
    process_priority.prioritise("plant", Mode.REALTIME)
    assert calls == [("fifo", os.SCHED_FIFO, 12)]  # the hardware waits for no board
    calls.clear()
    refuse = True
    process_priority.prioritise("wheel_left", Mode.REALTIME)
    assert calls == [("fifo", os.SCHED_FIFO, 10), ("nice", -10)]
    calls.clear()
    process_priority.prioritise("hmi", Mode.REALTIME)  # the display: below the chain, never FIFO
    process_priority.prioritise("wheel_left", Mode.LOCKSTEP)
    assert calls == [("nice", 5), ("nice", -10)]


def test_the_recorder_says_when_the_kernel_dropped_frames_it_was_too_slow_for(
    tmp_path: Path, specs: tuple[str, str], caplog
) -> None:
    vehicle, io = (parse_spec(s) for s in specs)
    recorder = Recorder({VEHICLE: vehicle, IO: io}, tmp_path)  # never started: it lags
    sender = open_bus(vehicle, VEHICLE)
    sent = 30_000  # more than the receive buffer holds
    try:
        for counter in range(sent):
            sender.send(can.Message(arbitration_id=0x110, data=bytes([counter % 256])))
        recorder.close()
    finally:
        sender.shutdown()
    logged = len((tmp_path / "vehicle.log").read_text().splitlines())
    dropped = recorder.recording.dropped["vehicle"]
    assert dropped > 0 and logged + dropped == sent
    assert "vehicle.log is incomplete" in caplog.text


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_nodes_stop_when_the_launcher_is_killed(tmp_path: Path, specs) -> None:
    """A SIGKILL cannot be caught: the nodes follow their launcher's death by themselves."""
    run, kids = start_run(tmp_path, specs)
    end = time.monotonic() + 30.0
    while (tmp_path / "io.log").stat().st_size < 10_000:  # ticking: every board is up
        assert time.monotonic() < end, "the plant did not start ticking"
        time.sleep(0.05)
    run.kill()
    run.communicate(timeout=30)
    end = time.monotonic() + 10.0  # a clean stop each, by itself: no one waits for them now
    while (alive := [pid for pid in kids if running(pid)]) and time.monotonic() < end:
        time.sleep(0.1)
    assert not alive
    master = json.loads((tmp_path / "master.json").read_text())  # a clean stop: it reported
    assert master["node"] == "master"


def test_a_realtime_run_stops_its_boards_in_order_while_the_plant_still_ticks(
    tmp_path: Path, specs
) -> None:
    """At a real-time scenario's end the plant ticks on until the boards have stopped one by
    one, master first: no board sees its inputs lapse, so the HMI's last screens show every
    node STOPPED and never a STATUS_TIMEOUT (which a plant that stopped first caused)."""
    vehicle, io = specs
    duration_s = 2.0
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "push",
         "--duration", str(duration_s), "--vehicle", vehicle, "--io", io,
         "--log-dir", str(tmp_path), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    screens = [
        line for line in (tmp_path / "hmi.out").read_text().splitlines() if "faults=" in line
    ]
    assert "MASTER:up:STOPPED WHEEL_L:up:STOPPED WHEEL_R:up:STOPPED" in screens[-1], screens[-1]

    def stamps(log: str, can_id: str, data: str | None = None) -> list[float]:
        out = []
        for line in (tmp_path / log).read_text().splitlines():
            stamp, _, frame = line.split()
            ident, payload = frame.split("#")
            if ident == can_id and (data is None or payload == data):
                out.append(float(stamp.strip("()")))
        return out

    heartbeats = {"MASTER": "701", "WHEEL_L": "702", "WHEEL_R": "703", "HMI": "704"}
    stopped = {node: stamps("vehicle.log", ident, "04") for node, ident in heartbeats.items()}
    assert all(stopped.values()), stopped  # each said STOPPED (NMT 4) on its way out
    assert stopped["MASTER"][0] < min(stopped["WHEEL_L"][0], stopped["WHEEL_R"][0])
    assert max(stopped["WHEEL_L"][0], stopped["WHEEL_R"][0]) < stopped["HMI"][0]
    assert max(stamps("io.log", "010")) > stopped["HMI"][0]  # PLANT_TICK went on meanwhile
    # A machine loaded enough to stall a board for a watchdog's time makes real faults: the
    # screens are judged on a ride whose periodic frames kept coming.
    commands = stamps("vehicle.log", "110")
    statuses = stamps("vehicle.log", "120") + stamps("vehicle.log", "121")
    stalled = any(b - a >= 0.05 for a, b in zip(commands, commands[1:], strict=False)) or any(
        b - a >= 0.1 for a, b in zip(sorted(statuses), sorted(statuses)[1:], strict=False)
    )
    if not stalled:
        assert all(" faults=none " in line for line in screens), screens
    report = json.loads((tmp_path / "plant.json").read_text())
    rate_hz = report["ticks"] and 1.0 / report["control_period_s"]
    # Only the scenario is recorded, not the ticks after its end.
    assert report["finished"] and report["metrics"]["rows"] == pytest.approx(
        duration_s * rate_hz, abs=2
    )


def test_with_keep_going_a_dead_board_does_not_end_the_ride(tmp_path: Path, specs) -> None:
    """The fault campaign's rides: the HMI killed, the plant and the other boards ride on to
    the scenario's end; the run still fails and names the board."""
    vehicle, io = specs
    run = subprocess.Popen(
        [sys.executable, "-m", "escooter", "run", "--mode", "realtime", "--scenario", "push",
         "--duration", "4", "--keep-going", "--vehicle", vehicle, "--io", io,
         "--log-dir", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    hmi, end = tmp_path / "hmi.out", time.monotonic() + 90
    while not (hmi.exists() and "state=BALANCING" in hmi.read_text()):
        assert run.poll() is None and time.monotonic() < end, run.communicate()
        time.sleep(0.05)
    hmi_pid = 0  # found among the launcher's children, by its command line
    for pid in children_of(run.pid):
        if b"hmi" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"):
            hmi_pid = pid
    assert hmi_pid, "no hmi process"
    os.kill(hmi_pid, signal.SIGKILL)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 1, err
    assert "node hmi" in err and "exited early with status -9" in err
    report = json.loads((tmp_path / "plant.json").read_text())
    assert report["finished"], report  # the plant rode on to the scenario's end


def test_keep_going_is_refused_in_lockstep(tmp_path: Path, specs) -> None:
    vehicle, io = specs
    result = subprocess.run(
        [sys.executable, "-m", "escooter", "run", "--keep-going", "--vehicle", vehicle,
         "--io", io, "--log-dir", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2 and "--keep-going needs --mode realtime" in result.stderr
