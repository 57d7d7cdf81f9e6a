"""results.csv: one row per run, appended and flushed as each run ends, so that a sweep
that is stopped (Ctrl-C, a crash, SIGKILL) resumes where it was: the rows already there for
the same sweep id are not run again. Once every run is in, the file is rewritten in index
order, so that the same sweep gives the same file byte for byte whatever ran it.

Cells are JSON scalars (numbers as Python's shortest round-trip repr, true/false) or text;
an empty cell is a value that could not be computed (None).
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Any

from escooter.sweep.spec import SweepError

# The columns before the swept fields and the metrics.
ID_COLUMNS = ("sweep", "index", "sample")
PARAM_PREFIX = "param:"  # a swept field's column: param:vehicle.rider_mass_kg
RUN_COLUMNS = ("push_impulse_ns", "error", "warnings")


def cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    return json.dumps(value, allow_nan=False)


def parse_cell(text: str) -> Any:
    if text == "":
        return None
    try:
        return json.loads(text)
    except ValueError:
        return text


def _csv_line(cells: list[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(cells)
    return buf.getvalue()


def _line(columns: list[str], row: dict[str, Any]) -> str:
    return _csv_line([cell(row.get(c)) for c in columns])


class ResultsFile:
    """DIR/results.csv of one sweep."""

    def __init__(self, path: Path, sweep_id: str, params: tuple[str, ...]) -> None:
        self.path = path
        self.sweep_id = sweep_id
        self._first = [*ID_COLUMNS, *(PARAM_PREFIX + p for p in params), *RUN_COLUMNS]
        self.columns: list[str] = list(self._first)
        self.rows: dict[int, dict[str, str]] = {}  # index -> its cells
        self._file: io.TextIOWrapper | None = None

    def open(self) -> set[int]:
        """Read what an earlier start left (dropping a last line cut short by a kill) and
        open the file for appending; returns the indices already done."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = self.path.read_text(encoding="utf-8") if self.path.exists() else ""
        if text:
            if text and not text.endswith("\n"):
                text = text[: text.rfind("\n") + 1]
                self.path.write_text(text, encoding="utf-8")
            reader = csv.DictReader(io.StringIO(text))
            if reader.fieldnames:
                self.columns = list(reader.fieldnames)
            for row in reader:
                if row.get("sweep") != self.sweep_id:
                    raise SweepError(
                        f"{self.path} holds the runs of another sweep (id {row.get('sweep')}, "
                        f"this one is {self.sweep_id}: the sweep file, its base or the seed "
                        "changed): give another --out, or delete the file to start over"
                    )
                if None in row.values() or None in row:  # a row with too few or many cells
                    continue
                self.rows[int(row["index"])] = row
            missing = [c for c in self._first if c not in self.columns]
            if missing:
                raise SweepError(
                    f"{self.path} lacks the columns {', '.join(missing)}: it was not written "
                    "by this sweep; give another --out"
                )
        if not text:  # a new file, or one killed before its header was written
            self._rewrite()
        self._file = self.path.open("a", encoding="utf-8", newline="")
        return set(self.rows)

    def append(self, row: dict[str, Any]) -> None:
        """One run's row, on disk when this returns."""
        row = {"sweep": self.sweep_id, **row}
        new = [c for c in row if c not in self.columns]
        if new:
            # The first run with metrics (or a newer version's metric) adds the columns.
            self.columns += new
            self.rows[row["index"]] = {c: cell(row.get(c)) for c in self.columns}
            self._rewrite()
            return
        assert self._file is not None, "open() first"
        self._file.write(_line(self.columns, row))
        self._file.flush()
        os.fsync(self._file.fileno())
        self.rows[row["index"]] = {c: cell(row.get(c)) for c in self.columns}

    def finish(self) -> None:
        """All runs are in: the file in index order."""
        self._rewrite()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def _rewrite(self) -> None:
        reopen = self._file is not None
        self.close()
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", encoding="utf-8", newline="") as f:
            f.write(_csv_line(self.columns))
            for index in sorted(self.rows):
                f.write(_line(self.columns, self.rows[index]))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        if reopen:
            self._file = self.path.open("a", encoding="utf-8", newline="")


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a results.csv, values parsed."""
    with path.open(encoding="utf-8", newline="") as f:
        return [{k: parse_cell(v) for k, v in row.items()} for row in csv.DictReader(f)]
