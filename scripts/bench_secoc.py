#!/usr/bin/env python3
"""The cost of authentication per frame: µs per protect (encode) and per verify (decode).

For TORQUE_CMD and WHEEL_STATUS_L, through `can_db.codec.Codec` as the runtime calls it:
the plain codec (CRC-8 of authentication off, the path of every frame before SecOC) and a
codec with a `SecOCSession` (AES-128-CMAC, `cryptography`), in the same run, so the ratio
holds on a loaded machine too. Verify is measured in its normal case (the first freshness
candidate verifies) and for a forged frame (every candidate in the window fails, once the
stream is running: what a rogue flood costs a receiver per frame). The µs are the best
run of each path; "× CRC" is the median over the runs of each run's ratio to the CRC-only
path, the paths interleaved run after run.

    .venv/bin/python scripts/bench_secoc.py [--frames 20000]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can_db  # noqa: E402
from can_db.codec import Codec  # noqa: E402
from can_db.secoc import SecOCSession  # noqa: E402

KEY = bytes(range(16))
PERIOD_S = 0.005


class Clock:
    """The session's wall clock, advanced one control period per frame."""

    def __init__(self) -> None:
        self.t = time.time()

    def __call__(self) -> float:
        return self.t


def bench(name: str, frames: int, runs: int) -> dict[str, float]:
    plain = Codec(can_db.load_vehicle())
    values = {**plain.defaults(name)}
    counter = plain.counter_signal(name)
    assert counter is not None

    def encode_run(codec: Codec, clock: Clock | None) -> float:
        start = time.perf_counter()
        for i in range(frames):
            values[counter] = i % 16
            codec.encode(name, values)
            if clock is not None:
                clock.t += PERIOD_S
        return (time.perf_counter() - start) / frames * 1e6

    def stream(codec: Codec, clock: Clock) -> list:
        out = []
        for i in range(frames):
            values[counter] = i % 16
            out.append((clock.t, codec.encode(name, values)))
            clock.t += PERIOD_S
        return out

    def decode_run(codec: Codec, msgs: list, clock: Clock | None) -> float:
        # A receiver decodes each frame once, so the plain codec's one-payload cache must
        # not serve it: consecutive frames differ (their counter).
        start = time.perf_counter()
        for at, msg in msgs:
            if clock is not None:
                clock.t = at + 0.0003  # read 0.3 ms after it was sent
            codec.decode_checked(msg)
        return (time.perf_counter() - start) / len(msgs) * 1e6

    tx_clock = Clock()
    sender = plain.with_session(SecOCSession(KEY, "SENDER", tx_clock))
    crc_frames = [(0.0, plain.encode(name, {**values, counter: i % 16})) for i in range(frames)]

    def verify_once() -> float:
        clock = Clock()
        msgs = stream(plain.with_session(SecOCSession(KEY, "SENDER", clock)), clock)
        rx_clock = Clock()
        rx_clock.t = msgs[0][0]
        receiver = plain.with_session(SecOCSession(KEY, "RECEIVER", rx_clock))
        return decode_run(receiver, msgs, rx_clock)

    def forged_once() -> float:
        # Between two good frames, as a flood meets a running stream: the window holds the
        # candidates from the last accepted FV up to the clock plus the skew.
        clock = Clock()
        good = stream(plain.with_session(SecOCSession(KEY, "SENDER", clock)), clock)
        rx_clock = Clock()
        receiver = plain.with_session(SecOCSession(KEY, "RECEIVER", rx_clock))
        rogue = plain.encode(name, values)  # the CRC of authentication off: no key
        total = 0.0
        for at, msg in good:
            rx_clock.t = at + 0.0003
            receiver.decode_checked(msg)
            rx_clock.t = at + 0.001  # a rogue frame 1 ms after each good one
            start = time.perf_counter()
            receiver.decode_checked(rogue)
            total += time.perf_counter() - start
        return total / len(good) * 1e6

    # Interleaved, run after run, so that the CRC path and the MAC path see the same load
    # of a shared machine; the best run of each, and the median of the runs' ratios.
    paths = {
        "crc_encode": lambda: encode_run(plain, None),
        "mac_protect": lambda: encode_run(sender, tx_clock),
        "crc_decode": lambda: decode_run(plain, crc_frames, None),
        "mac_verify": verify_once,
        "mac_verify_forged": forged_once,
    }
    samples: dict[str, list[float]] = {k: [] for k in paths}
    for _ in range(runs):
        for key, fn in paths.items():
            samples[key].append(fn())
    results = {k: min(v) for k, v in samples.items()}
    for key, base in (
        ("mac_protect", "crc_encode"),
        ("mac_verify", "crc_decode"),
        ("mac_verify_forged", "crc_decode"),
    ):
        ratios = [m / c for m, c in zip(samples[key], samples[base], strict=True)]
        results[f"{key}_ratio"] = statistics.median(ratios)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=4000, help="frames per measurement")
    parser.add_argument("--runs", type=int, default=15, help="best of this many runs")
    args = parser.parse_args(argv)
    logging.getLogger("can_db.secoc").setLevel(logging.ERROR)  # the forged frames' lines
    print(f"{'message':15s} {'path':22s} {'µs/frame':>9s} {'× CRC':>7s}")
    for name in ("TORQUE_CMD", "WHEEL_STATUS_L"):
        r = bench(name, args.frames, args.runs)
        rows = [
            ("encode, CRC only", r["crc_encode"], 1.0),
            ("protect (MAC)", r["mac_protect"], r["mac_protect_ratio"]),
            ("decode, CRC only", r["crc_decode"], 1.0),
            ("verify (MAC)", r["mac_verify"], r["mac_verify_ratio"]),
            ("verify, forged frame", r["mac_verify_forged"], r["mac_verify_forged_ratio"]),
        ]
        for label, us, ratio in rows:
            print(f"{name:15s} {label:22s} {us:9.2f} {ratio:7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
