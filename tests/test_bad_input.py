"""Malformed input through the real command line: every case exits 2 with one line on stderr
that names the field (argparse's own usage message is allowed its usage line), and never a
traceback; nothing is started first. Then a full disk under the recorder: the ride stops,
says so, and what was recorded stays readable.

The cases run in-process (`escooter.cli.main`), a few also as `python -m escooter`.
"""

from __future__ import annotations

import errno
import io
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from escooter import cli
from escooter.exit_codes import EXIT_USAGE
from plant.scenario_ranges import RANGES

ROOT = Path(__file__).resolve().parents[1]

# --- scenario files: every numeric field past each end of its range -------------------------


def _toml_value(value: float | int) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)


def _document(key: str, value: float | int) -> str:
    """A scenario file that sets field `key` (RANGES' dotted name) to `value`, the rest
    valid."""
    v = _toml_value(value)
    section, _, name = key.rpartition(".")
    if not section:
        return f"{name} = {v}\n"
    if section in ("vehicle", "controller"):
        return f"[{section}]\n{name} = {v}\n"
    if section == "push":
        return f"[[push]]\n{name} = {v}\n"
    other = {"speed": "mps", "steer": "yaw_rate_dps"}[section]
    fields = {"at_s": "0.0", other: "0.0", name: v}
    return f"[[{section}]]\n" + "".join(f"{k} = {x}\n" for k, x in fields.items())


def _out_of_range(key: str) -> list[tuple[str, float | int]]:
    r = RANGES[key]
    integer = key in ("seed", "controller.delay_periods", "controller.tuned_delay_periods")
    above = int(r.high) + 1 if integer else r.high * 10.0 + 1.0
    below = (int(r.low) - 1) if integer else (r.low if r.low_open else r.low - 1.0)
    cases = [("above", above), ("below", below)]
    if not integer:
        cases += [("nan", math.nan), ("huge", 1e300)]
    return cases


FIELD_CASES = [
    pytest.param(_document(key, value), key.rpartition(".")[2], id=f"{key}-{label}")
    for key in RANGES
    for label, value in _out_of_range(key)
]

# Malformed documents that are not one number out of range: (file text, what the line names).
DOCUMENT_CASES = [
    pytest.param("duration_s = = 5\n", "not valid TOML", id="toml-syntax"),
    pytest.param("duraton_s = 5.0\n", "duraton_s", id="unknown-key"),
    pytest.param("[vehicle]\nrider_mas_kg = 70\n", "rider_mas_kg", id="unknown-vehicle-key"),
    pytest.param('[vehicle]\nrider_mass_kg = "heavy"\n', "rider_mass_kg", id="vehicle-text"),
    pytest.param("vehicle = 3\n", "vehicle", id="vehicle-not-a-table"),
    pytest.param('duration_s = "5"\n', "duration_s", id="duration-text"),
    pytest.param("seed = 1.5\n", "seed", id="seed-float"),
    pytest.param('model = "exact"\n', "model", id="model-unknown"),
    pytest.param('[controller]\nkind = "mpc"\n', "kind", id="controller-unknown"),
    pytest.param("[controller]\ndelay_periods = 1.5\n", "delay_periods", id="delay-float"),
    pytest.param('noise = "yes"\n', "noise", id="noise-text"),
    pytest.param('name = ""\n', "name", id="name-empty"),
    pytest.param("[push]\nat_s = 1.0\n", "[[push]]", id="push-single-brackets"),
    pytest.param("[[push]]\nheight_m = 0.1\n", "axle", id="push-below-axle"),
    pytest.param("[[push]]\nforce = 3\n", "force", id="push-unknown-key"),
    pytest.param(
        "[[push]]\nat_s = 1.0\nduration_s = 1.0\n[[push]]\nat_s = 1.5\n", "overlap", id="overlap"
    ),
    pytest.param(
        "[[speed]]\nat_s = 1.0\nmps = 0.0\n[[speed]]\nat_s = 1.0\nmps = 1.0\n",
        "at_s",
        id="speed-times-not-increasing",
    ),
    pytest.param("[[speed]]\nat_s = 1.0\n", "mps", id="speed-missing-value"),
    pytest.param("speed = []\n", "[[speed]]", id="speed-empty"),
    pytest.param(
        "duration_s = 600.0\n[controller]\nrate_hz = 1000\n", "rate_hz", id="too-many-periods"
    ),
]


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_line(status: int, err: str, names: str, usage: bool = False) -> None:
    assert "Traceback" not in err, err
    assert status == EXIT_USAGE, (status, err)
    lines = err.strip().splitlines()
    if usage:  # argparse: its usage line(s), then `escooter ...: error: ...`
        assert "error:" in lines[-1] and names in lines[-1], err
        return
    assert len(lines) == 1, err
    assert lines[0].startswith("escooter: error: "), err
    assert names in lines[0], err


