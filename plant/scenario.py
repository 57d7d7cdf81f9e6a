"""What happens during a run: the vehicle and its rider, the controller, pushes, and what the
rider asks for (a target speed and a turn demand), in time.

A scenario is a frozen value. It comes from one of the built-ins (`builtin`) or from a TOML
file (`load`, `from_dict`); the schema is the one of `scripts/scenarios/example.toml`:

    duration_s = 8.0
    seed = 7
    model = "rigorous"            # or "paper"
    name = "my-run"               # optional; default: the file's stem
    initial_tilt_deg = 0.0        # optional
    noise = true                  # optional: sensor noise on or off
    noise_scale = 1.0             # optional: gyro and accelerometer noise × this
    [vehicle]                     # any VehicleParams field
    rider_mass_kg = 70.0
    body_cog_height_m = 0.85
    [controller]
    kind = "robust"               # or "paper", "lqr", "pid" (firmware.master.CONTROLLER_KINDS)
    rate_hz = 200
    delay_periods = 1
    # tuned_delay_periods = 1     # optional: the delay the gains are chosen for
    [[push]]                      # none, one or more
    at_s = 2.0
    force_n = 300.0               # along +x: a positive push shoves the rider forward
    duration_s = 0.2
    height_m = 1.0                # above the ground (shoulder height is about 1.5)
    [[speed]]                     # rider's target speed, piecewise linear in time
    at_s = 0.0
    mps = 0.0
    [[steer]]                     # handlebar turn demand as a yaw rate, piecewise linear
    at_s = 0.0
    yaw_rate_dps = 0.0            # positive turns right (the left wheel runs ahead)

Missing keys take the built-in defaults (`DEFAULTS`); a missing field of a [[push]] takes
the value of the built-in "push" scenario's push. Unknown keys are errors, so that a typo
cannot silently fall back to a default.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import operator
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware.master import CONTROLLER_KINDS
from plant.params import VehicleParams
from plant.scenario_ranges import (
    MAX_CONTROL_PERIODS,
    ScenarioError,
    finite,
    one_of,
    ranged,
    ranged_int,
)

MODELS = ("rigorous", "paper")
BUILTIN_NAMES = ("balance", "push", "ride", "paper-push")


# --- the scenario's parts -------------------------------------------------------------------


@dataclass(frozen=True)
class Push:
    """A horizontal force on the body, along +x (forward), `height_m` above the ground
    (measured with the body upright: a push at shoulder height is about 1.5 m)."""

    at_s: float
    force_n: float
    duration_s: float
    height_m: float

    def __post_init__(self) -> None:
        for name in ("at_s", "force_n", "duration_s", "height_m"):
            object.__setattr__(self, name, ranged(f"push.{name}", getattr(self, name)))

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s

    def active(self, t: float) -> bool:
        # Half-open, so that two pushes back to back never both act at the boundary.
        return self.at_s <= t < self.end_s


@dataclass(frozen=True)
class Profile:
    """A value piecewise linear in time: before the first point, the first value; after the
    last, the last value."""

    points: tuple[tuple[float, float], ...]  # (t, value), strictly increasing t

    def __post_init__(self) -> None:
        try:
            pts = tuple((float(t), float(v)) for t, v in self.points)
        except (TypeError, ValueError) as e:
            raise ScenarioError(
                f"profile points must be (time, value) pairs of numbers, got {self.points!r}"
            ) from e
        if not pts:
            raise ScenarioError("a profile needs at least one (time, value) point")
        for i, (t, v) in enumerate(pts):
            finite(f"profile point {i + 1} time", t)
            finite(f"profile point {i + 1} value", v)
            if i and t <= pts[i - 1][0]:
                raise ScenarioError(
                    f"profile times must be strictly increasing: point {i + 1} at {t} s "
                    f"does not come after point {i} at {pts[i - 1][0]} s"
                )
        object.__setattr__(self, "points", pts)

    @classmethod
    def constant(cls, value: float) -> Profile:
        return cls(((0.0, value),))

    def at(self, t: float) -> float:
        pts = self.points
        i = bisect.bisect_right(pts, t, key=operator.itemgetter(0))
        if i == 0:
            return pts[0][1]
        if i == len(pts):
            return pts[-1][1]
        (t0, v0), (t1, v1) = pts[i - 1], pts[i]
        return v0 + (v1 - v0) * (t - t0) / (t1 - t0)

    def scaled(self, factor: float) -> Profile:
        return Profile(tuple((t, v * factor) for t, v in self.points))


@dataclass(frozen=True)
class ControllerSpec:
    """Which balance law the master runs, how often, and how many control periods pass
    between its sampling and the wheels applying the torque (the CAN round trip)."""

    # "robust" (the paper's law made safe), "paper" (raw), or a baseline: "lqr", "pid"
    kind: str = "robust"
    rate_hz: float = 200.0
    delay_periods: int = 1
    # The delay the master's gains are chosen for when it is not the true one (a delay
    # margin: the law tuned for one period on a slower bus); absent, delay_periods.
    tuned_delay_periods: int | None = None

    def __post_init__(self) -> None:
        one_of("controller.kind", self.kind, CONTROLLER_KINDS)
        object.__setattr__(self, "rate_hz", ranged("controller.rate_hz", self.rate_hz))
        ranged_int("controller.delay_periods", self.delay_periods)
        if self.tuned_delay_periods is not None:
            ranged_int("controller.tuned_delay_periods", self.tuned_delay_periods)

    @property
    def design_delay_periods(self) -> int:
        """The delay the master is built for."""
        return self.delay_periods if self.tuned_delay_periods is None else self.tuned_delay_periods


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    seed: int
    model: str  # "rigorous" | "paper"
    vehicle: VehicleParams
    controller: ControllerSpec
    pushes: tuple[Push, ...]
    speed: Profile  # rider's target speed, m/s
    # Turn demand as the rate of δ of eq. (6), rad/s; positive turns RIGHT (clockwise seen
    # from above: the left wheel runs ahead).
    steer: Profile
    initial_tilt_deg: float = 0.0
    noise: bool = True
    # The IMU's white noise (gyro and accelerometer, plant.params.SensorParams) times this;
    # the firmware is not told (its filters and dead-zone keep the datasheet's figures).
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ScenarioError(f"name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "duration_s", ranged("duration_s", self.duration_s))
        ranged_int("seed", self.seed)
        one_of("model", self.model, MODELS)
        if not isinstance(self.vehicle, VehicleParams):
            raise ScenarioError(f"vehicle must be a VehicleParams, got {type(self.vehicle)}")
        for f in dataclasses.fields(VehicleParams):
            ranged(f"vehicle.{f.name}", getattr(self.vehicle, f.name))
        if not isinstance(self.controller, ControllerSpec):
            raise ScenarioError(f"controller must be a ControllerSpec, got {self.controller!r}")
        periods = self.duration_s * self.controller.rate_hz
        if periods > MAX_CONTROL_PERIODS:
            raise ScenarioError(
                f"duration_s = {self.duration_s:g} s at {self.controller.rate_hz:g} Hz is "
                f"{periods:.0f} control periods, more than {MAX_CONTROL_PERIODS}: shorten the "
                "run or lower rate_hz (each period keeps a trajectory row in memory)"
            )
        pushes = tuple(self.pushes)
        if not all(isinstance(p, Push) for p in pushes):
            raise ScenarioError(f"pushes must be Push values, got {self.pushes!r}")
        pushes = tuple(sorted(pushes, key=lambda p: p.at_s))
        for p in pushes:
            if p.height_m < self.vehicle.wheel_radius_m:
                # The body starts at the axle: lower down a push would meet the wheels.
                raise ScenarioError(
                    f"the push at {p.at_s} s acts {p.height_m} m above the ground, below the "
                    f"axle ({self.vehicle.wheel_radius_m} m): push heights are above the "
                    "ground, on the body (shoulder height is about 1.5 m)"
                )
        for a, b in zip(pushes, pushes[1:], strict=False):
            if b.at_s < a.end_s:
                # One force at a time keeps push_at() unambiguous (which height?).
                raise ScenarioError(
                    f"pushes overlap: the one at {a.at_s} s lasts until {a.end_s} s, "
                    f"but the next starts at {b.at_s} s; merge them or move one"
                )
        object.__setattr__(self, "pushes", pushes)
        for which, key, scale in (("speed", "mps", 1.0), ("steer", "yaw_rate_dps", 180 / math.pi)):
            profile = getattr(self, which)
            if not isinstance(profile, Profile):
                raise ScenarioError(f"{which} must be a Profile, got {profile!r}")
            for i, (t, v) in enumerate(profile.points, 1):
                ranged(f"{which}.at_s", t, f"{which} point {i} at_s")
                ranged(f"{which}.{key}", v * scale, f"{which} point {i} {key}")
        tilt = ranged("initial_tilt_deg", self.initial_tilt_deg)
        object.__setattr__(self, "initial_tilt_deg", tilt)
        if not isinstance(self.noise, bool):
            raise ScenarioError(f"noise must be true or false, got {self.noise!r}")
        object.__setattr__(self, "noise_scale", ranged("noise_scale", self.noise_scale))

    def push_at(self, t: float) -> tuple[float, float]:
        """(force_n, height_m) acting at time t; (0.0, 0.0) when no push acts."""
        for p in self.pushes:
            if p.active(t):
                return p.force_n, p.height_m
        return 0.0, 0.0

    @property
    def last_push(self) -> Push | None:
        return self.pushes[-1] if self.pushes else None


# --- built-ins ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Defaults:
    """What a scenario file leaves out. Rider 70 kg and L 0.85 m are VehicleParams' own."""

    duration_s: float = 5.0
    seed: int = 1
    model: str = "rigorous"
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    push: Push = field(
        default_factory=lambda: Push(at_s=2.0, force_n=300.0, duration_s=0.2, height_m=1.0)
    )


