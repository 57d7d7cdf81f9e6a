"""Scenarios: built-ins, profiles, pushes, and the TOML reader's acceptance and errors."""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import pytest

from escooter import cli
from escooter.sim import run_scenario
from plant.metrics import compute_metrics
from plant.params import VehicleParams
from plant.scenario import (
    BUILTIN_NAMES,
    ControllerSpec,
    Profile,
    Push,
    Scenario,
    ScenarioError,
    builtin,
    from_dict,
    load,
    with_overrides,
)
from plant.scenario_ranges import RANGES

EXAMPLE = Path(__file__).resolve().parents[1] / "scripts" / "scenarios" / "example.toml"
DEG = math.pi / 180.0


def write(tmp_path: Path, text: str, name: str = "s.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# --- Profile ---------------------------------------------------------------------------------


def test_profile_interpolates_and_holds_its_ends() -> None:
    p = Profile(((1.0, 2.0), (3.0, 6.0), (4.0, 6.0)))
    assert p.at(-5.0) == 2.0  # before the first point: the first value
    assert p.at(1.0) == 2.0
    assert p.at(2.0) == pytest.approx(4.0)
    assert p.at(2.5) == pytest.approx(5.0)
    assert p.at(3.5) == pytest.approx(6.0)
    assert p.at(100.0) == 6.0  # after the last: the last value


def test_profile_single_point_is_constant() -> None:
    p = Profile.constant(1.5)
    assert [p.at(t) for t in (-1.0, 0.0, 7.0)] == [1.5, 1.5, 1.5]


@pytest.mark.parametrize(
    "points", [((0.0, 0.0), (0.0, 1.0)), ((1.0, 0.0), (0.5, 1.0)), (), ((0.0, math.nan),)]
)
def test_profile_rejects_bad_points(points: tuple) -> None:
    with pytest.raises(ScenarioError):
        Profile(points)


# --- Push and Scenario -----------------------------------------------------------------------


def test_push_at_is_the_force_only_inside_its_interval() -> None:
    s = with_overrides(builtin("push"), duration_s=5.0)
    (p,) = s.pushes
    assert s.push_at(p.at_s - 1e-9) == (0.0, 0.0)
    assert s.push_at(p.at_s) == (p.force_n, p.height_m)
    assert s.push_at(p.at_s + p.duration_s / 2) == (p.force_n, p.height_m)
    assert s.push_at(p.at_s + p.duration_s) == (0.0, 0.0)  # half-open interval


def test_overlapping_pushes_are_rejected() -> None:
    base = builtin("balance")
    a = Push(at_s=1.0, force_n=100.0, duration_s=0.5, height_m=1.0)
    b = Push(at_s=1.2, force_n=-50.0, duration_s=0.1, height_m=0.5)
    with pytest.raises(ScenarioError, match="overlap"):
        Scenario(**{**base.__dict__, "pushes": (a, b)})


def test_pushes_are_kept_in_time_order() -> None:
    base = builtin("balance")
    late = Push(at_s=3.0, force_n=100.0, duration_s=0.1, height_m=1.0)
    early = Push(at_s=1.0, force_n=-100.0, duration_s=0.1, height_m=1.0)
    s = Scenario(**{**base.__dict__, "pushes": (late, early)})
    assert s.pushes == (early, late)
    assert s.push_at(1.05) == (-100.0, 1.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"at_s": -1.0},
        {"duration_s": 0.0},
        {"height_m": -0.1},
        {"force_n": math.inf},
        {"force_n": "300"},
    ],
)
def test_push_rejects_bad_values(kwargs: dict) -> None:
    good = {"at_s": 1.0, "force_n": 10.0, "duration_s": 0.1, "height_m": 1.0}
    with pytest.raises(ScenarioError, match=next(iter(kwargs))):
        Push(**(good | kwargs))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "mpc"}, "kind"),
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"rate_hz": 20.0}, "rate_hz"),
        ({"rate_hz": 5000.0}, "rate_hz"),
        ({"rate_hz": float("nan")}, "rate_hz"),
        ({"delay_periods": -1}, "delay_periods"),
        ({"delay_periods": 1.5}, "delay_periods"),
    ],
)
def test_controller_spec_rejects_bad_values(kwargs: dict, field: str) -> None:
    with pytest.raises(ScenarioError, match=field):
        ControllerSpec(**kwargs)


# --- built-ins -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_builtins_share_the_defaults(name: str) -> None:
    s = builtin(name)
    assert s.name == name
    assert s.model == "rigorous"
    assert s.controller == ControllerSpec("robust", 200.0, 1)
    assert s.vehicle.rider_mass_kg == 70.0
    assert s.vehicle.body_cog_height_m == 0.85
    assert s.seed == 1
    assert load(name) == s


