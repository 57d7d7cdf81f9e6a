"""Order statistics for the runtime's and the host's timing figures, in one place."""

from __future__ import annotations

import math
from collections.abc import Iterable


def percentile(samples: Iterable[float], q: float) -> float | None:
    """The nearest-rank q-quantile (0 < q ≤ 1) of `samples`: the smallest sample with at
    least q of them at or below it. None when there are no samples."""
    if not 0.0 < q <= 1.0:
        raise ValueError(f"a quantile is in (0, 1], got {q!r}")
    ordered = sorted(samples)
    if not ordered:
        return None
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def percentiles_ms(samples: Iterable[float]) -> dict[str, float | None]:
    """p50, p99 and max of durations [s], in ms (None each when there are none)."""
    ordered = sorted(samples)
    if not ordered:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": 1e3 * percentile(ordered, 0.50),
        "p99": 1e3 * percentile(ordered, 0.99),
        "max": 1e3 * ordered[-1],
    }