DEFAULTS = Defaults()

# The paper's Figure 10: the tilt stays near 0 for 1.8 s, then an outside push sways the
# body for about 0.7 s. The default push acts at 1.0 m, near the centre of percussion
# (R + M_B L / m_x ≈ 0.89 m above the ground), where a force moves the scooter but hardly
# tilts it. This one is a hard shove at shoulder height: 1.2 kN for 0.1 s (120 N·s), which
# tips the body forward by about 2.5° and drives the wheels to their torque limit briefly.
PAPER_PUSH = Push(at_s=1.8, force_n=1200.0, duration_s=0.1, height_m=1.5)

_STILL = Profile.constant(0.0)


def _ride_profiles() -> tuple[Profile, Profile]:
    speed = Profile(
        (
            (0.0, 0.0),
            (1.0, 0.0),  # stand
            (5.0, 2.0),  # ramp forward at 0.5 m/s²
            (9.0, 2.0),
            (12.0, 0.0),
            (13.0, 0.0),
            (16.0, -1.0),  # backward
            (18.0, -1.0),
            (20.0, 0.0),
            (23.0, 1.0),  # forward again, for the turns
            (31.0, 1.0),
            (34.0, 0.0),  # stop
        )
    )
    turn = 30.0  # deg/s
    steer_dps = Profile(
        (
            (0.0, 0.0),
            (24.0, 0.0),
            (24.5, -turn),  # left turn, ramped over 0.5 s so the demand has no step
            (26.5, -turn),
            (27.0, 0.0),
            (28.0, 0.0),
            (28.5, turn),  # right turn
            (30.5, turn),
            (31.0, 0.0),
        )
    )
    return speed, steer_dps.scaled(math.pi / 180.0)


