"""The `escooter` command, in-process with a fast fake simulator, plus one real subprocess run
(enabled once escooter/sim.py exists)."""

from __future__ import annotations

import dataclasses
import importlib.util
import io
import json
import logging
import os
import subprocess
import sys
import types
from pathlib import Path

import can
import numpy as np
import pytest

import can_db
from escooter import cli
from escooter.cli.common import ProgressLine
from plant.scenario import Scenario
from plant.trajectory import COLUMNS, Trajectory

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("fig6_response.png", "fig10_tilt.png", "speed.png")


class FakeSim:
    """Stands in for escooter.sim: a decaying tilt after each push, at the scenario's rate."""

    def __init__(self) -> None:
        self.calls: list[Scenario] = []

    def run_scenario(self, scenario: Scenario, progress=None) -> Trajectory:
        self.calls.append(scenario)
        self.progress = progress
        # The real plant copies its vehicle (e.g. without friction): that must not repeat
        # the heavy-rider warning on the terminal.
        dataclasses.replace(scenario.vehicle)
        dt = 1.0 / scenario.controller.rate_hz
        traj = Trajectory(torque_limit_nm=80.0)
        for t in np.arange(0.0, scenario.duration_s + dt / 2, dt):
            tilt = np.radians(scenario.initial_tilt_deg) * np.exp(-t / 0.2)
            for p in scenario.pushes:
                if t >= p.at_s:
                    tilt += np.radians(2.0) * np.exp(-(t - p.at_s) / 0.15)
            row = dict.fromkeys(COLUMNS, 0.0)
            row.update(
                t=t,
                theta=tilt,
                theta_est=tilt,
                speed_ref=scenario.speed.at(t),
                v=scenario.speed.at(t),
                yaw_rate_ref=scenario.steer.at(t),
                C_L=-400.0 * tilt,
                C_R=-400.0 * tilt,
                ghat=-20.0,
                tauhat=0.1,
                hhat=-2.0,
            )
            traj.append(**row)
            if progress is not None:
                progress(t)
        return traj


