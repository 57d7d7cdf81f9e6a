"""A sweep file: its format, its validation, and the runs it stands for.

    name = "mc"                      # optional; default: the file's stem
    base = "push"                    # a built-in scenario, or a scenario file (relative to
                                     # this file)
    seed = 2026                      # the sweep's seed (default 0; --seed overrides it)
    [set]                            # fields every run shares (optional)
    duration_s = 4.0
    [grid]                           # every combination of these lists (optional)
    "controller.kind" = ["paper", "robust"]
    "vehicle.rider_mass_kg" = [40, 70, 100]
    [monte_carlo]                    # `runs` random draws (optional)
    runs = 1000
    "vehicle.body_cog_height_m" = { uniform = [0.65, 1.05] }
    "push.0.height_m" = { choice = [1.0, 1.5] }
    "controller.delay_periods" = { integers = [0, 3] }   # both ends included

A field is a dotted path into the scenario file's document (docs/sweep.md). There are
(grid combinations) × (runs) runs; run `index` = sample × combinations + combination, so
that the controllers of a grid take turns and a stopped sweep has done each about as often.
Sample s draws its values and its noise seed from SeedSequence(seed, spawn_key=(s, ...)):
every combination of one sample meets the same rider, push and sensor noise (common random
numbers, a fair comparison), and a run's values depend on nothing but the seed and its
index.
"""

from __future__ import annotations

import hashlib
import logging
import math
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from escooter.sweep.document import Document, scenario_to_document, with_fields
from plant.scenario import Scenario, ScenarioError, builtin, from_dict

log = logging.getLogger(__name__)

_TOP_KEYS = ("name", "base", "seed", "set", "grid", "monte_carlo")
DISTRIBUTIONS = ("uniform", "integers", "choice")
MAX_RUNS = 1_000_000  # past this a typo in a grid, not a plan: it would never end here
_DRAW_KEY, _NOISE_KEY = 0, 1  # the two streams of a sample's SeedSequence


class SweepError(ScenarioError):
    """A sweep file that cannot be run; one line naming the field and the fix."""


@dataclass(frozen=True)
class Distribution:
    kind: str  # one of DISTRIBUTIONS
    values: tuple[Any, ...]  # (lo, hi) for uniform and integers; the choices for choice

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "uniform":
            return float(rng.uniform(self.values[0], self.values[1]))
        if self.kind == "integers":
            return int(rng.integers(self.values[0], self.values[1], endpoint=True))
        return self.values[int(rng.integers(len(self.values)))]

    def extremes(self) -> tuple[Any, ...]:
        """The values to check against the scenario's rules before drawing any."""
        return self.values


@dataclass(frozen=True)
class Run:
    """One run of a sweep: which sample and grid combination, and the fields it sets."""

    index: int
    sample: int
    fields: dict[str, Any]  # the swept fields (grid then Monte Carlo), in the file's order
    seed: int  # the scenario's noise seed


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    name: str
    base: str  # as written in the file
    base_document: Document  # the base scenario with [set] applied
    seed: int
    grid: dict[str, tuple[Any, ...]]
    monte_carlo: dict[str, Distribution]
    samples: int  # Monte Carlo runs, 1 without [monte_carlo]
    sweep_id: str  # hash of the sweep file, the base file and the seed: what resuming matches

    @property
    def combinations(self) -> int:
        return math.prod(len(v) for v in self.grid.values())

    @property
    def total(self) -> int:
        return self.combinations * self.samples

    @property
    def fields(self) -> tuple[str, ...]:
        """The swept fields, the parameter columns of results.csv."""
        return (*self.grid, *self.monte_carlo)

    def run(self, index: int) -> Run:
        if not 0 <= index < self.total:
            raise SweepError(
                f"{self.path}: run {index} does not exist: this sweep has runs 0 to "
                f"{self.total - 1}"
            )
        sample, combination = divmod(index, self.combinations)
        fields: dict[str, Any] = {}
        rest = combination
        for path, values in reversed(self.grid.items()):  # the last field varies fastest
            rest, i = divmod(rest, len(values))
            fields[path] = values[i]
        fields = {p: fields[p] for p in self.grid}
        rng = np.random.default_rng(
            np.random.SeedSequence(self.seed, spawn_key=(sample, _DRAW_KEY))
        )
        for path, dist in self.monte_carlo.items():
            fields[path] = dist.draw(rng)
        noise = np.random.SeedSequence(self.seed, spawn_key=(sample, _NOISE_KEY))
        seed = fields.get("seed", int(noise.generate_state(1, np.uint32)[0]))
        return Run(index=index, sample=sample, fields=fields, seed=seed)

    def runs(self) -> Iterator[Run]:
        for i in range(self.total):
            yield self.run(i)

    def run_name(self, index: int) -> str:
        return f"{self.name}-{index:0{len(str(self.total - 1))}d}"

    def document(self, run: Run) -> Document:
        """The scenario document of one run, named after the sweep and the index."""
        doc = with_fields(self.base_document, {"seed": run.seed, **run.fields})
        doc["name"] = self.run_name(run.index)
        return doc

    def scenario(self, run: Run) -> Scenario:
        try:
            return from_dict(self.document(run), name=self.run_name(run.index))
        except ScenarioError as e:
            shown = ", ".join(f"{k} = {v!r}" for k, v in run.fields.items())
            raise SweepError(
                f"{self.path}: run {run.index} ({shown}) is not a valid scenario: {e}; "
                "narrow the ranges that make it so"
            ) from e