def builtin(name: str) -> Scenario:
    """One of BUILTIN_NAMES."""
    common: dict[str, Any] = {
        "name": name,
        "seed": DEFAULTS.seed,
        "model": DEFAULTS.model,
        "vehicle": VehicleParams(),
        "controller": DEFAULTS.controller,
    }
    if name == "balance":
        return Scenario(
            duration_s=8.0,
            pushes=(),
            speed=_STILL,
            steer=_STILL,
            initial_tilt_deg=3.0,
            **common,
        )
    if name == "push":
        return Scenario(
            duration_s=5.0, pushes=(DEFAULTS.push,), speed=_STILL, steer=_STILL, **common
        )
    if name == "ride":
        speed, steer = _ride_profiles()
        return Scenario(duration_s=35.0, pushes=(), speed=speed, steer=steer, **common)
    if name == "paper-push":
        return Scenario(duration_s=4.0, pushes=(PAPER_PUSH,), speed=_STILL, steer=_STILL, **common)
    raise ScenarioError(
        f"unknown scenario {name!r}: use one of {', '.join(BUILTIN_NAMES)} "
        "or the path of a .toml file"
    )


# --- TOML -----------------------------------------------------------------------------------

_TOP_KEYS = (
    "name",
    "duration_s",
    "seed",
    "model",
    "initial_tilt_deg",
    "noise",
    "noise_scale",
    "vehicle",
    "controller",
    "push",
    "speed",
    "steer",
)
_VEHICLE_KEYS = tuple(f.name for f in dataclasses.fields(VehicleParams))
_CONTROLLER_KEYS = tuple(f.name for f in dataclasses.fields(ControllerSpec))
_PUSH_KEYS = tuple(f.name for f in dataclasses.fields(Push))


def _check_keys(where: str, table: dict[str, Any], allowed: tuple[str, ...]) -> None:
    for key in table:
        if key not in allowed:
            raise ScenarioError(f"unknown key {key!r} in {where} (allowed: {', '.join(allowed)})")


def _table(d: dict[str, Any], key: str) -> dict[str, Any]:
    value = d.get(key, {})
    if not isinstance(value, dict):
        raise ScenarioError(f"{key!r} must be a table written [{key}], got {value!r}")
    return value