def test_balance_starts_tilted_and_stands_still() -> None:
    s = builtin("balance")
    assert (s.duration_s, s.initial_tilt_deg, s.pushes) == (8.0, 3.0, ())
    assert all(s.speed.at(t) == 0.0 and s.steer.at(t) == 0.0 for t in (0.0, 4.0, 8.0))


def test_push_is_300_n_for_0_2_s_at_1_m_at_2_s() -> None:
    s = builtin("push")
    assert s.duration_s == 5.0
    assert s.pushes == (Push(at_s=2.0, force_n=300.0, duration_s=0.2, height_m=1.0),)
    assert s.initial_tilt_deg == 0.0


def test_ride_profile_follows_its_plan() -> None:
    s = builtin("ride")
    assert s.duration_s == 35.0
    assert s.pushes == ()
    v = s.speed.at
    # stand, ramp to 2 m/s by 5 s, hold to 9 s, to 0 by 12 s, hold to 13 s
    assert (v(0.5), v(1.0), v(3.0), v(5.0), v(9.0), v(12.0), v(13.0)) == pytest.approx(
        (0.0, 0.0, 1.0, 2.0, 2.0, 0.0, 0.0)
    )
    # backward: -1 m/s by 16 s, held to 18 s, back to 0 by 20 s, then 1 m/s forward by 23 s
    assert (v(16.0), v(18.0), v(20.0), v(23.0)) == pytest.approx((-1.0, -1.0, 0.0, 1.0))
    assert v(34.0) == pytest.approx(0.0) and v(35.0) == pytest.approx(0.0)
    r = s.steer.at
    assert r(23.9) == 0.0
    assert r(25.5) == pytest.approx(-30.0 * DEG)  # left turn: negative
    assert r(24.25) == pytest.approx(-15.0 * DEG)  # ramped, not stepped
    assert r(27.5) == pytest.approx(0.0)
    assert r(29.5) == pytest.approx(30.0 * DEG)  # right turn: positive
    assert r(32.0) == pytest.approx(0.0)
    assert v(25.5) == pytest.approx(1.0) and v(29.5) == pytest.approx(1.0)  # turns while moving


def test_paper_push_is_a_shove_at_shoulder_height_after_1_8_s() -> None:
    """Figure 10: still for 1.8 s, then the push; high enough above the centre of
    percussion (0.89 m above the ground) to tilt the body, not just move it."""
    s = builtin("paper-push")
    assert s.duration_s == 4.0
    assert s.pushes == (Push(at_s=1.8, force_n=1200.0, duration_s=0.1, height_m=1.5),)
    assert all(s.speed.at(t) == 0.0 and s.steer.at(t) == 0.0 for t in (0.0, 2.0, 4.0))


def test_paper_push_sways_by_a_few_degrees_and_returns() -> None:
    """On the closed loop: out of the ±0.5° band by a few degrees (the default push never
    leaves it), back inside well within a second, the wheels briefly at their limit."""
    s = builtin("paper-push")
    m = compute_metrics(run_scenario(s), s)
    assert not m["fell"]
    assert 1.5 < m["max_tilt_deg"] < 5.0
    assert m["settled"] and m["settle_time_s"] < 1.0
    assert m["peak_wheel_torque_nm"] == pytest.approx(m["torque_limit_nm"])


def test_unknown_builtin_names_the_choices() -> None:
    with pytest.raises(
        ScenarioError, match="unknown scenario 'bogus'.*balance, push, ride, paper-push"
    ):
        load("bogus")


# --- control rate ----------------------------------------------------------------------------


@pytest.mark.parametrize("rate_hz", [50, 150, 200, 300, 333.3, 1000])
def test_any_control_rate_in_range_loads(tmp_path: Path, rate_hz: float) -> None:
    s = load(write(tmp_path, f"[controller]\nrate_hz = {rate_hz}\n"))
    assert s.controller.rate_hz == rate_hz