@pytest.fixture
def fake_sim(monkeypatch: pytest.MonkeyPatch) -> FakeSim:
    fake = FakeSim()
    module = types.ModuleType("escooter.sim")
    module.run_scenario = fake.run_scenario
    monkeypatch.setitem(sys.modules, "escooter.sim", module)
    return fake


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_sim_writes_csv_metrics_and_figures(
    fake_sim: FakeSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "res"
    status, out, err = run(capsys, "sim", "--scenario", "push", "--out", str(out_dir))
    assert status == 0, err
    assert err == ""
    for name in ("trajectory.csv", "metrics.json", *FIGURES):
        assert (out_dir / name).stat().st_size > 0, name
    assert (out_dir / "fig6_response.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (out_dir / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("t[s],x[m]")
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["scenario"] == "push" and metrics["fell"] is False
    assert metrics["settled"] is True and metrics["settle_time_s"] > 0
    # the summary names the run, its verdict and where the files went
    assert "push" in out and "rigorous" in out and "robust" in out
    assert "settled" in out and str(out_dir) in out and "N*m" in out


def test_json_prints_only_the_metrics(
    fake_sim: FakeSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out, err = run(capsys, "sim", "--scenario", "balance", "--out", str(tmp_path), "--json")
    assert status == 0, err
    printed = json.loads(out)  # nothing else on stdout
    assert printed == json.loads((tmp_path / "metrics.json").read_text())
    assert printed["scenario"] == "balance"


def test_default_output_directory_is_out_slash_scenario(
    fake_sim: FakeSim, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.chdir(tmp_path)
    status, _, err = run(capsys, "sim", "--duration", "3")
    assert status == 0, err
    assert fake_sim.calls[-1].name == "push"  # the default scenario
    assert (tmp_path / "out" / "push" / "metrics.json").exists()


def test_overrides_reach_the_simulator(
    fake_sim: FakeSim, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["sim", "--scenario", "ride", "--model", "paper", "--controller", "paper"]
    argv += ["--duration", "1.5", "--seed", "42", "--out", str(tmp_path), "--json"]
    status, out, err = run(capsys, *argv)
    assert status == 0, err
    s = fake_sim.calls[-1]
    assert (s.name, s.model, s.controller.kind, s.duration_s, s.seed) == (
        "ride",
        "paper",
        "paper",
        1.5,
        42,
    )
    m = json.loads(out)
    assert (m["model"], m["controller"], m["seed"]) == ("paper", "paper", 42)


def test_scenario_file(fake_sim: FakeSim, tmp_path: Path, capsys) -> None:
    example = ROOT / "scripts" / "scenarios" / "example.toml"
    status, out, err = run(capsys, "sim", "--scenario", str(example), "--out", str(tmp_path))
    assert status == 0, err
    assert fake_sim.calls[-1].seed == 7 and "example" in out


BAD_TOML = {
    "malformed.toml": "duration_s = = 3\n",
    "negative.toml": "[vehicle]\nrider_mass_kg = -70.0\n",
    "zero.toml": "duration_s = 0\n",
    "typo.toml": "[controller]\nrate = 200\n",
}


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sim", "--scenario", "nosuch"], "unknown scenario 'nosuch'"),
        (["sim", "--scenario", "{tmp}/missing.toml"], "cannot read scenario file"),
        (["sim", "--scenario", "{tmp}/adir.toml"], "cannot read scenario file"),
        (["sim", "--scenario", "{tmp}/malformed.toml"], "not valid TOML"),
        (["sim", "--scenario", "{tmp}/negative.toml"], "rider_mass_kg"),
        (["sim", "--scenario", "{tmp}/zero.toml"], "duration_s must be > 0"),
        (["sim", "--scenario", "{tmp}/typo.toml"], "unknown key 'rate' in [controller]"),
        (["sim", "--duration", "0"], "duration_s must be > 0"),
        (["sim", "--duration", "-2"], "duration_s must be > 0"),
        (["sim", "--seed", "-1"], "seed must be >= 0"),
    ],
)
def test_bad_input_is_one_error_line_and_status_2(
    fake_sim: FakeSim, tmp_path: Path, capsys, argv: list[str], needle: str
) -> None:
    for name, text in BAD_TOML.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "adir.toml").mkdir()
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    status, out, err = run(capsys, *argv, "--out", str(tmp_path / "o"))
    assert status == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("escooter: error: ") and needle in lines[0]
    assert fake_sim.calls == []  # nothing ran


@pytest.mark.parametrize("grace", ["0", "-1", "inf"])
def test_node_refuses_a_bus_grace_that_is_not_a_positive_time(capsys, grace: str) -> None:
    status, out, err = run(capsys, "node", "wheel", "--side", "left", "--bus-grace", grace)
    assert status == 2 and out == ""
    assert err.splitlines() == [f"escooter: error: --bus-grace {float(grace)}: give a positive "
                                "number of seconds"]  # fmt: skip


@pytest.mark.parametrize(
    "argv", [[], ["sim", "--model", "exact"], ["sim", "--duration", "long"], ["fly"]]
)
def test_usage_errors_are_status_2(capsys, argv: list[str]) -> None:
    status, _, err = run(capsys, *argv)
    assert status == 2
    assert "usage:" in err


def test_help_is_status_0(capsys) -> None:
    status, out, _ = run(capsys, "sim", "--help")
    assert status == 0 and "--scenario" in out


def test_unwritable_output_directory(fake_sim: FakeSim, tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    status, _, err = run(capsys, "sim", "--duration", "1", "--out", str(blocker / "sub"))
    assert status == 2
    assert err.startswith("escooter: error: --out ") and err.count("\n") == 1
    assert "give --out a directory you can write" in err
    assert fake_sim.calls == []  # refused before the run, not after it


def test_heavy_rider_warns_once_on_one_line(fake_sim: FakeSim, tmp_path: Path, capsys) -> None:
    path = tmp_path / "heavy.toml"
    path.write_text("duration_s = 1.0\n[vehicle]\nrider_mass_kg = 100.0\n")
    handlers_before = list(logging.getLogger().handlers)
    status, _, err = run(capsys, "sim", "--scenario", str(path), "--out", str(tmp_path), "--json")
    assert status == 0
    warnings = [ln for ln in err.splitlines() if ln.startswith("escooter: warning:")]
    assert len(warnings) == 1 and "100 kg" in warnings[0], err
    assert logging.getLogger().handlers == handlers_before  # main() cleaned up after itself


def test_missing_simulator_is_reported(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys):
    monkeypatch.setitem(sys.modules, "escooter.sim", None)  # makes the import fail
    status, _, err = run(capsys, "sim", "--duration", "1", "--out", str(tmp_path))
    assert status == 1
    assert err.startswith("escooter: error: the simulator") and err.count("\n") == 1


@pytest.mark.skipif(
    not importlib.util.find_spec("escooter.sim"), reason="escooter/sim.py is not written yet"
)
def test_real_run_in_a_subprocess(tmp_path: Path) -> None:
    out_dir = tmp_path / "tmp"
    path = [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    proc = subprocess.run(
        [sys.executable, "-m", "escooter", "sim", "--scenario", "balance", "--duration", "1"]
        + ["--out", str(out_dir), "--json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    m = json.loads(proc.stdout)
    assert m["scenario"] == "balance" and m["requested_duration_s"] == 1.0
    assert m["rows"] > 0
    for name in ("trajectory.csv", "metrics.json", *FIGURES):
        assert (out_dir / name).exists(), name


def test_no_progress_line_when_stderr_is_not_a_terminal(
    fake_sim: FakeSim, tmp_path: Path, capsys
) -> None:
    status, _, err = run(capsys, "sim", "--duration", "2", "--out", str(tmp_path), "--json")
    assert status == 0 and fake_sim.progress is None and err == ""


def test_progress_line_redraws_one_line_and_clears_it() -> None:
    stream = io.StringIO()
    line = ProgressLine(stream, duration_s=10.0, after_s=0.0)
    line(2.5)
    line(2.6)  # within 0.1 s of the last draw: skipped
    line.close()
    text = stream.getvalue()
    assert "\n" not in text
    assert text.count("t =   2.50 / 10.00 s") == 1 and "2.60" not in text
    assert text.endswith("\r\033[K")
    quiet = io.StringIO()
    short = ProgressLine(quiet, duration_s=1.0, after_s=60.0)
    short(0.5)  # a run that has not yet taken a minute stays silent
    short.close()
    assert quiet.getvalue() == ""


# --- exit statuses --------------------------------------------------------------------------


def test_the_exit_statuses_keep_their_order() -> None:
    from escooter.exit_codes import (
        EXIT_ENDED_EARLY,
        EXIT_FAILURE,
        EXIT_FELL,
        EXIT_OK,
        EXIT_SAFETY_STOP,
        EXIT_TERMINATED,
        EXIT_USAGE,
        TABLE,
        ride_status,
    )

    assert ride_status() == EXIT_OK
    assert ride_status(ended_early=True) == EXIT_ENDED_EARLY
    assert ride_status(safety_stop=True, ended_early=True) == EXIT_SAFETY_STOP
    assert ride_status(EXIT_FAILURE, safety_stop=True, ended_early=True) == EXIT_FAILURE
    assert ride_status(EXIT_TERMINATED, ended_early=True) == EXIT_TERMINATED
    assert ride_status(EXIT_FAILURE, fell=True, safety_stop=True) == EXIT_FELL
    assert ride_status(EXIT_USAGE, fell=True) == EXIT_USAGE
    assert len({code for code, _ in TABLE}) == len(TABLE)  # one meaning each


def test_a_safety_stop_is_a_fault_never_cleared() -> None:
    from escooter.recorder import latched_faults

    stall = [(1.0, "EMCY_WHEEL_L", "TORQUE_CMD_TIMEOUT"), (1.1, "EMCY_WHEEL_L", "NO_ERROR")]
    assert latched_faults(stall) == {}  # the ride went on
    assert latched_faults([(2.0, "EMCY_MASTER_B", "TAKEOVER")]) == {}  # so it does here
    # A board's report of an attack it refused stops nothing, and clears nothing either.
    refused = [(2.0, "EMCY_WHEEL_L", "NMT_REFUSED"), (2.1, "EMCY_MASTER", "INTRUSION")]
    assert latched_faults(refused) == {}
    tilt = [(1.0, "EMCY_MASTER", "TILT_CUTOFF"), *refused]
    assert latched_faults(tilt) == {"EMCY_MASTER": "TILT_CUTOFF"}
    lost = [*stall, (3.0, "EMCY_WHEEL_R", "HEARTBEAT_LOST")]
    assert latched_faults(lost) == {"EMCY_WHEEL_R": "HEARTBEAT_LOST"}
    # A fuzzer's frame on an EMCY ID: a code the DBC does not define is no board's word.
    from escooter.recorder import UNDECODABLE, Recorder

    emcy = can_db.load_vehicle().get_message_by_name("EMCY_HMI")
    garbage = can.Message(arbitration_id=emcy.frame_id, data=bytes.fromhex("4f93231005a70000"))
    assert Recorder._emergency_code(emcy, garbage) == UNDECODABLE
    real = can.Message(arbitration_id=emcy.frame_id, data=bytes.fromhex("5082010000000000"))
    assert Recorder._emergency_code(emcy, real) == "TORQUE_CMD_TIMEOUT"
    assert latched_faults([*stall, (4.0, "EMCY_HMI", UNDECODABLE)]) == {}


@pytest.mark.parametrize(
    ("launch_status", "metrics", "status", "says"),
    [
        (0, {"fell": False, "ended_early": False}, 0, None),
        (0, {"fell": True, "ended_early": True, "max_tilt_deg": 44.2}, 3, "fell"),
        (0, {"fell": False, "latched_faults": {"EMCY_WHEEL_L": "HEARTBEAT_LOST"}}, 4, "WHEEL_L"),
        (0, {"fell": False, "ended_early": True, "duration_s": 2.5}, 5, "ended early"),
        (143, {"fell": False, "ended_early": True}, 143, None),
        (1, {"fell": True, "ended_early": True}, 3, "fell"),
        (1, {}, 1, None),  # the plant wrote no metrics: the failure says it all
    ],
)
def test_escooter_run_exits_with_the_ride_verdict(
    launch_status: int,
    metrics: dict,
    status: int,
    says: str | None,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys,
) -> None:
    from escooter import launch

    def fake_launch(config):
        run_metrics = {
            "mode": "lockstep",
            "nodes": {},
            "lost_frames": 0,
            "bad_frames": 0,
            "repeated_frames": 0,
            "deadline_misses": 0,
            "bus_bitrate": 1_000_000,
            **metrics,
        }
        error = None if launch_status == 0 else "what the launcher saw"
        return launch.LaunchResult(launch_status, run_metrics, {}, error)

    monkeypatch.setattr(launch, "launch", fake_launch)
    argv = ["run", "--log-dir", str(tmp_path), "--no-auth", "--json"]
    argv += ["--vehicle", "loopback:239.74.67.1,port=1", "--io", "loopback:239.74.67.2,port=2"]
    got, out, err = run(capsys, *argv)
    assert got == status, err
    verdicts = [line for line in err.splitlines() if "(exit " in line]
    if says is None:
        assert verdicts == []
    else:
        assert len(verdicts) == 1 and says in verdicts[0] and f"exit {status}" in verdicts[0]