@pytest.fixture
def scenario_file(tmp_path: Path) -> Callable[[str], str]:
    def write(text: str) -> str:
        path = tmp_path / "bad.toml"
        path.write_text(text, encoding="utf-8")
        return str(path)

    return write


@pytest.mark.parametrize(("text", "names"), FIELD_CASES + DOCUMENT_CASES)
def test_a_bad_scenario_file_is_one_line(
    text: str, names: str, scenario_file, tmp_path: Path, capsys
) -> None:
    out_dir = tmp_path / "out"
    status, out, err = run_cli(
        capsys, "sim", "--scenario", scenario_file(text), "--out", str(out_dir)
    )
    assert_one_line(status, err, names)
    assert out == "" and not out_dir.exists()  # nothing ran, nothing written


@pytest.mark.parametrize(
    "command",
    [
        ["run", "--log-dir", "{tmp}/run"],
        ["node", "master", "--log-dir", "{tmp}/node"],
    ],
)
def test_the_multi_process_commands_check_the_scenario_before_starting(
    command: list[str], scenario_file, tmp_path: Path, capsys
) -> None:
    path = scenario_file("[vehicle]\nrider_mass_kg = 1e300\n")
    argv = [a.format(tmp=tmp_path) for a in command] + ["--scenario", path]
    status, _, err = run_cli(capsys, *argv)
    assert_one_line(status, err, "rider_mass_kg")


# --- options --------------------------------------------------------------------------------

# (argv with {tmp} and {file} placeholders, what the line names, whether argparse reports it)
OPTION_CASES = [
    (["sim", "--duration", "-1"], "--duration", False),
    (["sim", "--duration", "nan"], "--duration", False),
    (["sim", "--duration", "1e12"], "--duration", False),
    (["sim", "--duration", "five"], "--duration", True),
    (["sim", "--seed", "-1"], "--seed", False),
    (["sim", "--seed", "4294967296"], "--seed", False),
    (["sim", "--seed", "x"], "--seed", True),
    (["sim", "--scenario", "bogus"], "bogus", False),
    (["sim", "--scenario", "{tmp}/missing.toml"], "missing.toml", False),
    (["sim", "--scenario", "{tmp}"], "", False),  # a directory: one line, whatever it says
    (["sim", "--model", "exact"], "--model", True),
    (["sim", "--out", "{file}"], "--out", False),
    (["sim", "--out", "{file}/sub"], "--out", False),
    (["sim", "--out", "/proc/escooter-out"], "--out", False),
    (["run", "--log-dir", "{file}"], "--log-dir", False),
    (["run", "--log-dir", "/proc/escooter-logs"], "--log-dir", False),
    (["run", "--log-dir", "{tmp}/r", "--vehicle", "socketcan:@@"], "--vehicle", False),
    (["run", "--log-dir", "{tmp}/r", "--io", "loopback@fast"], "--io", False),
    (["run", "--log-dir", "{tmp}/r", "--vehicle", ""], "--vehicle", False),
    (["run", "--log-dir", "{tmp}/r", "--nodes", "master,bogus"], "bogus", False),
    (["run", "--log-dir", "{tmp}/r", "--mode", "fast"], "--mode", True),
    (["run", "--log-dir", "{tmp}/r", "--duration", "0"], "--duration", False),
    (["node", "plant", "--log-dir", "{file}"], "--log-dir", False),
    (["node", "plant", "--log-dir", "/proc/escooter-node"], "--log-dir", False),
    (["node", "wheel"], "--side", False),
    (["node", "master", "--side", "left"], "--side", False),
    (["node", "master", "--bus-grace", "-1"], "--bus-grace", False),
    (["node", "master", "--bus-grace", "inf"], "--bus-grace", False),
    (["node", "master", "--vehicle", "socketcan:@@"], "--vehicle", False),
    (["node", "robot"], "kind", True),
    (["bridge", "socketcan:@@", "loopback"], "SPEC", False),
    (["bridge", "loopback", "socketcan:can0@-5"], "SPEC", False),
    (["bridge", "loopback", "loopback", "--duration", "-1"], "--duration", False),
    (["sweep", "{tmp}/missing.toml"], "missing.toml", False),
    (["sweep", "{sweep}", "--workers", "0"], "--workers", True),
    (["sweep", "{sweep}", "--rerun", "999"], "999", False),
    (["sweep", "{sweep}", "--out", "{file}"], "--out", False),
    (["sweep", "{sweep}", "--seed", "-1"], "seed", False),
]