def test_a_rate_out_of_range_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, "[controller]\nrate_hz = 5000\n")
    status = cli.main(["sim", "--scenario", path, "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert status == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "controller.rate_hz must be >= 50 and <= 1000 Hz, got 5000" in lines[0]
    assert "200 is the default" in lines[0]  # what to do about it
    assert not (tmp_path / "out").exists()


# --- overrides -------------------------------------------------------------------------------


def test_with_overrides_replaces_only_what_is_given() -> None:
    s = builtin("push")
    o = with_overrides(s, model="paper", controller_kind="paper", duration_s=1.5, seed=9)
    assert (o.model, o.controller.kind, o.duration_s, o.seed) == ("paper", "paper", 1.5, 9)
    assert o.controller.rate_hz == s.controller.rate_hz
    assert o.pushes == s.pushes
    assert with_overrides(s) == s


@pytest.mark.parametrize(
    "kwargs",
    [
        {"duration_s": 0.0},
        {"duration_s": -1.0},
        {"seed": -1},
        {"model": "x"},
        {"controller_kind": "x"},
    ],
)
def test_with_overrides_validates(kwargs: dict) -> None:
    with pytest.raises(ScenarioError):
        with_overrides(builtin("push"), **kwargs)


# --- TOML ------------------------------------------------------------------------------------


def test_example_file_loads_with_its_values() -> None:
    s = load(str(EXAMPLE))
    assert s.name == "example"
    assert (s.duration_s, s.seed, s.model) == (8.0, 7, "rigorous")
    assert s.controller == ControllerSpec("robust", 200.0, 1)
    assert s.vehicle == VehicleParams(rider_mass_kg=70.0, body_cog_height_m=0.85)
    assert s.pushes == (Push(2.0, 300.0, 0.2, 1.0),)
    assert s.speed.at(6.0) == pytest.approx(0.5)
    assert s.steer.at(6.0) == pytest.approx(20.0 * DEG)  # degrees in the file, rad/s inside


@pytest.mark.parametrize("path", sorted(EXAMPLE.parent.glob("*.toml")), ids=lambda p: p.name)
def test_every_scenario_file_loads(path: Path) -> None:
    s = load(str(path))
    assert s.name


def test_missing_keys_take_the_defaults(tmp_path: Path) -> None:
    s = load(write(tmp_path, "", name="empty.toml"))
    ref = builtin("push")
    assert s.name == "empty"  # the file's stem
    assert (s.duration_s, s.seed, s.model, s.controller, s.vehicle) == (
        ref.duration_s,
        ref.seed,
        ref.model,
        ref.controller,
        ref.vehicle,
    )
    assert s.pushes == ()  # no [[push]]: no push
    assert s.speed.at(3.0) == 0.0 and s.steer.at(3.0) == 0.0
    assert s.noise is True and s.initial_tilt_deg == 0.0


def test_push_fields_default_to_the_builtin_push() -> None:
    s = from_dict({"push": [{"at_s": 3.0}]}, name="x")
    (ref,) = builtin("push").pushes
    assert s.pushes == (Push(3.0, ref.force_n, ref.duration_s, ref.height_m),)


def test_extra_vehicle_fields_and_top_level_keys() -> None:
    s = from_dict(
        {
            "name": "heavy-platform",
            "initial_tilt_deg": -2,
            "noise": False,
            "vehicle": {"platform_mass_kg": 25, "track_m": 0.55},
            "controller": {"rate_hz": 500, "delay_periods": 2, "kind": "paper"},
        },
        name="ignored",
    )
    assert s.name == "heavy-platform"
    assert (s.initial_tilt_deg, s.noise) == (-2.0, False)
    assert (s.vehicle.platform_mass_kg, s.vehicle.track_m) == (25.0, 0.55)
    assert s.controller == ControllerSpec("paper", 500.0, 2)


@pytest.mark.parametrize(
    ("doc", "pattern"),
    [
        ({"duraton_s": 5.0}, r"unknown key 'duraton_s' in the top level"),
        ({"vehicle": {"rider_mas_kg": 70}}, r"unknown key 'rider_mas_kg' in \[vehicle\]"),
        ({"controller": {"gain": 1}}, r"unknown key 'gain' in \[controller\]"),
        ({"push": [{"at_s": 1.0}, {"force": 3}]}, r"unknown key 'force' in \[\[push\]\] #2"),
        ({"speed": [{"at_s": 0, "mps": 0, "x": 1}]}, r"unknown key 'x' in \[\[speed\]\] #1"),
        ({"steer": [{"at_s": 0, "rate": 1}]}, r"unknown key 'rate' in \[\[steer\]\] #1"),
        (
            {"vehicle": {"rider_mass_kg": -5.0}},
            r"\[vehicle\] rider_mass_kg must be >= 10 and <= 300 kg",
        ),
        ({"vehicle": {"rider_mass_kg": "heavy"}}, r"\[vehicle\] rider_mass_kg must be a number"),
        ({"vehicle": {"imu_height_m": -0.1}}, r"\[vehicle\] imu_height_m must be >= 0 and <= 2 m"),
        ({"vehicle": 3}, r"'vehicle' must be a table"),
        ({"duration_s": 0.0}, r"duration_s must be > 0"),
        ({"duration_s": "5"}, r"duration_s must be a number"),
        ({"seed": 1.5}, r"seed must be an integer"),
        ({"model": "exact"}, r"model must be one of 'rigorous', 'paper', got 'exact'"),
        ({"controller": {"kind": "mpc"}}, r"\[controller\]: controller.kind must be one of"),
        (
            {"controller": {"rate_hz": 0}},
            r"\[controller\]: controller.rate_hz must be >= 50 and <= 1000 Hz, got 0",
        ),
        ({"push": [{"height_m": 0.1}]}, r"0.1 m above the ground, below the axle \(0.2 m\)"),
        ({"controller": {"delay_periods": -1}}, r"controller.delay_periods must be >= 0"),
        ({"push": {"at_s": 1.0}}, r"written \[\[push\]\] \(double brackets\)"),
        ({"push": [{"duration_s": -0.2}]}, r"\[\[push\]\] #1: push.duration_s must be > 0"),
        (
            {"speed": [{"at_s": 1, "mps": 0}, {"at_s": 1, "mps": 1}]},
            r"\[\[speed\]\] #2.*increasing",
        ),
        ({"steer": [{"at_s": 2, "yaw_rate_dps": 0}, {"at_s": 1, "yaw_rate_dps": 1}]}, r"#2"),
        ({"speed": [{"at_s": 1}]}, r"\[\[speed\]\] #1 is missing 'mps'"),
        ({"speed": []}, r"\[\[speed\]\] is empty"),
        ({"noise": "yes"}, r"noise must be true or false"),
        ({"initial_tilt_deg": 95}, r"initial_tilt_deg must be >= -45 and <= 45 deg, got 95"),
    ],
)
def test_bad_documents_say_what_and_where(doc: dict, pattern: str) -> None:
    with pytest.raises(ScenarioError, match=pattern):
        from_dict(doc, name="bad")


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "duration_s = 5\n[vehicle]\nrider_mass_kg = -1\n")
    with pytest.raises(ScenarioError, match=r"s\.toml: \[vehicle\] rider_mass_kg"):
        load(path)


def test_malformed_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(write(tmp_path, "duration_s = = 5\n"))


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read scenario file .*missing.toml"):
        load(str(tmp_path / "missing.toml"))
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load(str(tmp_path / "dir.toml"))


def test_heavy_rider_warns(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="plant.params"):
        s = load(write(tmp_path, "[vehicle]\nrider_mass_kg = 100.0\n"))
    assert s.vehicle.rider_mass_kg == 100.0
    assert any("100 kg" in r.getMessage() for r in caplog.records)


def test_every_numeric_field_has_a_range_with_a_reason() -> None:
    """One table (RANGES) bounds every number a scenario holds, each bound with its why."""
    numeric = {"duration_s", "seed", "initial_tilt_deg", "noise_scale"}
    numeric |= {f"vehicle.{f.name}" for f in dataclasses.fields(VehicleParams)}
    numeric |= {
        f"controller.{f.name}" for f in dataclasses.fields(ControllerSpec) if f.name != "kind"
    }
    numeric |= {f"push.{f.name}" for f in dataclasses.fields(Push)}
    numeric |= {"speed.at_s", "speed.mps", "steer.at_s", "steer.yaw_rate_dps"}
    assert set(RANGES) == numeric
    for key, r in RANGES.items():
        assert r.low < r.high and len(r.reason) > 10, key
    for name in BUILTIN_NAMES:  # the built-ins sit inside their own ranges
        builtin(name)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda: {"duration_s": 1e12}, "duration_s"),
        (lambda: {"vehicle": VehicleParams(rider_mass_kg=1e300)}, "rider_mass_kg"),
        (lambda: {"steer": Profile.constant(math.radians(400.0))}, "yaw_rate_dps"),
        (lambda: {"speed": Profile(((0.0, 0.0), (700.0, 1.0)))}, "at_s"),
        (lambda: {"noise_scale": 1e6}, "noise_scale"),
        (lambda: {"controller": ControllerSpec(delay_periods=16)}, "delay_periods"),
        (lambda: {"steer": Profile.constant(math.radians(360.0))}, None),  # the bound itself
    ],
)
def test_ranges_hold_for_scenarios_built_in_code_too(change, field: str | None) -> None:
    """A sweep or a script replaces fields directly: the same table checks them."""
    if field is None:
        dataclasses.replace(builtin("push"), **change())  # in range: accepted
        return
    with pytest.raises(ScenarioError, match=field):
        dataclasses.replace(builtin("push"), **change())


def test_a_push_higher_than_a_body_is_refused() -> None:
    with pytest.raises(
        ScenarioError, match=r"push.height_m must be >= 0 and <= 3 m, got 1000000\.0"
    ):
        Push(at_s=1.0, force_n=1.0, duration_s=0.1, height_m=1e6)
