"""The CAN databases: the single source of truth for every frame on both buses.

- `VEHICLE_DBC` (`escooter.dbc`): the vehicle bus between MASTER, WHEEL_L, WHEEL_R and HMI
  (and MASTER_B, the optional hot-standby master).
- `IO_DBC` (`plant_io.dbc`): the emulated wiring between the PLANT and the boards.

Their IDs are disjoint (the I/O bus lives below 0x080), so both may share one physical bus.
Frames are encoded and decoded only through `can_db.codec.Codec`.

Per-node frames are named after the node: `HEARTBEAT_<NODE>` at 0x700 + node id and
`EMCY_<NODE>` at 0x080 + node id (the CANopen predefined connection set), e.g.
`HEARTBEAT_WHEEL_L` = 0x702.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import cantools
from cantools.database.can import Database

from can_db.e2e import COUNTER_SUFFIX

VEHICLE_DBC: Path = Path(__file__).resolve().parent / "escooter.dbc"
IO_DBC: Path = Path(__file__).resolve().parent / "plant_io.dbc"

# CANopen node ids; the DBC carries the same numbers as the "NodeId" node attribute.
# MASTER_B: the optional hot-standby master (firmware/boards/standby.py).
NODE_IDS: Mapping[str, int] = MappingProxyType(
    {"MASTER": 1, "WHEEL_L": 2, "WHEEL_R": 3, "HMI": 4, "MASTER_B": 5}
)
# Who may send another node's messages in its place (with the same CAN IDs): the
# hot-standby master sends MASTER's after it took over (firmware/boards/standby.py). Each
# substitute MACs them in a SecOC data-ID slot of its own (`can_db.secoc`), so a receiver
# can tell which of them sent a frame.
SUBSTITUTES: Mapping[str, tuple[str, ...]] = MappingProxyType({"MASTER": ("MASTER_B",)})
HEARTBEAT_BASE_ID = 0x700
EMCY_BASE_ID = 0x080


def _load(path: Path) -> Database:
    if not path.is_file():
        raise FileNotFoundError(
            f"CAN database {path} is missing: reinstall the package or restore it from git"
        )
    db = cantools.database.load_file(str(path), strict=True)
    if not isinstance(db, Database):
        raise TypeError(f"{path} did not load as a CAN database (got {type(db).__name__})")
    return db


# Cached: the Database is only read after loading, and parsing costs a few ms per call.
@functools.cache
def load_vehicle() -> Database:
    """The vehicle bus database, loaded strictly (overlapping signals are an error)."""
    return _load(VEHICLE_DBC)


@functools.cache
def load_io() -> Database:
    """The plant I/O database, loaded strictly."""
    return _load(IO_DBC)


@functools.cache
def counter_modulo(message: str) -> int:
    """2**bits of `message`'s rolling counter (its ``*_COUNTER`` signal in the vehicle
    DBC): where the counter wraps. The DBC is its one home."""
    counters = [
        s
        for s in load_vehicle().get_message_by_name(message).signals
        if s.name.endswith(COUNTER_SUFFIX)
    ]
    if len(counters) != 1:
        raise KeyError(f"{message} has no rolling counter in {VEHICLE_DBC.name}")
    return 1 << counters[0].length


def _check_node(node: str) -> None:
    if node not in NODE_IDS:
        raise KeyError(f"unknown node {node!r}: the vehicle bus nodes are {sorted(NODE_IDS)}")


def heartbeat_name(node: str) -> str:
    """Name of `node`'s heartbeat message, e.g. "HEARTBEAT_MASTER"."""
    _check_node(node)
    return f"HEARTBEAT_{node}"


def emcy_name(node: str) -> str:
    """Name of `node`'s emergency message, e.g. "EMCY_WHEEL_L"."""
    _check_node(node)
    return f"EMCY_{node}"


__all__ = [
    "EMCY_BASE_ID",
    "HEARTBEAT_BASE_ID",
    "IO_DBC",
    "NODE_IDS",
    "SUBSTITUTES",
    "VEHICLE_DBC",
    "counter_modulo",
    "emcy_name",
    "heartbeat_name",
    "load_io",
    "load_vehicle",
]
