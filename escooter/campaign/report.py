"""The campaign run as a whole, and its one table."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from escooter.campaign.probes import CONTROL_PLANE, PROBES, SPECIAL, Row, run_probe

log = logging.getLogger(__name__)

ROWS_FILE = "rows.jsonl"  # each row as it is done: a campaign cut short keeps what it had
COLUMNS = (
    "probe", "detected [ms]", "by", "reaction [ms]", "attacker frames applied", "fell",
    "max tilt [°]", "exit", "note",
)  # fmt: skip


# A word that is a group's name chooses its probes (`--only "control plane"`).
GROUPS = {"control plane": [p.name for p in CONTROL_PLANE]}


def names() -> list[str]:
    return [p.name for p in PROBES] + list(SPECIAL)


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def select(wanted: Sequence[str] | None) -> list[str]:
    """The probes whose names contain one of `wanted` (all when None); a word that is a
    probe's whole name chooses that one alone ("kill -9 master", not its standby's), a
    word that is a group's name (`GROUPS`) that group.

    :raises ValueError: a word that names no probe.
    """
    every = names()
    if not wanted:
        return every
    chosen = []
    for word in wanted:
        exact = [n for n in every if word.lower() == n.lower()]
        exact = exact or GROUPS.get(word.lower(), [])
        hits = exact or [n for n in every if word.lower() in n.lower()]
        if not hits:
            raise ValueError(f"no probe matches {word!r}; the probes: {'; '.join(every)}")
        chosen += [n for n in hits if n not in chosen]
    return chosen


def run_campaign(chosen: Sequence[str], out: Path, progress: bool = True) -> list[Row]:
    """Every probe of `chosen` in turn, each into `out/<probe>/`, each row appended to
    `out/rows.jsonl` as it is done. The baseline ride runs first when a replay needs an old
    log."""
    by_name = {p.name: p for p in PROBES}
    baseline = PROBES[0]
    old_log = out / _slug(baseline.name) / "vehicle.log"
    todo = list(chosen)
    if any("replay" in n for n in todo) and baseline.name not in todo:
        todo.insert(0, baseline.name)
    rows: list[tuple[str, Row]] = []
    bar = tqdm(todo, unit="probe", disable=not progress)
    with open(out / ROWS_FILE, "a") as saved:
        for name in bar:
            bar.set_description(name[:30])
            directory = out / _slug(name)
            try:
                if name in SPECIAL:
                    row = SPECIAL[name](directory)
                else:
                    row = run_probe(by_name[name], directory, old_log)
            except Exception as error:  # one probe's failure must not lose the others' rows
                log.exception("probe %r failed", name)
                row = Row(name, note=f"the probe itself failed: {type(error).__name__}: {error}")
            rows.append((name, row))
            saved.write(json.dumps(dataclasses.asdict(row)) + "\n")
            saved.flush()
    # By the probe's name, not its row's: a row may say more ("disk full (1 MiB log dir)").
    return [row for name, row in rows if name in chosen]


def _cell(value: object) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value).replace("|", "/")


def _reaction(row: Row) -> str:
    """The reaction's time, and what it was beside it: "12.3 (zero)", "— (reported)"."""
    cell = _cell(row.reaction_ms)
    return f"{cell} ({row.reaction_by})" if row.reaction_by else cell


def table(rows: Sequence[Row]) -> str:
    """The rows as one Markdown table."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows:
        values = [
            row.probe, row.detected_ms, row.detected_by, _reaction(row), row.attacker_applied,
            row.fell, row.max_tilt_deg, row.exit_code, row.note,
        ]  # fmt: skip
        lines.append("| " + " | ".join(_cell(v) for v in values) + " |")
    return "\n".join(lines)
