"""A scenario as the TOML document it is read from, and fields of that document addressed by
dotted paths ("vehicle.rider_mass_kg", "push.0.force_n").

A sweep changes fields of the document, not of the `Scenario` value, so that every field the
scenario file accepts can be swept (new ones too, with no list to keep here) and the
scenario's own reader (`plant.scenario.from_dict`) validates every run. A run's document
written to a file and loaded by `escooter sim` is therefore the very scenario the sweep ran.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

from plant.params import VehicleParams
from plant.scenario import Profile, Scenario, ScenarioError

Document = dict[str, Any]

# Scenario fields whose TOML form is not the field itself.
_PROFILES = {"speed": ("mps", 1.0), "steer": ("yaw_rate_dps", math.pi / 180.0)}


def _toml_value(v: float, scale: float) -> float:
    """The number the TOML reader multiplies by `scale` to get `v` back, bit for bit, when
    there is one (the built-ins' turn rates are degrees × π/180, so there is)."""
    if scale == 1.0:
        return v
    x = v / scale
    for direction in (math.inf, -math.inf):
        y = x
        for _ in range(4):
            if y * scale == v:
                return y
            y = math.nextafter(y, direction)
    return x


def _profile_entries(profile: Profile, value_key: str, scale: float) -> list[Document]:
    return [{"at_s": t, value_key: _toml_value(v, scale)} for t, v in profile.points]


def scenario_to_document(s: Scenario) -> Document:
    """The document `plant.scenario.from_dict` reads back into `s`; the vehicle keeps only
    the fields that differ from VehicleParams' defaults, so a written file stays short."""
    doc: Document = {}
    for f in dataclasses.fields(s):
        value = getattr(s, f.name)
        if f.name == "pushes":
            doc["push"] = [dataclasses.asdict(p) for p in value]
        elif f.name in _PROFILES:
            key, scale = _PROFILES[f.name]
            doc[f.name] = _profile_entries(value, key, scale)
        elif isinstance(value, VehicleParams):
            default = VehicleParams()
            doc[f.name] = {
                k: v for k, v in dataclasses.asdict(value).items() if v != getattr(default, k)
            }
        elif dataclasses.is_dataclass(value):
            # TOML has no null: a field left at None is one the file leaves out.
            doc[f.name] = {k: v for k, v in dataclasses.asdict(value).items() if v is not None}
        elif value is not None:
            doc[f.name] = value
    return doc


def split_path(path: str) -> list[str | int]:
    """The parts of a dotted field: "push.0.force_n" -> ["push", 0, "force_n"]."""
    if not isinstance(path, str) or not path:
        raise ScenarioError(
            f"a field must be a dotted name like 'vehicle.rider_mass_kg', got {path!r}"
        )
    parts: list[str | int] = []
    for part in path.split("."):
        if not part:
            raise ScenarioError(
                f"field {path!r} has an empty part: write dotted names like 'push.0.force_n'"
            )
        parts.append(int(part) if part.isdigit() else part)
    if isinstance(parts[0], int):
        raise ScenarioError(f"field {path!r} must start with a name, not a number")
    return parts


def set_field(doc: Document, path: str, value: Any) -> None:
    """Set the field at `path` in `doc`, in place. A table missing from the document is
    created; a list index equal to the list's length appends an entry (so "push.0.force_n"
    on a scenario without a push adds one, its other fields the default push's)."""
    parts = split_path(path)
    node: Any = doc
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        where = ".".join(map(str, parts[: depth + 1]))
        if isinstance(part, int):
            if not isinstance(node, list):
                raise ScenarioError(
                    f"field {path!r}: {'.'.join(map(str, parts[:depth]))!r} is not a list of "
                    "tables like [[push]], so it takes no index"
                )
            if part > len(node):
                raise ScenarioError(
                    f"field {path!r}: the scenario has {len(node)} entries there, so the "
                    f"index can be at most {len(node)} (which adds one); got {part}"
                )
            if part == len(node):
                node.append({})
            if last:
                raise ScenarioError(f"field {path!r} names a whole entry: add its field name")
            node = node[part]
            continue
        if not isinstance(node, dict):
            raise ScenarioError(f"field {path!r}: {where!r} is inside a value, not a table")
        if last:
            node[part] = value
        else:
            if part not in node:
                # A list when the next part is an index: push.0 on a scenario without pushes.
                node[part] = [] if isinstance(parts[depth + 1], int) else {}
            node = node[part]


def with_fields(doc: Document, fields: dict[str, Any]) -> Document:
    """A copy of `doc` with `fields` set, in their order."""
    out = copy.deepcopy(doc)
    for path, value in fields.items():
        set_field(out, path, value)
    return out