def _array_of_tables(d: dict[str, Any], key: str) -> list[dict[str, Any]] | None:
    if key not in d:
        return None
    value = d[key]
    if isinstance(value, dict):
        raise ScenarioError(
            f"{key!r} must be an array of tables written [[{key}]] (double brackets), "
            f"got a single table [{key}]"
        )
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise ScenarioError(f"{key!r} must be an array of tables written [[{key}]], got {value!r}")
    return value


def _profile(d: dict[str, Any], key: str, value_key: str, scale: float) -> Profile:
    entries = _array_of_tables(d, key)
    if entries is None:
        return _STILL
    if not entries:
        raise ScenarioError(f"[[{key}]] is empty: give at least one point, or leave it out")
    points = []
    for i, e in enumerate(entries, 1):
        where = f"[[{key}]] #{i}"
        _check_keys(where, e, ("at_s", value_key))
        for k in ("at_s", value_key):
            if k not in e:
                raise ScenarioError(f"{where} is missing {k!r}")
        t = ranged(f"{key}.at_s", e["at_s"], f"{where} at_s")
        if points and t <= points[-1][0]:
            raise ScenarioError(
                f"{where}: at_s = {t} must come after the previous point's {points[-1][0]} "
                "(times must be strictly increasing)"
            )
        points.append(
            (t, ranged(f"{key}.{value_key}", e[value_key], f"{where} {value_key}") * scale)
        )
    return Profile(tuple(points))


def _vehicle(d: dict[str, Any]) -> VehicleParams:
    table = _table(d, "vehicle")
    _check_keys("[vehicle]", table, _VEHICLE_KEYS)
    values = {k: ranged(f"vehicle.{k}", v, f"[vehicle] {k}") for k, v in table.items()}
    try:
        return VehicleParams(**values)
    except ValueError as e:
        raise ScenarioError(f"[vehicle]: {e}") from e


def _controller(d: dict[str, Any]) -> ControllerSpec:
    table = _table(d, "controller")
    _check_keys("[controller]", table, _CONTROLLER_KEYS)
    spec = dataclasses.asdict(DEFAULTS.controller) | table
    try:
        return ControllerSpec(**spec)
    except ScenarioError as e:
        raise ScenarioError(f"[controller]: {e}") from e


def _pushes(d: dict[str, Any]) -> tuple[Push, ...]:
    entries = _array_of_tables(d, "push") or []
    pushes = []
    for i, e in enumerate(entries, 1):
        where = f"[[push]] #{i}"
        _check_keys(where, e, _PUSH_KEYS)
        try:
            pushes.append(Push(**(dataclasses.asdict(DEFAULTS.push) | e)))
        except ScenarioError as err:
            raise ScenarioError(f"{where}: {err}") from err
    return tuple(pushes)


def from_dict(d: dict[str, Any], name: str) -> Scenario:
    """A scenario from a parsed TOML document; `name` unless the document names itself."""
    if not isinstance(d, dict):
        raise ScenarioError(f"a scenario must be a table of keys, got {type(d).__name__}")
    _check_keys("the top level", d, _TOP_KEYS)
    return Scenario(
        name=d.get("name", name),
        duration_s=d.get("duration_s", DEFAULTS.duration_s),
        seed=d.get("seed", DEFAULTS.seed),
        model=d.get("model", DEFAULTS.model),
        vehicle=_vehicle(d),
        controller=_controller(d),
        pushes=_pushes(d),
        speed=_profile(d, "speed", "mps", 1.0),
        steer=_profile(d, "steer", "yaw_rate_dps", math.pi / 180.0),
        initial_tilt_deg=d.get("initial_tilt_deg", 0.0),
        noise=d.get("noise", True),
        noise_scale=d.get("noise_scale", 1.0),
    )


def load(name_or_path: str) -> Scenario:
    """A built-in by name, or a scenario file by a path ending in .toml."""
    if not name_or_path.lower().endswith(".toml"):
        return builtin(name_or_path)
    path = Path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ScenarioError(f"cannot read scenario file {str(path)!r}: {reason}") from e
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from e
    try:
        return from_dict(doc, name=path.stem)
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from e


def with_overrides(
    s: Scenario,
    *,
    model: str | None = None,
    controller_kind: str | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
) -> Scenario:
    """`s` with the given fields replaced (None keeps the scenario's own); re-validated."""
    changes: dict[str, Any] = {}
    if model is not None:
        changes["model"] = model
    if controller_kind is not None:
        changes["controller"] = dataclasses.replace(s.controller, kind=controller_kind)
    if duration_s is not None:
        changes["duration_s"] = duration_s
    if seed is not None:
        changes["seed"] = seed
    return dataclasses.replace(s, **changes)
