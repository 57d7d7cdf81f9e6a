"""The odds of a brute-force forgery of each secured message, from the DBC and can_db.secoc.

A keyless sender that puts random MACs on the bus gets a frame accepted when its MAC
matches the CMAC of one of the freshness values the receiver tries: per frame, the odds
are (candidates tried) / 2^(MAC bits). This prints, for every secured message of the
vehicle DBC:

- the frames per second a sender gets on a classic CAN bus at 1 Mbit/s all to itself
  (the frame's bits with worst-case stuffing, Davis et al. 2007, `can_db.bus_load`; with
  the least stuffing a frame is shorter and the rate up to ~20 % higher);
- the candidates a receiver tries for a forged frame (random counter) while the genuine
  stream runs, measured with `can_db.secoc.RxFreshness` itself over every DataID slot of
  the message (mean and most), the genuine sender at its DBC cycle time (a sporadic EMCY:
  its slot idle, its window only the clock's);
- the expected time to one accepted forgery at that full bus rate, and the expected
  number of accepted forgeries of a 60 s attack at 3 kHz.

    .venv/bin/python scripts/forgery_odds.py [--markdown]
"""

from __future__ import annotations

import argparse
import random
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can_db  # noqa: E402
from can_db.bus_load import frame_bits_worst_case  # noqa: E402
from can_db.codec import Codec  # noqa: E402
from can_db.secoc import FV_UNIT_S, RxFreshness, SecuredLayout, TxFreshness  # noqa: E402

BITRATE = 1_000_000  # the vehicle bus's (DBC attribute Baudrate)
ATTACK_HZ = 3000
ATTACK_S = 60.0
MEASURE_S = 2.0  # of simulated stream per message, for the mean candidates
START_MS = 1_800_000_000_000  # any clock in ms


@dataclass(frozen=True)
class Odds:
    name: str
    mac_bits: int
    dlc: int
    slots: int
    frame_bits: int
    mean_candidates: float
    max_candidates: int

    @property
    def bus_rate(self) -> float:
        return BITRATE / self.frame_bits

    def per_frame(self, candidates: float) -> float:
        return candidates / (1 << self.mac_bits)

    @property
    def time_to_forgery_s(self) -> float:
        return 1.0 / (self.bus_rate * self.per_frame(self.mean_candidates))

    @property
    def forgeries_in_attack(self) -> float:
        return ATTACK_HZ * ATTACK_S * self.per_frame(self.mean_candidates)


def measure(layout: SecuredLayout, cycle_ms: int | None, rng: random.Random) -> tuple[float, int]:
    """(mean, most) candidates a forged frame costs: the slots' windows summed, the DBC
    sender's stream running at `cycle_ms` (None: no stream), the substitutes' idle."""
    bits = layout.counter_bits
    windows = [RxFreshness(bits) for _ in layout.slots or (None,)]
    sender = TxFreshness(bits)
    counter = 0
    total = most = frames = 0
    step_ms = 1000.0 / ATTACK_HZ
    next_genuine = 0.0
    t = 0.0
    while t < MEASURE_S * 1000:
        now = START_MS + int(t)
        if cycle_ms and t >= next_genuine:
            windows[0].accept(sender.next(counter, now))
            counter = (counter + 1) % (1 << bits)
            next_genuine += cycle_ms
        tried = sum(len(w.candidates(rng.randrange(1 << bits), now)) for w in windows)
        total += tried
        most = max(most, tried)
        frames += 1
        t += step_ms
    return total / frames, most


def table() -> list[Odds]:
    codec = Codec(can_db.load_vehicle())
    rng = random.Random(1)
    rows = []
    for name in codec.names:
        layout = codec.secured(name)
        if layout is None:
            continue
        mean, most = measure(layout, codec.cycle_ms(name), rng)
        rows.append(
            Odds(
                name=name,
                mac_bits=8 * layout.mac_bytes,
                dlc=layout.length,
                slots=max(1, len(layout.slots)),
                frame_bits=frame_bits_worst_case(layout.length),
                mean_candidates=mean,
                max_candidates=most,
            )
        )
    return rows


def duration(seconds: float) -> str:
    for unit, size in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.1f} s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--markdown", action="store_true", help="a Markdown table")
    parser.parse_args(argv)
    head = (
        "message",
        "MAC bits",
        "DLC",
        "slots",
        "bits/frame",
        "frames/s at 1 Mbit/s",
        "candidates (mean, most)",
        "time to one forgery at 1 Mbit/s",
        f"forgeries in {ATTACK_S:.0f} s at {ATTACK_HZ / 1000:g} kHz",
    )
    body = [
        (
            r.name,
            str(r.mac_bits),
            str(r.dlc),
            str(r.slots),
            str(r.frame_bits),
            f"{r.bus_rate:,.0f}",
            f"{r.mean_candidates:.2f}, {r.max_candidates}",
            duration(r.time_to_forgery_s),
            f"{r.forgeries_in_attack:.3g}",
        )
        for r in table()
    ]
    print(
        f"FV unit {FV_UNIT_S * 1000:g} ms; a forged frame's counter random; frame bits with "
        "worst-case stuffing, interframe space included"
    )
    widths = [max(len(row[i]) for row in (head, *body)) for i in range(len(head))]
    if parser.parse_args(argv).markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "|".join("---" for _ in head) + "|")
        for row in body:
            print("| " + " | ".join(row) + " |")
    else:
        for row in (head, *body):
            print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