@pytest.mark.parametrize(
    ("argv", "names", "usage"), OPTION_CASES, ids=[" ".join(c[0]) for c in OPTION_CASES]
)
def test_a_bad_option_is_one_line(
    argv: list[str], names: str, usage: bool, tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.chdir(ROOT)
    a_file = tmp_path / "a-file"
    a_file.write_text("not a directory")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('name = "s"\nbase = "push"\n[grid]\n"controller.kind" = ["paper", "pid"]\n')
    argv = [a.format(tmp=tmp_path, file=a_file, sweep=sweep) for a in argv]
    started = time.monotonic()
    status, _, err = run_cli(capsys, *argv)
    assert_one_line(status, err, names, usage=usage)
    assert time.monotonic() - started < 10.0  # refused up front, not after a run


def test_the_inputs_tried_are_many() -> None:
    """The count the report gives (issue 12 tried 69 and found 28 mishandled)."""
    count = len(FIELD_CASES) + len(DOCUMENT_CASES) + len(OPTION_CASES) + 2 + 2
    assert count >= 69, count


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["sim", "--scenario", "{file}"], "rider_mass_kg"),
        (["run", "--log-dir", "/proc/escooter-logs"], "--log-dir"),
    ],
)
def test_as_a_process_too(argv: list[str], names: str, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nrider_mass_kg = 1e300\n")
    argv = [a.format(tmp=tmp_path, file=bad) for a in argv]
    result = subprocess.run(
        [sys.executable, "-m", "escooter", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert_one_line(result.returncode, result.stderr, names)


# --- a full disk under the recorder ---------------------------------------------------------


class FillingDisk(io.RawIOBase):
    """A log file on a disk with `room` bytes left: the write that does not fit raises
    ENOSPC, as write(2) does once a disk is full (a partial write first, like the kernel)."""

    def __init__(self, path: Path, room: int) -> None:
        self._file = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()
        self.room = room

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = self._file.write(bytes(data[: self.room]))
        self.room -= n
        return n

    def truncate(self, size: int | None = None) -> int:
        return self._file.truncate(size)

    def close(self) -> None:
        self._file.close()
        super().close()


@pytest.fixture
def loopback_specs() -> dict:
    from firmware.boards.base import IO, VEHICLE
    from firmware.runtime.bus import parse_spec
    from firmware.runtime.loopback import free_ports

    vehicle_port, io_port = free_ports(2)
    return {
        VEHICLE: parse_spec(f"loopback:239.74.67.1,port={vehicle_port}"),
        IO: parse_spec(f"loopback:239.74.67.2,port={io_port}"),
    }


def test_a_full_disk_stops_the_recording_and_keeps_the_log_readable(
    tmp_path: Path, loopback_specs: dict
) -> None:
    from escooter.recorder import Recorder
    from firmware.boards.base import VEHICLE
    from firmware.runtime.bus import open_bus

    told: list[object] = []
    room = 3000  # ~80 candump lines
    recorder = Recorder(
        loopback_specs,
        tmp_path,
        opener=lambda path: FillingDisk(path, room),
        on_failure=told.append,
    )
    recorder.start()
    sender = open_bus(loopback_specs[VEHICLE], VEHICLE)
    try:
        time.sleep(0.1)
        for counter in range(400):
            sender.send(
                can.Message(
                    arbitration_id=0x110, data=bytes([counter % 256] * 8), is_extended_id=False
                )
            )
            if counter % 20 == 0:
                time.sleep(0.01)  # several batches, the failure in one of them
        end = time.monotonic() + 5.0
        while not told and time.monotonic() < end:
            time.sleep(0.02)
    finally:
        sender.shutdown()
        recorder.close()  # never raises for the disk
    failure = recorder.failure
    assert told == [failure] and failure is not None and failure.disk_full
    assert failure.path == tmp_path / "vehicle.log"
    assert "the disk is full" in str(failure) and "readable" in str(failure)
    log_path = tmp_path / "vehicle.log"
    text = log_path.read_text()
    assert text.endswith("\n") and len(text) <= room  # cut back to whole lines
    frames = list(can.CanutilsLogReader(log_path))
    assert len(frames) == failure.kept_frames > 0
    # Every kept frame is whole and in order.
    assert [f.data[0] for f in frames] == list(range(len(frames)))
    assert all(len(f.data) == 8 for f in frames)


@pytest.mark.slow
def test_a_full_disk_mid_run_stops_the_ride_and_says_so(
    tmp_path: Path, loopback_specs: dict, monkeypatch, capsys
) -> None:
    """`escooter run` in lock-step, its recorder's disk full after ~60 kB: every node is
    stopped (a clean stop: each writes its report), the run exits 1 with one line saying
    the disk is full, and both logs read back whole."""
    import functools

    from escooter import launch
    from escooter.exit_codes import EXIT_FAILURE
    from firmware.boards.base import IO, VEHICLE

    full_at: list[float] = []

    class Disk(FillingDisk):
        def write(self, data) -> int:
            try:
                return super().write(data)
            except OSError:
                full_at.append(time.monotonic())
                raise

    opener = functools.partial(Disk, room=60_000)
    monkeypatch.setattr(launch, "Recorder", functools.partial(launch.Recorder, opener=opener))
    argv = ["run", "--log-dir", str(tmp_path), "--duration", "20", "--json"]
    argv += ["--vehicle", str(loopback_specs[VEHICLE]), "--io", str(loopback_specs[IO])]
    status = cli.main(argv)
    returned = time.monotonic()
    out, err = capsys.readouterr()
    assert status == EXIT_FAILURE, err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "the disk is full" in lines[0] and "stopped the ride" in lines[0]
    assert full_at, "the disk never filled"
    # From the failed write to every node stopped and reaped (and the recorder closed).
    reaction_s = returned - full_at[0]
    assert reaction_s < 6.0, reaction_s
    print(f"full disk: stopped {reaction_s:.2f} s after the failed write")  # for the report
    plant = json.loads((tmp_path / "plant.json").read_text())
    assert plant["finished"] is False  # cut short, and it still wrote what it had
    for name in ("master", "wheel_left", "wheel_right", "hmi"):
        assert json.loads((tmp_path / f"{name}.json").read_text())["node"] == name
    for role in (VEHICLE, IO):
        frames = list(can.CanutilsLogReader(tmp_path / f"{role}.log"))
        assert frames, role


def test_a_node_that_cannot_write_its_results_says_so_in_one_line(tmp_path: Path) -> None:
    from escooter.node_io import NodeError, write_json

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with pytest.raises(NodeError, match=r"cannot write .*plant\.json: .*--log-dir") as caught:
        write_json(blocker / "plant.json", {"node": "plant"})
    assert "\n" not in str(caught.value)
