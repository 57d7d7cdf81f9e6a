"""`escooter sweep`: the sweep file's checks, seeding, the same rows in this process, on a
local pool and on a Dask cluster (on 127.0.0.1), a row rerun alone with `escooter sim`, and a
sweep killed mid-way that resumes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from escooter import cli
from escooter.exit_codes import EXIT_FELL, EXIT_OK
from escooter.sweep.document import scenario_to_document, set_field
from escooter.sweep.results import PARAM_PREFIX, cell, read_rows
from escooter.sweep.spec import load_sweep
from plant.scenario import BUILTIN_NAMES, builtin, from_dict

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "scripts" / "sweeps"

# Four runs of 0.3 s: two laws, each meeting the same two random riders and pushes.
TINY = """
name = "tiny"
base = "push"
seed = 11
[set]
duration_s = 0.3
"push.0.at_s" = 0.1
"push.0.duration_s" = 0.1
[grid]
"controller.kind" = ["paper", "robust"]
[monte_carlo]
runs = 2
"vehicle.rider_mass_kg" = { uniform = [50.0, 80.0] }
"push.0.force_n" = { uniform = [200.0, 3000.0] }
"""
TINY_RUNS = 4


def sweep(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = cli.main(["sweep", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The tiny sweep run in this process: (sweep file, output directory)."""
    root = tmp_path_factory.mktemp("sweep")
    file = write(root, TINY, "tiny.toml")
    out = root / "serial"
    assert cli.main(["sweep", str(file), "--workers", "1", "--out", str(out)]) == 0
    return file, out


# --- the file --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ('base = "push"\n[grid]\n"vehicle.rider_mas_kg" = [40, 70]\n', ["rider_mas_kg", "allowed"]),
        ('base = "push"\n[grid]\n', ["[grid] is empty"]),
        ('base = "push"\n[grid]\n"vehicle.rider_mass_kg" = []\n', ["rider_mass_kg", "empty list"]),
        ('base = "push"\n[grid]\n"vehicle.rider_mass_kg" = 70\n', ["must be a list", "[set]"]),
        (
            'base = "push"\n[monte_carlo]\nruns = 5\n"push.0.force_n" = { uniform = [900, 100] }\n',
            ["push.0.force_n", "swap them"],
        ),
        (
            'base = "push"\n[monte_carlo]\nruns = 5\n'
            '"vehicle.rider_mass_kg" = { uniform = [-5, 60] }',
            ["rider_mass_kg", "-5"],
        ),
        ('base = "push"\n[monte_carlo]\n"push.0.force_n" = { uniform = [0, 1] }\n', ["runs = N"]),
        ('base = "push"\n[grid]\n"controller.kind" = ["robust", "pd-fuzzy"]\n', ["pd-fuzzy"]),
        ('base = "push"\n[grid]\n"push.3.force_n" = [1.0]\n', ["push.3", "at most 1"]),
        ('base = "nowhere"\n', ["unknown scenario", "nowhere"]),
        ('base = "push"\nruns = 3\n', ["unknown key 'runs'", "allowed"]),
        ('base = "push"\n[grid\n', ["not valid TOML"]),
    ],
)
def test_a_bad_sweep_file_is_one_line_and_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needles: list[str]
) -> None:
    status, out, err = sweep(capsys, str(write(tmp_path, text)), "--out", str(tmp_path / "o"))
    assert status == 2, err
    assert out == ""
    lines = [line for line in err.splitlines() if line.startswith("escooter: error:")]
    assert len(lines) == 1 and len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert not (tmp_path / "o").exists()


def test_a_row_that_breaks_the_scenario_names_the_run(tmp_path: Path, capsys) -> None:
    # Each value is valid alone on the base; together (run 2) the two pushes overlap.
    text = 'base = "push"\n[grid]\n"push.0.at_s" = [1.0, 2.9]\n"push.1.at_s" = [3.0, 5.0]\n'
    status, _, err = sweep(capsys, str(write(tmp_path, text)))
    assert status == 2
    assert "run 2 (push.0.at_s = 2.9, push.1.at_s = 3.0)" in err and "overlap" in err, err


def test_every_built_in_reads_back_from_its_document() -> None:
    for name in BUILTIN_NAMES:
        s = builtin(name)
        assert from_dict(scenario_to_document(s), name=name) == s, name


def test_a_push_index_one_past_the_end_adds_a_push_with_the_default_fields() -> None:
    doc = scenario_to_document(builtin("balance"))
    set_field(doc, "push.0.force_n", 500.0)
    s = from_dict(doc, name="x")
    assert len(s.pushes) == 1 and s.pushes[0].force_n == 500.0
    assert s.pushes[0].height_m == builtin("push").pushes[0].height_m


def test_runs_depend_only_on_the_seed_and_their_index(tmp_path: Path) -> None:
    spec = load_sweep(write(tmp_path, TINY))
    longer = load_sweep(write(tmp_path, TINY.replace("runs = 2", "runs = 5"), "longer.toml"))
    assert spec.total == TINY_RUNS and longer.total == 10
    assert [spec.run(i) for i in range(4)] == [longer.run(i) for i in range(4)]
    runs = [spec.run(i) for i in range(4)]
    # One sample meets both laws with the same rider, push and noise seed; samples differ.
    assert [r.fields["controller.kind"] for r in runs] == ["paper", "robust"] * 2
    for a, b in (runs[0:2], runs[2:4]):
        assert a.seed == b.seed and a.fields["push.0.force_n"] == b.fields["push.0.force_n"]
    assert runs[0].seed != runs[2].seed
    assert runs[0].fields["vehicle.rider_mass_kg"] != runs[2].fields["vehicle.rider_mass_kg"]
    other = load_sweep(write(tmp_path, TINY), seed=12)
    assert other.run(0) != spec.run(0) and other.sweep_id != spec.sweep_id


