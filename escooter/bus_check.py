"""Before a launch on a shared bus: is another scooter already there?

Two emulated scooters on one bus would each read the other's IMU samples and torque
commands and both fall, with nothing said (issue 12's "two launch_bus.sh at once"). A bus
that one run owns alone (the loopback fallback on ports picked free for it) cannot hold
anyone else; a bus named by the user (vcan0, a real adapter, a fallback group and port) may,
so `escooter run` listens on it for `LISTEN_S` first.

What counts as another scooter: a frame whose DBC sender is one of the boards this run is
about to start (their node ids would be duplicated on the bus), or any frame of the plant
(a second plant means a second emulated vehicle). Frames of boards this run does not start
are welcome: that is real hardware in the loop.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Collection, Mapping

import can
from cantools.database import Database

import can_db
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import BusSpec, open_bus

log = logging.getLogger(__name__)

# Three heartbeat periods (100 ms, the DBC's GenMsgCycleTime): a running node is heard.
LISTEN_S = 0.35
PLANT_NODE = "PLANT"


def _senders(db: Database) -> dict[int, tuple[str, ...]]:
    return {m.frame_id: tuple(m.senders) for m in db.messages}


def foreign_traffic(
    buses: Mapping[str, can.BusABC], ours: Collection[str], listen_s: float = LISTEN_S
) -> Counter[str]:
    """What is heard on `buses` within `listen_s` that clashes with a run of the boards
    `ours` (DBC node names) and a plant: message names and how often."""
    senders = {VEHICLE: _senders(can_db.load_vehicle()), IO: _senders(can_db.load_io())}
    names = {
        role: {m.frame_id: m.name for m in db.messages}
        for role, db in ((VEHICLE, can_db.load_vehicle()), (IO, can_db.load_io()))
    }
    clashing = {*ours, PLANT_NODE}
    heard: Counter[str] = Counter()
    end = time.monotonic() + listen_s
    while (left := end - time.monotonic()) > 0:
        for role, bus in buses.items():
            msg = bus.recv(timeout=min(left, 0.02) / len(buses))
            if msg is None or msg.is_error_frame:
                continue
            if clashing.intersection(senders[role].get(msg.arbitration_id, ())):
                heard[names[role][msg.arbitration_id]] += 1
    return heard


def check_bus_is_free(
    specs: Mapping[str, BusSpec], ours: Collection[str], listen_s: float = LISTEN_S
) -> str | None:
    """None when no other scooter is heard on the buses of `specs`; else one line saying
    what was heard where, and what to do.

    :raises firmware.runtime.bus.BusOpenError: a bus that cannot be opened.
    """
    buses: dict[str, can.BusABC] = {}
    try:
        for role, spec in specs.items():
            buses[role] = open_bus(spec, role)
        heard = foreign_traffic(buses, ours, listen_s)
    finally:
        for bus in buses.values():
            bus.shutdown()
    if not heard:
        return None
    what = ", ".join(f"{name} ×{count}" for name, count in heard.most_common(4))
    where = " and ".join(str(spec) for spec in specs.values())
    return (
        f"another scooter is already on {where} (heard {what} in {listen_s:g} s): stop it, "
        "or give this run buses of its own (leave --vehicle/--io out on the loopback "
        "fallback, or name other channels)"
    )
