"""The metrics object of `escooter run` (see its ``--help``): the plant's own results,
every node's counters, what the recorder saw on the buses, the CPU per tick of every
process and what the hypervisor took, read after the run from the nodes' result files."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from escooter.emergencies import NO_KEY, JudgedEmergencies, judge_emergencies
from escooter.host_steal import StealMonitor
from escooter.keys import KeyFileError, Security
from escooter.process_cpu import CpuMonitor
from escooter.recorder import Recording, latched_faults
from firmware.boards.base import IO, VEHICLE
from firmware.runtime.bus import BusSpec
from firmware.runtime.stats import percentile

if TYPE_CHECKING:  # the launcher imports this module
    from escooter.launch import Child, LaunchConfig

log = logging.getLogger(__name__)

DEFAULT_BITRATE = 1_000_000  # a SPEC without one: CAN's highest standard bitrate


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_metrics(
    config: LaunchConfig,
    specs: Mapping[str, BusSpec],
    recording: Recording,
    children: Sequence[Child],
    steal: StealMonitor,
    cpu: CpuMonitor,
) -> dict[str, Any]:
    """The run's metrics object (see `escooter run --help`)."""
    plant = _read_json(config.log_dir / "plant.json") or {}
    metrics: dict[str, Any] = dict(plant.get("metrics") or {})
    lost = bad = repeated = misses = 0
    for child in children:
        stats = (_read_json(config.log_dir / f"{child.name}.json") or {}).get("stats") or {}
        lost += sum(stats.get("lost", {}).values())
        for reasons in stats.get("bad", {}).values():
            for reason, count in reasons.items():
                if reason == "repeated":
                    repeated += count
                else:
                    bad += count
        misses += sum(stats.get("deadline_misses", {}).values())
    jitter = None
    period = plant.get("control_period_s")
    if config.mode == "realtime" and period and len(recording.torque_cmd_times) > 1:
        times = recording.torque_cmd_times
        intervals = [b - a for a, b in zip(times, times[1:], strict=False)]
        jitter_s = percentile([abs(dt - period) for dt in intervals], 0.99)
        jitter = None if jitter_s is None else 1e3 * jitter_s
    bus_load = None
    span = recording.last.get(VEHICLE, 0.0) - recording.first.get(VEHICLE, 0.0)
    if config.mode == "lockstep" and period:
        # Lock-step runs faster than the wall clock: load is per second of simulated time.
        span = recording.frames.get("PLANT_TICK", 0) * period
    bitrate = specs[VEHICLE].bitrate or DEFAULT_BITRATE
    if span > 0:
        bus_load = 100.0 * recording.vehicle_bits / span / bitrate
    judged = _judged_emergencies(config, recording)
    cpu_per_tick = None
    window = plant.get("run_window")
    if window and period and plant.get("simulated_s"):
        cpu_per_tick = cpu.per_tick_ms(*window, round(plant["simulated_s"] / period))
    metrics.update(
        mode=config.mode,
        frames=dict(sorted(recording.frames.items())),
        unknown_frames=sum(recording.unknown.values()),
        # Every EMCY frame a board sent (its MAC verifies): [time stamp, EMCY message, error
        # code]; the boards whose last EMCY is a fault never cleared (a safety stop):
        # {EMCY message: code}; and the frames on EMCY IDs no board sent: [time stamp, EMCY
        # message, the code claimed, why refused] (escooter/emergencies.py).
        emergencies=[list(e) for e in judged.genuine],
        latched_faults=latched_faults(judged.genuine),
        unauthenticated_emergencies=[list(e) for e in judged.suspicious],
        emergencies_authenticated=judged.authenticated,
        recorder_dropped=sum(recording.dropped.values()),
        lost_frames=lost,
        bad_frames=bad,
        repeated_frames=repeated,
        deadline_misses=misses,
        resends=plant.get("resends"),
        drive_misses=plant.get("drive_misses"),
        latency_ms=plant.get("latency_ms", {"p50": None, "p99": None, "max": None}),
        period_jitter_ms=jitter,
        bus_load_percent=bus_load,
        bus_bitrate=bitrate,
        realtime_factor=plant.get("realtime_factor"),
        # Every node's CPU ms per tick over the plant's run, start-up excluded, and "total".
        cpu_ms_per_tick=cpu_per_tick,
        plant_finished=plant.get("finished"),
        # What the hypervisor took (escooter/host_steal.py): None where the kernel does
        # not count it; the stalls as [time stamp, CPU, ms].
        host_steal_ms=steal.total_ms,
        host_stalls=[[s.at, s.cpu, s.ms] for s in steal.reported()],
        nodes={c.name: {"pid": c.pid, "exit_code": c.exit_code} for c in children},
        logs={role: str(config.log_dir / f"{role}.log") for role in (VEHICLE, IO)},
    )
    return metrics


def _judged_emergencies(config: LaunchConfig, recording: Recording) -> JudgedEmergencies:
    """The run's EMCY frames sorted by their MAC with the key its nodes were given."""
    try:
        key = Security.from_options(config.secoc_key, config.no_auth).key
    except KeyFileError as error:
        # The nodes read it at their start; gone since, no frame can be verified, and none
        # is taken for a board's word.
        log.warning("the run's EMCY frames cannot be verified: %s", error)
        judged = JudgedEmergencies(authenticated=True)
        judged.suspicious = [(*e, NO_KEY) for e in recording.emergencies]
        return judged
    return judge_emergencies(recording.emergency_frames, key, config.mode == "realtime")
