"""What a sweep's results.csv says, per controller: summary.csv, a printed table, and two
figures, the survival map (rider mass × push impulse, a panel per controller) and the
metrics' distributions.

A run survived when it ran (no error), did not fall and was not cut short (`ended_early`
without a fall: in a sweep of `escooter sim` runs only a fall ends a run early, but a
results.csv may come from elsewhere). Metric statistics are over the runs that survived: the
settling time or the RMS tilt of a run that fell is not a figure of merit.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from escooter.sweep.results import ID_COLUMNS, PARAM_PREFIX, RUN_COLUMNS, cell

# The metrics the printed table and the distribution figure show; summary.csv has all.
SHOWN = (
    ("max_tilt_deg", "max tilt", "deg"),
    ("settle_time_s", "settle", "s"),
    ("rms_tilt_deg", "rms tilt", "deg"),
    ("peak_wheel_torque_nm", "peak torque", "N·m"),
    ("saturated_fraction", "saturated", "fraction"),
    ("speed_rms_error_mps", "speed rms error", "m/s"),
)
PERCENTILES = (5, 50, 95)


def survived(row: dict[str, Any]) -> bool:
    # Rows of an older results.csv have no ended_early column: None, not cut short.
    return row.get("error") is None and row.get("fell") is False and not row.get("ended_early")


def fell(row: dict[str, Any]) -> bool:
    return row.get("error") is None and row.get("fell") is True


def cut_short(row: dict[str, Any]) -> bool:
    """Ended early with the rider upright."""
    return row.get("error") is None and row.get("fell") is False and bool(row.get("ended_early"))


def numeric_metrics(rows: list[dict[str, Any]]) -> list[str]:
    """The metric columns that hold numbers (not flags or names), in the file's order."""
    skip = {*ID_COLUMNS, *RUN_COLUMNS}
    names = [c for c in rows[0] if c not in skip and not c.startswith(PARAM_PREFIX)] if rows else []
    out = []
    for name in names:
        values = [r[name] for r in rows if r[name] is not None]
        if values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            out.append(name)
    return out