# --- reading -------------------------------------------------------------------------------


def _flatten(table: dict[str, Any], is_leaf, prefix: str = "") -> dict[str, Any]:
    """{"vehicle": {"rider_mass_kg": x}} and {"vehicle.rider_mass_kg": x} both give the
    second: TOML's bare dotted keys make tables, quoted ones do not."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and not is_leaf(value):
            out.update(_flatten(value, is_leaf, path + "."))
        else:
            out[path] = value
    return out


def _is_distribution(value: dict[str, Any]) -> bool:
    return len(value) == 1 and next(iter(value)) in DISTRIBUTIONS


@contextmanager
def _warnings_summarised(what: str) -> Iterator[None]:
    """Checking thousands of runs would repeat a warning (a heavy rider) once per run: log
    each kind of warning once, with how many runs gave it."""

    class Collect(logging.Handler):
        def __init__(self) -> None:
            super().__init__(logging.WARNING)
            self.seen: dict[tuple[str, object], list[str]] = {}

        def emit(self, record: logging.LogRecord) -> None:
            self.seen.setdefault((record.name, record.msg), []).append(record.getMessage())

    root = logging.getLogger()
    saved = root.handlers[:]
    collect = Collect()
    root.handlers = [collect]
    try:
        yield
    finally:
        root.handlers = saved
    for (name, _), messages in collect.seen.items():
        more = f" (and {len(messages) - 1} more of {what})" if len(messages) > 1 else ""
        logging.getLogger(name).warning("%s%s", messages[0], more)


def _number(where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SweepError(f"{where} must be a finite number, got {value!r}")
    return value


def _distribution(where: str, value: object) -> Distribution:
    if not isinstance(value, dict) or not _is_distribution(value):
        raise SweepError(
            f"{where} must be one distribution, {{ uniform = [lo, hi] }}, "
            f"{{ integers = [lo, hi] }} or {{ choice = [a, b, ...] }}, got {value!r}"
        )
    kind, args = next(iter(value.items()))
    if not isinstance(args, list):
        raise SweepError(f"{where}: {kind} takes a list, e.g. {kind} = [1, 2], got {args!r}")
    if kind == "choice":
        if len(args) < 2:
            raise SweepError(
                f"{where}: choice needs at least two values, got {args!r}; a single value "
                "belongs in [set]"
            )
        return Distribution(kind, tuple(args))
    if len(args) != 2:
        raise SweepError(f"{where}: {kind} takes [lo, hi], two numbers, got {args!r}")
    lo, hi = (_number(f"{where} {kind}", a) for a in args)
    if kind == "integers" and not all(isinstance(a, int) for a in args):
        raise SweepError(f"{where}: integers takes two whole numbers [lo, hi], got {args!r}")
    if lo > hi:
        raise SweepError(f"{where}: {kind} = [{lo}, {hi}] has lo above hi: swap them")
    if lo == hi:
        raise SweepError(
            f"{where}: {kind} = [{lo}, {hi}] is one value, not a range: put it in [set]"
        )
    return Distribution(kind, (lo, hi))


def _grid(path: Path, d: dict[str, Any]) -> dict[str, tuple[Any, ...]]:
    if "grid" not in d:
        return {}
    if not isinstance(d["grid"], dict):
        raise SweepError(f"{path}: grid must be a table written [grid], got {d['grid']!r}")
    grid = _flatten(d["grid"], lambda v: False)
    if not grid:
        raise SweepError(
            f"{path}: [grid] is empty: list at least one field, e.g. "
            '"vehicle.rider_mass_kg" = [40, 70, 100], or leave [grid] out'
        )
    out = {}
    for field, values in grid.items():
        where = f"{path}: [grid] {field!r}"
        if not isinstance(values, list):
            raise SweepError(
                f"{where} must be a list of values, e.g. [40, 70, 100], got {values!r}; "
                "a single value belongs in [set]"
            )
        if not values:
            raise SweepError(f"{where} is an empty list: give it at least one value")
        for i, v in enumerate(values):
            if v in values[:i]:
                raise SweepError(f"{where} lists {v!r} twice: give each value once")
        out[field] = tuple(values)
    return out


def _monte_carlo(path: Path, d: dict[str, Any]) -> tuple[dict[str, Distribution], int]:
    if "monte_carlo" not in d:
        return {}, 1
    table = d["monte_carlo"]
    if not isinstance(table, dict):
        raise SweepError(f"{path}: monte_carlo must be a table written [monte_carlo]")
    runs = table.get("runs")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise SweepError(
            f"{path}: [monte_carlo] needs runs = N, a whole number >= 1 (how many draws), "
            f"got {runs!r}"
        )
    fields = _flatten({k: v for k, v in table.items() if k != "runs"}, _is_distribution)
    dists = {f: _distribution(f"{path}: [monte_carlo] {f!r}", v) for f, v in fields.items()}
    return dists, runs


def _base_document(path: Path, base: object) -> tuple[Document, bytes]:
    """The base scenario's document and, for a file, its bytes (part of the sweep's id)."""
    if not isinstance(base, str) or not base:
        raise SweepError(
            f'{path}: base = ... is missing: name a built-in scenario (e.g. base = "push") '
            'or a scenario file (base = "../scenarios/example.toml")'
        )
    if not base.lower().endswith(".toml"):
        try:
            return scenario_to_document(builtin(base)), b""
        except ScenarioError as e:
            raise SweepError(f"{path}: base: {e}") from e
    file = Path(base) if Path(base).is_absolute() else path.parent / base
    try:
        data = file.read_bytes()
        doc = tomllib.loads(data.decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SweepError(
            f"{path}: base = {base!r} (read as {file}): {getattr(e, 'strerror', None) or e}; "
            "a scenario file's path is relative to the sweep file"
        ) from e
    try:
        from_dict(doc, name=file.stem)
    except ScenarioError as e:
        raise SweepError(f"{path}: base {file}: {e}") from e
    return doc, data


def _check_values(spec: SweepSpec) -> None:
    """Every grid value and every distribution's ends, each alone on the base: an error here
    names the one field at fault (a run's error could only name the run)."""
    candidates = [("[grid]", f, v) for f, vs in spec.grid.items() for v in vs]
    candidates += [
        ("[monte_carlo]", f, v) for f, d in spec.monte_carlo.items() for v in d.extremes()
    ]
    for table, field, value in candidates:
        try:
            from_dict(with_fields(spec.base_document, {field: value}), name=spec.name)
        except ScenarioError as e:
            raise SweepError(f"{spec.path}: {table} {field!r} = {value!r}: {e}") from e


def load_sweep(path: Path, seed: int | None = None) -> SweepSpec:
    """Read and check a sweep file, every one of its runs included; `seed` overrides its
    seed."""
    try:
        data = path.read_bytes()
        d = tomllib.loads(data.decode("utf-8"))
    except OSError as e:
        raise SweepError(f"cannot read sweep file {str(path)!r}: {e.strerror or e}") from e
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from e
    for key in d:
        if key not in _TOP_KEYS:
            raise SweepError(
                f"{path}: unknown key {key!r} at the top level (allowed: {', '.join(_TOP_KEYS)})"
            )
    name = d.get("name", path.stem)
    if not isinstance(name, str) or not name.strip():
        raise SweepError(f"{path}: name must be a non-empty string, got {name!r}")
    seed = d.get("seed", 0) if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(f"{path}: seed must be a whole number >= 0, got {seed!r}")
    base_doc, base_bytes = _base_document(path, d.get("base"))
    fixed = d.get("set", {})
    if not isinstance(fixed, dict):
        raise SweepError(f"{path}: set must be a table written [set], got {fixed!r}")
    fixed = _flatten(fixed, lambda v: False)
    try:
        base_doc = with_fields(base_doc, fixed)
        from_dict(base_doc, name=name)
    except ScenarioError as e:
        raise SweepError(f"{path}: [set]: {e}") from e
    grid = _grid(path, d)
    dists, samples = _monte_carlo(path, d)
    for field in set(grid) & set(dists):
        raise SweepError(f"{path}: {field!r} is in both [grid] and [monte_carlo]: keep one")
    digest = hashlib.sha256()
    for part in (data, base_bytes, str(seed).encode()):
        digest.update(hashlib.sha256(part).digest())
    spec = SweepSpec(
        path=path,
        name=name,
        base=d["base"],
        base_document=base_doc,
        seed=seed,
        grid=grid,
        monte_carlo=dists,
        samples=samples,
        sweep_id=digest.hexdigest()[:16],
    )
    if spec.total > MAX_RUNS:
        raise SweepError(
            f"{path}: {spec.total} runs is more than {MAX_RUNS}: shorten the grid's lists or "
            "lower runs"
        )
    with _warnings_summarised(f"the {spec.total} runs"):
        _check_values(spec)
        for run in spec.runs():
            spec.scenario(run)
    return spec
