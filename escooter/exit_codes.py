"""Exit statuses of every `escooter` subcommand and of scripts/launch_bus.sh, one home for
all of them.

A run's status says how the ride went, so that a script can tell a fall from a crash
without reading the metrics. When several apply, the first in this order wins: usage
(nothing ran), fell (the worst news for a rider, whatever else went wrong), interrupted,
failure (a crashed node is the cause, the boards' safety stop only their right reaction to
it), safety stop, ended early, ok.
"""

from __future__ import annotations

EXIT_OK = 0  # the scenario ran to its end and the rider stayed up
EXIT_FAILURE = 1  # the tool could not do its job: a bus failed, a node crashed, the disk filled
EXIT_USAGE = 2  # the input was wrong (nothing was started): as argparse's own usage errors
EXIT_FELL = 3  # the body fell (metrics `fell`: its tilt passed 45 deg)
EXIT_SAFETY_STOP = 4  # a board went safe for a fault and stayed so (its last authenticated EMCY)
EXIT_ENDED_EARLY = 5  # the run stopped before the scenario's end, rider upright, no other cause
EXIT_INTERRUPTED = 130  # SIGINT, as a shell reports it (128 + 2)
EXIT_TERMINATED = 143  # SIGTERM (128 + 15): every node was stopped first

# For --help epilogs and the README: (status, meaning), in the order of precedence.
TABLE: tuple[tuple[int, str], ...] = (
    (EXIT_OK, "the scenario ran to its end, the rider stayed up"),
    (EXIT_USAGE, "bad input (a scenario field, an option, a log dir): nothing was started"),
    (EXIT_FELL, "the body fell (tilt past 45 deg)"),
    (EXIT_INTERRUPTED, "stopped by SIGINT (Ctrl-C); every node was stopped first"),
    (EXIT_TERMINATED, "stopped by SIGTERM; every node was stopped first"),
    (EXIT_FAILURE, "the tool failed: a bus, a node, or the disk (the line on stderr says)"),
    (
        EXIT_SAFETY_STOP,
        "a safety stop: a board's last authenticated EMCY is a fault never cleared, no fall",
    ),
    (EXIT_ENDED_EARLY, "the run stopped before the scenario's end, rider upright"),
)


def ride_status(
    tool_status: int = EXIT_OK,
    *,
    fell: bool = False,
    safety_stop: bool = False,
    ended_early: bool = False,
) -> int:
    """The status of a run: `tool_status` is what the tool itself says (EXIT_OK, or
    EXIT_FAILURE, EXIT_INTERRUPTED, ...), the rest the ride's verdicts; the first that
    applies in the module's order wins."""
    if tool_status == EXIT_USAGE:
        return tool_status
    if fell:
        return EXIT_FELL
    if tool_status != EXIT_OK:
        return tool_status
    if safety_stop:
        return EXIT_SAFETY_STOP
    if ended_early:
        return EXIT_ENDED_EARLY
    return EXIT_OK


def epilog() -> str:
    """The exit statuses, for a --help epilog (argparse reflows it: one sentence)."""
    return "exit status: " + "; ".join(f"{code} {meaning}" for code, meaning in TABLE) + "."
