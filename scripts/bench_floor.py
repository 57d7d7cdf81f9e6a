#!/usr/bin/env python3
"""The floor under the speed targets: what the work that cannot be left out costs, alone.

A closed loop on the boards has to do, per simulated second, at least this: every frame
the boards send encoded and decoded once through the DBC (the compiled per-message codecs
of can_db/compiled.py, the leanest the project has: no routing, no supervision, no
boards), filterpy's `predict` + `update` for each of the master's three Kalman filters
(pitch, yaw, handlebar) at the control rate, and the plant's RK4 step on plain floats at
the physics rate. Each is timed alone here on the scenario's own numbers (the frames the
boards sent in an `escooter sim` of it, counted by message, and their payloads), in CPU
time, and summed. Nothing else is counted: not the sensors, the rider, the motors, the
control law, the boards' logic, the runtime, the bus. So the sum is a floor: no design on
these libraries in CPython runs faster than it.

It is printed against the targets of issue 10: `escooter sim` at 20× real time is a
budget of 50 ms of CPU per simulated second; the boards' work floor per tick (on the
loopback transport, `scripts/bench_bus.py`) 0.5 ms, for which one send and one receive of
each frame on two loopback sockets are added.

    .venv/bin/python scripts/bench_floor.py [--scenario push] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable
from functools import partial

import can
import numpy as np

import can_db
from can_db.codec import Codec
from can_db.e2e import CRC_SUFFIX, MAC_SUFFIX
from can_db.frames import EncodedMessage
from escooter.bench import LockstepBench
from firmware.master import MasterConfig, MasterController
from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import LoopbackMulticastBus, free_ports
from plant.dynamics import Inputs, make_model
from plant.integrator import rk4_floats
from plant.params import VehicleParams
from plant.scenario import load

SIM_BUDGET_MS = 50.0  # per simulated second: `escooter sim` at 20x real time
TICK_BUDGET_MS = 0.5  # the boards' work floor per tick
GROUP = "239.74.67.15"


def cpu_per_call(call: Callable[[], object], calls: int, repeat: int) -> float:
    """Best of `repeat` timings of `calls` calls, in CPU seconds per call."""
    best = float("inf")
    for _ in range(repeat):
        start = time.process_time()
        for _ in range(calls):
            call()
        best = min(best, time.process_time() - start)
    return best / calls


def frames_of(scenario_name: str) -> tuple[dict[str, int], dict[str, bytes], float, int]:
    """An `escooter sim` of the scenario: how many of each frame the boards sent, the last
    payload of each, the simulated seconds (the calibration hold included, as run) and the
    physics substeps per control period."""
    scenario = load(scenario_name)
    payloads: dict[int, bytes] = {}
    send = InProcBus.send

    def recording(bus: InProcBus, msg: can.Message, timeout: float | None = None) -> None:
        payloads[msg.arbitration_id] = bytes(msg.data)
        send(bus, msg, timeout)

    InProcBus.send = recording  # type: ignore[method-assign]  # this run's frames only
    try:
        bench = LockstepBench(scenario)
        bench.run()
    finally:
        InProcBus.send = send  # type: ignore[method-assign]
    sent: Counter[str] = Counter()
    for node in bench.nodes:
        sent.update(node.stats.frames_tx)
    by_name = {}
    for db in (can_db.load_vehicle(), can_db.load_io()):
        for message in db.messages:
            if message.frame_id in payloads:
                by_name[message.name] = payloads[message.frame_id]
    simulated = bench.boards.plant.tick / scenario.controller.rate_hz
    return dict(sent), by_name, simulated, bench.boards.plant.plant.substeps


def _encode(
    frame_id: int, checked: Callable[[dict[str, float]], bytes | None], signals: dict[str, float]
) -> can.Message:
    data = checked(signals)
    assert data is not None
    return EncodedMessage.standard(frame_id, data)


def compiled_calls(
    codec: Codec, name: str, payload: bytes
) -> tuple[Callable[[], object], Callable[[], object]]:
    """(decode, encode) of `name`'s frame `payload` on its compiled codec: `decode_checked`
    of the bytes, and `encode_checked` of their values + the `can.Message` the bus takes."""
    plan = codec.plan(name)
    if plan is None or plan.encode_checked is None or plan.decode_checked is None:
        raise SystemExit(f"{name} has no compiled codec to time")
    values, fault = plan.decode_checked(payload)
    if fault is not None:
        raise SystemExit(f"{name}'s payload {payload.hex()} does not decode: {fault}")
    signals = {k: v for k, v in values.items() if not k.endswith((CRC_SUFFIX, MAC_SUFFIX))}
    checked, decode = plan.encode_checked, plan.decode_checked
    if checked(signals) is None:
        raise SystemExit(f"{name}'s values leave the compiled path")
    frame_id = codec.message(name).frame_id
    return partial(decode, payload), partial(_encode, frame_id, checked, signals)


def codec_floor(
    sent: dict[str, int], payloads: dict[str, bytes], repeat: int
) -> tuple[float, float]:
    """CPU seconds of encoding and decoding every frame sent once with the compiled codec
    (`compiled_calls`): (encode, decode) over the run."""
    encode_s = decode_s = 0.0
    for db in (can_db.load_vehicle(), can_db.load_io()):
        codec = Codec(db)
        for name in codec.names:
            if name not in sent or name not in payloads:
                continue
            decode, encode = compiled_calls(codec, name, payloads[name])
            encode_s += sent[name] * cpu_per_call(encode, 2000, repeat)
            decode_s += sent[name] * cpu_per_call(decode, 2000, repeat)
    return encode_s, decode_s


def filters_floor(repeat: int) -> float:
    """CPU seconds of one control period's filterpy calls (`filters_period`)."""
    return cpu_per_call(filters_period(), 2000, repeat)