def by_controller(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        kind = row.get("controller") or row.get(PARAM_PREFIX + "controller.kind") or "?"
        groups.setdefault(str(kind), []).append(row)
    return groups


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per controller: counts, survival rate and percentiles of every metric."""
    metrics = numeric_metrics(rows)
    out = []
    for kind, group in by_controller(rows).items():
        alive = [r for r in group if survived(r)]
        errors = sum(r.get("error") is not None for r in group)
        s: dict[str, Any] = {
            "controller": kind,
            "runs": len(group),
            "errors": errors,
            "fell": sum(fell(r) for r in group),
            "ended_early": sum(cut_short(r) for r in group),
            "survived": len(alive),
            "survival_rate": len(alive) / len(group),
        }
        for name in metrics:
            values = np.array([r[name] for r in alive if r[name] is not None], dtype=float)
            for p in PERCENTILES:
                s[f"{name}_p{p:02d}"] = float(np.percentile(values, p)) if values.size else None
        out.append(s)
    return out


def write_summary(summary: list[dict[str, Any]], path: Path) -> None:
    columns = list(summary[0]) if summary else ["controller"]
    with path.open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(columns)
        for s in summary:
            w.writerow([cell(s.get(c)) for c in columns])


def format_summary(summary: list[dict[str, Any]]) -> str:
    """The table printed at the end of a sweep: median [5th–95th percentile] of survivors."""
    head = ["controller", "runs", "survived", "fell", "cut short", "errors"]
    head += [f"{label} ({unit})" for _, label, unit in SHOWN]
    lines = [head]
    for s in summary:
        line = [
            s["controller"],
            str(s["runs"]),
            f"{100.0 * s['survival_rate']:.1f} %",
            str(s["fell"]),
            str(s["ended_early"]),
            str(s["errors"]),
        ]
        for name, _, _ in SHOWN:
            p05, p50, p95 = (s.get(f"{name}_p{p:02d}") for p in PERCENTILES)
            line.append("n/a" if p50 is None else f"{p50:.3g} [{p05:.3g}-{p95:.3g}]")
        lines.append(line)
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    text = ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in lines]
    note = "metrics: median [5th-95th percentile] over the runs that survived"
    return "\n".join([*text, note])


# --- figures ---------------------------------------------------------------------------------


def _edges(values: np.ndarray, most: int = 12) -> np.ndarray:
    """Bin edges: one bin per value when there are few (a grid), else `most` equal bins."""
    unique = np.unique(values)
    if unique.size == 1:
        half = max(0.05 * abs(unique[0]), 0.5)
        return np.array([unique[0] - half, unique[0] + half])
    if unique.size <= most:
        mid = (unique[1:] + unique[:-1]) / 2.0
        return np.concatenate(
            [[unique[0] - (mid[0] - unique[0])], mid, [unique[-1] + (unique[-1] - mid[-1])]]
        )
    return np.linspace(unique[0], unique[-1], most + 1)


def survival_map(rows: list[dict[str, Any]], path: Path) -> Path:
    """Survival rate per (rider mass, push impulse) cell, a panel per controller, with each
    run drawn over it (o survived, x fell or was cut short)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ran = [r for r in rows if r.get("error") is None and r.get("rider_mass_kg") is not None]
    groups = by_controller(ran)
    n = max(len(groups), 1)
    fig, axes = plt.subplots(
        1, n, figsize=(4.2 * n + 1.0, 4.2), squeeze=False, sharey=True, layout="constrained"
    )
    mass_all = np.array([r["rider_mass_kg"] for r in ran], dtype=float)
    impulse_all = np.array([r["push_impulse_ns"] for r in ran], dtype=float)
    mesh = None
    if ran:
        xe, ye = _edges(mass_all), _edges(impulse_all)
    for ax, (kind, group) in zip(axes[0], groups.items(), strict=False):
        mass = np.array([r["rider_mass_kg"] for r in group], dtype=float)
        impulse = np.array([r["push_impulse_ns"] for r in group], dtype=float)
        alive = np.array([survived(r) for r in group])
        runs, _, _ = np.histogram2d(mass, impulse, bins=(xe, ye))
        kept, _, _ = np.histogram2d(mass[alive], impulse[alive], bins=(xe, ye))
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(runs > 0, kept / runs, np.nan)
        mesh = ax.pcolormesh(xe, ye, rate.T, cmap="RdYlGn", vmin=0.0, vmax=1.0, alpha=0.75)
        ax.scatter(mass[alive], impulse[alive], s=9, marker="o", c="k", lw=0, label="survived")
        ax.scatter(
            mass[~alive],
            impulse[~alive],
            s=14,
            marker="x",
            c="k",
            lw=0.8,
            label="fell or cut short",
        )
        ax.set_title(f"{kind}: {100.0 * alive.mean():.0f} % of {len(group)} survived")
        ax.set_xlabel("rider mass (kg)")
        ax.grid(alpha=0.2)
    axes[0][0].set_ylabel("push impulse (N·s)")
    if ran:
        axes[0][0].legend(loc="upper left", fontsize=8, framealpha=0.8)
    if mesh is not None:
        fig.colorbar(
            mesh, ax=axes[0].tolist(), label="survival rate in the cell", fraction=0.03, pad=0.01
        )
    fig.suptitle("Survival by rider mass and push impulse", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def distributions(rows: list[dict[str, Any]], path: Path) -> Path:
    """Box plots per controller of the metrics of the runs that survived, beside the
    survival rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_controller(rows)
    kinds = list(groups)
    fig, axes = plt.subplots(2, 4, figsize=(15, 7.2))
    ax = axes.flat[0]
    rates = [100.0 * np.mean([survived(r) for r in groups[k]]) for k in kinds]
    ax.bar(kinds, rates, color="tab:green")
    for i, (k, rate) in enumerate(zip(kinds, rates, strict=True)):
        ax.text(i, rate + 1, f"{rate:.0f} %\nn={len(groups[k])}", ha="center", fontsize=8)
    ax.set_ylim(0, 115)
    ax.set_title("survival rate (%)")
    for ax, (name, label, unit) in zip(axes.flat[1:], SHOWN, strict=False):
        data = [
            [r[name] for r in groups[k] if survived(r) and r.get(name) is not None] for k in kinds
        ]
        if any(data):
            ax.boxplot([d or [np.nan] for d in data], showfliers=True, whis=(5, 95))
            ax.set_xticks(range(1, len(kinds) + 1), kinds)
        else:
            ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
        ax.set_title(f"{label} ({unit})")
        ax.grid(alpha=0.2, axis="y")
    for ax in axes.flat[1 + len(SHOWN) :]:
        ax.axis("off")
    fig.suptitle(
        "Metrics of the runs that survived, per controller (box: quartiles, whiskers: 5-95 %)",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(
    rows: list[dict[str, Any]], out_dir: Path
) -> tuple[list[dict[str, Any]], list[Path]]:
    """summary.csv and the figures; returns the summary and the files written."""
    summary = summarise(rows)
    files = [out_dir / "summary.csv"]
    write_summary(summary, files[0])
    if rows:
        files.append(survival_map(rows, out_dir / "survival_map.png"))
        files.append(distributions(rows, out_dir / "metrics.png"))
    return summary, files
