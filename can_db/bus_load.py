"""Bus load: the worst-case share of a classic CAN bus that periodic messages take.

`bus_load_percent` uses the worst-case length of a classic CAN frame with bit stuffing,
Davis, Burns, Bril & Lukkien, "Controller Area Network (CAN) schedulability analysis:
Refuted, revisited and revised", Real-Time Systems 35 (2007), eq. (1):

    C = g + 8 s + 13 + ⌊(g + 8 s − 1) / 4⌋   bits,

with s the data bytes and g = 34 (11-bit ID) or 54 (29-bit ID) the header and CRC bits
exposed to stuffing; the 13 are the CRC delimiter, ACK, end of frame and the 3-bit
interframe space, which are never stuffed. An 8-byte standard frame is 135 bits.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from cantools.database.can import Database

STANDARD_BITRATES: tuple[int, ...] = (125_000, 250_000, 500_000, 1_000_000)


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of a classic CAN data frame with worst-case stuffing (Davis 2007, eq. 1),
    interframe space included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4


def bus_load_percent(
    db: Database | Iterable[Database],
    bitrate: int,
    periods_override: Mapping[str, float | None] | None = None,
) -> float:
    """Worst-case share of the bus the periodic messages of `db` take at `bitrate`, in %.

    `db` may be several databases sharing one bus. `periods_override` maps message names to
    a period in ms (replacing GenMsgCycleTime, or giving an event message a rate to assume)
    or to None (leave the message out).
    """
    if bitrate <= 0:
        raise ValueError(f"bitrate must be positive bit/s, got {bitrate}")
    databases = [db] if isinstance(db, Database) else list(db)
    messages = [m for d in databases for m in d.messages]
    overrides = dict(periods_override or {})
    unknown = set(overrides) - {m.name for m in messages}
    if unknown:
        raise KeyError(f"periods_override names unknown message(s) {sorted(unknown)}")
    bits_per_s = 0.0
    for message in messages:
        period_ms = overrides.get(message.name, message.cycle_time)
        if message.name in overrides and period_ms is None:
            continue
        if not period_ms:
            continue  # event-driven: no cycle time
        if period_ms < 0:
            raise ValueError(f"period of {message.name} must be positive ms, got {period_ms}")
        bits = frame_bits_worst_case(message.length, message.is_extended_frame)
        bits_per_s += bits * 1000.0 / period_ms
    return 100.0 * bits_per_s / bitrate


def lowest_bitrate(
    db: Database | Iterable[Database],
    limit_percent: float = 50.0,
    bitrates: Iterable[int] = STANDARD_BITRATES,
    periods_override: Mapping[str, float | None] | None = None,
) -> int | None:
    """The lowest of `bitrates` at which `bus_load_percent` stays under `limit_percent`."""
    databases = [db] if isinstance(db, Database) else list(db)
    for bitrate in sorted(bitrates):
        if bus_load_percent(databases, bitrate, periods_override) < limit_percent:
            return bitrate
    return None


def main() -> None:
    """Print the vehicle bus's worst-case load from the DBC (`python -m can_db.bus_load`)."""
    from can_db import load_io, load_vehicle

    vehicle = load_vehicle()
    emcy_every_5_ms: dict[str, float | None] = {
        m.name: 5.0 for m in vehicle.messages if m.name.startswith("EMCY_")
    }
    rows = [
        ("vehicle bus", [vehicle], None),
        ("vehicle bus, every EMCY at 5 ms", [vehicle], emcy_every_5_ms),
        ("vehicle and io on one bus", [vehicle, load_io()], None),
    ]
    for label, dbs, override in rows:
        loads = ", ".join(
            f"{bus_load_percent(dbs, rate, override):.2f} % at {rate // 1000} kbit/s"
            for rate in (1_000_000, 500_000)
        )
        lowest = lowest_bitrate(dbs, periods_override=override)
        print(f"{label}: {loads}; lowest standard bitrate under 50 %: {lowest} bit/s")


if __name__ == "__main__":
    main()