def filters_period() -> Callable[[], None]:
    """One control period's filterpy calls: the master's pitch, yaw and handlebar filters,
    `predict` then `update`, as the master calls them."""
    master = MasterController(MasterConfig())
    pitch = master.pitch_filter._kf  # noqa: SLF001 - filterpy's own object, timed bare
    yaw = master.yaw_filter._kf  # noqa: SLF001
    bar = master.handlebar_filter._kf  # noqa: SLF001
    gyro, z = np.array([[0.01]]), np.array([[0.02]])

    def period() -> None:
        pitch.predict(u=gyro)
        pitch.update(z, R=pitch.R * 1.0)
        yaw.predict()
        yaw.update(z)
        bar.predict()
        bar.update(z)

    return period


def physics_floor(repeat: int) -> float:
    """CPU seconds of one RK4 step of the rigorous model on plain floats."""
    model = make_model("rigorous", VehicleParams())
    inputs = Inputs(
        torque_left_nm=1.0, torque_right_nm=1.2, push_force_n=0.0, push_height_m=1.0, lean_rad=0.0
    )
    state = (0.0, 0.05, 0.0, 0.5, 0.1, 0.0)
    return cpu_per_call(
        lambda: rk4_floats(lambda y: model.rates(y, inputs), state, 1e-3), 5000, repeat
    )


def loopback_floor(frames: int, repeat: int) -> float:
    """CPU seconds of sending one frame on a loopback socket and receiving it on another."""
    port = free_ports()[0]
    tx = LoopbackMulticastBus(GROUP, port=port)
    rx = LoopbackMulticastBus(GROUP, port=port)
    msg = can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False)
    try:

        def one() -> None:
            tx.send(msg)
            if rx.recv(1.0) is None:
                raise SystemExit("bench_floor: a loopback frame was lost; run it again")

        return cpu_per_call(one, frames, repeat)
    finally:
        tx.shutdown()
        rx.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="push")
    ap.add_argument("--repeat", type=int, default=3, help="timings of each part (best of)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat takes a count of 1 or more")

    sent, payloads, simulated_s, substeps = frames_of(args.scenario)
    frames = sum(sent.values())
    rate = load(args.scenario).controller.rate_hz
    encode_s, decode_s = codec_floor(sent, payloads, args.repeat)
    parts_ms = {
        "frames encoded (compiled codec + can.Message)": 1e3 * encode_s / simulated_s,
        "frames decoded (compiled codec)": 1e3 * decode_s / simulated_s,
        "filterpy, 3 filters at the control rate": 1e3 * rate * filters_floor(args.repeat),
        "RK4 on floats at the physics rate": 1e3 * rate * substeps * physics_floor(args.repeat),
    }
    floor_ms = sum(parts_ms.values())
    print(
        f"scenario {args.scenario}: {frames / simulated_s:.0f} frames per simulated second "
        f"({len(sent)} messages), {rate:g} Hz control, {rate * substeps:g} Hz physics; CPU time"
    )
    for part, ms in parts_ms.items():
        print(f"  {part:48s} {ms:6.1f} ms per simulated s")
    print(
        f"  {'floor of escooter sim':48s} {floor_ms:6.1f} ms per simulated s: at most "
        f"{1e3 / floor_ms:.1f}x real time, against a budget of {SIM_BUDGET_MS:g} ms (20x)"
    )
    per_tick_ms = floor_ms / rate
    transport_ms = 1e3 * loopback_floor(2000, args.repeat) * frames / simulated_s / rate
    print(
        f"  {'loopback send + receive of each frame':48s} {transport_ms:6.3f} ms per tick\n"
        f"  {'floor of the boards work per tick':48s} {per_tick_ms + transport_ms:6.3f} ms, "
        f"against a target of {TICK_BUDGET_MS:g} ms"
    )


if __name__ == "__main__":
    main()