def test_the_shipped_sweeps_are_valid() -> None:
    small = load_sweep(SWEEPS / "small.toml")
    assert small.total >= 4
    mc = load_sweep(SWEEPS / "monte-carlo.toml")
    assert mc.total >= 1000
    assert {"vehicle.rider_mass_kg", "vehicle.body_cog_height_m"} <= set(mc.monte_carlo)


# --- running -----------------------------------------------------------------------------------


def test_a_sweep_writes_a_row_per_run_a_summary_and_figures(reference) -> None:
    file, out = reference
    rows = read_rows(out / "results.csv")
    assert [r["index"] for r in rows] == list(range(TINY_RUNS))
    spec = load_sweep(file)
    for row in rows:
        run = spec.run(row["index"])
        assert row["error"] is None
        assert row["controller"] == row[PARAM_PREFIX + "controller.kind"]
        assert row["rider_mass_kg"] == run.fields["vehicle.rider_mass_kg"]
        assert row["seed"] == run.seed
        assert row["push_impulse_ns"] == pytest.approx(run.fields["push.0.force_n"] * 0.1)
        assert isinstance(row["max_tilt_deg"], float) and isinstance(row["fell"], bool)
    summary = read_rows(out / "summary.csv")
    assert [s["controller"] for s in summary] == ["paper", "robust"]
    for s in summary:
        group = [r for r in rows if r["controller"] == s["controller"]]
        assert s["runs"] == len(group)
        assert s["survival_rate"] == sum(not r["fell"] for r in group) / len(group)
    for png in ("survival_map.png", "metrics.png"):
        assert (out / png).stat().st_size > 10_000


def test_a_row_rerun_alone_with_escooter_sim_gives_its_metrics(
    reference, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file, out = reference
    index = 3
    status, printed, _ = sweep(capsys, str(file), "--out", str(out), "--rerun", str(index))
    assert status == 0
    command = printed.split()
    assert command[:3] == ["escooter", "sim", "--scenario"]
    status = cli.main([*command[1:], "--json", "--out", str(tmp_path / "sim")])
    metrics = json.loads(capsys.readouterr().out)
    row = next(r for r in read_rows(out / "results.csv") if r["index"] == index)
    assert status == (EXIT_FELL if row["fell"] else EXIT_OK)  # the row's verdict, as a status
    # Byte for byte as results.csv wrote them: the same floats, not close ones.
    assert {k: cell(v) for k, v in metrics.items()} == {k: cell(row[k]) for k in metrics}


def test_a_local_pool_writes_the_same_file(reference, tmp_path: Path) -> None:
    file, out = reference
    assert cli.main(["sweep", str(file), "--workers", "2", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def listening_hosts() -> set[str]:
    """Where this process and its children (the cluster's) accept connections."""
    import psutil  # a dependency of distributed

    me = psutil.Process()
    pids = {me.pid, *(p.pid for p in me.children(recursive=True))}
    return {
        c.laddr.ip
        for c in psutil.net_connections(kind="inet")
        if c.status == psutil.CONN_LISTEN and c.pid in pids
    }


def test_a_dask_cluster_on_loopback_writes_the_same_file(reference, tmp_path: Path) -> None:
    from distributed import LocalCluster

    file, out = reference
    with LocalCluster(
        host="127.0.0.1",
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
    ) as cluster:
        addresses = [cluster.scheduler_address, *cluster.scheduler_info["workers"]]
        assert all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        hosts = listening_hosts()
        assert hosts == {"127.0.0.1"}, hosts
        argv = ["sweep", str(file), "--dask", cluster.scheduler_address, "--out", str(tmp_path)]
        assert cli.main(argv) == 0
    assert (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def test_a_killed_sweep_resumes_where_it_stopped(
    reference, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file, out = reference
    results = tmp_path / "results.csv"
    child = subprocess.Popen(
        [sys.executable, "-m", "escooter", "sweep", str(file), "--workers", "1"]
        + ["--out", str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and child.poll() is None:
            if results.exists() and len(results.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    done = len(results.read_text().splitlines()) - 1
    assert 1 <= done < TINY_RUNS, f"{done} rows when killed"
    # A kill in the middle of a write leaves half a line: it is dropped, that run run again.
    with results.open("a") as f:
        f.write(results.read_text().splitlines()[1][:40])
    status, printed, _ = sweep(capsys, str(file), "--workers", "1", "--out", str(tmp_path))
    assert status == 0
    assert f"{done} of {TINY_RUNS} runs were already done" in printed
    assert f": {TINY_RUNS - done} runs in" in printed
    assert results.read_bytes() == (out / "results.csv").read_bytes()


def test_another_sweep_in_the_same_directory_is_refused(reference, capsys) -> None:
    file, out = reference
    status, _, err = sweep(capsys, str(file), "--seed", "99", "--out", str(out))
    assert status == 2
    assert "another sweep" in err and "--out" in err and len(err.splitlines()) == 1, err
