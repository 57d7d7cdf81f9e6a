"""What a node counts (`NodeStats`), and the order statistics for the runtime's and the
host's timing figures, in one place."""

from __future__ import annotations

import math
from collections import Counter, defaultdict, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any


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


@dataclass
class NodeStats:
    """What a node counted since construction. Counters are keyed by message name."""

    frames_rx: Counter[str] = field(default_factory=Counter)
    frames_tx: Counter[str] = field(default_factory=Counter)
    bad: defaultdict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    lost: Counter[str] = field(default_factory=Counter)
    send_errors: Counter[str] = field(default_factory=Counter)
    encode_errors: Counter[str] = field(default_factory=Counter)
    task_runs: Counter[str] = field(default_factory=Counter)
    # Keyed by task name, or by the heartbeat message name for the producer.
    deadline_misses: Counter[str] = field(default_factory=Counter)
    # Per task: actual − nominal period [s] of each call, for jitter percentiles.
    period_jitter: dict[str, deque[float]] = field(default_factory=dict)
    ignored_own: int = 0
    ignored_foreign: int = 0
    error_frames: int = 0  # every error frame received, the bus's own or not
    # Of those, the ones another sender put on a bus with no controller behind it
    # (`firmware.runtime.bus.error_frame_is_own`): no state of this node's.
    remote_error_frames: int = 0
    bus_losses: Counter[str] = field(default_factory=Counter)  # by role, told to the board
    # By role: the own controller's bus-offs back within the grace, never told to the board.
    brief_bus_offs: Counter[str] = field(default_factory=Counter)
    reopen_attempts: Counter[str] = field(default_factory=Counter)  # by role, failed ones
    # Frames a board sent to a bus that was down (failed and not yet reopened), by name.
    dropped_bus_lost: Counter[str] = field(default_factory=Counter)

    def bad_by_reason(self) -> Counter[str]:
        """Bad frames summed over message names, by reason."""
        total: Counter[str] = Counter()
        for reasons in self.bad.values():
            total.update(reasons)
        return total

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (jitter as count and p99 of |jitter|, not the samples)."""

        return {
            "frames_rx": dict(self.frames_rx),
            "frames_tx": dict(self.frames_tx),
            "bad": {name: dict(reasons) for name, reasons in self.bad.items()},
            "lost": dict(self.lost),
            "send_errors": dict(self.send_errors),
            "encode_errors": dict(self.encode_errors),
            "task_runs": dict(self.task_runs),
            "deadline_misses": dict(self.deadline_misses),
            "period_jitter_p99_s": {
                k: percentile(map(abs, v), 0.99) for k, v in self.period_jitter.items()
            },
            "ignored_own": self.ignored_own,
            "ignored_foreign": self.ignored_foreign,
            "error_frames": self.error_frames,
            "remote_error_frames": self.remote_error_frames,
            "bus_losses": dict(self.bus_losses),
            "brief_bus_offs": dict(self.brief_bus_offs),
            "reopen_attempts": dict(self.reopen_attempts),
            "dropped_bus_lost": dict(self.dropped_bus_lost),
        }
