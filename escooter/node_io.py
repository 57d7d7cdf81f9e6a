"""What a node process shares with the plant's: its buses opened from their SPECs (and
reopened when lost), its one-line errors, its results written whole.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import can

from escooter.exit_codes import EXIT_FAILURE
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import BusOpenError, BusSpec, SpecError, open_bus, resolve_spec
from firmware.runtime.node import Node


class NodeError(Exception):
    """A node that cannot run; the message is one line: what is wrong and what to do."""

    def __init__(self, message: str, status: int = EXIT_FAILURE) -> None:
        super().__init__(message)
        self.status = status


def reopener(specs: Mapping[str, BusSpec]) -> Callable[[str], can.BusABC]:
    """What a `Node` calls to reopen a lost bus: the role's SPEC opened again."""

    def reopen(role: str) -> can.BusABC:
        try:
            return open_bus(specs[role], role)
        except BusOpenError as error:
            # Reported beside the SPEC and a remedy already: the cause alone is what is new.
            cause = error.__cause__ or error
            raise can.CanInitializationError(" ".join(str(cause).split())) from error

    return reopen


def bus_lost_error(node: Node, name: str, specs: Mapping[str, BusSpec]) -> NodeError | None:
    """The one line for a node that stopped because a bus was lost, or None."""
    failure = node.failure
    if failure is None:
        return None
    buses = " and ".join(f"{role} bus {specs.get(role, '?')}" for role in failure.roles)
    if failure.attempts:
        tried = f"{failure.attempts} reopen attempts failed, the last: {failure.last_error}"
    else:
        tried = "nothing reopened it"
    return NodeError(
        f"{name} stopped with zero torque: lost the {buses} ({failure.cause}), not back "
        f"within {failure.lost_for_s:.1f} s ({tried}); check the adapter, its cable and "
        "termination, then start the node again"
    )


def open_buses(
    vehicle_spec: str | BusSpec | None, io_spec: str | BusSpec | None
) -> tuple[dict[str, can.BusABC], dict[str, BusSpec]]:
    """Resolve and open both buses (one object for both roles when the SPECs agree).

    :raises NodeError: one line, the `BusOpenError` or `SpecError` message.
    """
    specs: dict[str, BusSpec] = {}
    buses: dict[str, can.BusABC] = {}
    try:
        specs[VEHICLE] = resolve_spec(VEHICLE, vehicle_spec)
        specs[IO] = resolve_spec(IO, io_spec)
        buses[VEHICLE] = open_bus(specs[VEHICLE], VEHICLE)
        if str(specs[IO]) == str(specs[VEHICLE]):
            buses[IO] = buses[VEHICLE]  # one physical bus carries both databases
        else:
            buses[IO] = open_bus(specs[IO], IO)
    except (BusOpenError, SpecError) as error:
        for bus in {id(b): b for b in buses.values()}.values():
            bus.shutdown()
        raise NodeError(str(error)) from error
    return buses, specs


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """:raises NodeError: the file cannot be written (a full disk): one line."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False, default=_jsonable) + "\n")
        os.replace(tmp, path)  # a launcher never reads half a file
    except OSError as error:
        with contextlib.suppress(OSError):  # no stray .tmp file, where it can go
            tmp.unlink()
        raise results_error(path, error) from error


def results_error(path: Path, error: OSError) -> NodeError:
    return NodeError(
        f"cannot write {path}: {error.strerror or error}; free some space or give "
        "--log-dir a directory you can write"
    )


def _jsonable(value: object) -> object:
    if hasattr(value, "item"):  # numpy scalars
        return value.item()  # type: ignore[attr-defined]
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
