"""Running a sweep: each run one `escooter sim` of the closed loop (`escooter.sim.run_scenario`
and `plant.metrics.compute_metrics`), in this process, on a local process pool, or on a Dask
distributed cluster, with a progress bar; rows go to results.csv as runs end.

Where a run executes changes nothing in its row: a run is its scenario document, built in
this process from the sweep file, and a worker only turns that into a Scenario and runs it.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from escooter.sweep.document import Document
from escooter.sweep.results import PARAM_PREFIX, ResultsFile
from escooter.sweep.spec import SweepSpec

log = logging.getLogger(__name__)


class WorkerError(RuntimeError):
    """A worker, not a run, failed (a process died, the cluster went away): the rows so far
    are on disk and the same command resumes."""


@dataclass(frozen=True)
class Task:
    """What a worker needs for one run: plain data, pickled to a process or a cluster."""

    index: int
    sample: int
    fields: dict[str, Any]
    document: Document
    name: str


@dataclass
class Outcome:
    """What a sweep did in this start."""

    total: int
    already_done: int  # rows found in results.csv at the start
    ran: int = 0
    fell: int = 0
    errors: int = 0
    wall_s: float = 0.0
    complete: bool = False
    error_messages: list[str] = field(default_factory=list)


class _Captured(logging.Handler):
    """The warnings one run logs, for its row; only those of the thread running it (a Dask
    worker runs several tasks at once, in threads)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            message = " ".join(record.getMessage().split())
            if message not in self.messages:
                self.messages.append(message)


@contextmanager
def _captured_warnings(exclusive: bool) -> Iterator[_Captured]:
    """Warnings go to the run's row. `exclusive` (a run in the sweep's own process) also
    keeps them off the terminal, where the progress bar is; in a worker process the handler
    alone keeps logging's last-resort output quiet."""
    root = logging.getLogger()
    handler = _Captured()
    saved = root.handlers[:]
    if exclusive:
        root.handlers = [handler]
    else:
        root.addHandler(handler)
    try:
        yield handler
    finally:
        if exclusive:
            root.handlers = saved
        else:
            root.removeHandler(handler)


def run_task(task: Task, exclusive_logging: bool = False) -> dict[str, Any]:
    """One run, its results row. A run that raises is a row with its error, not a failed
    sweep: the same run raises again, so resuming must not retry it for ever."""
    from escooter.sim import run_scenario
    from plant.metrics import compute_metrics
    from plant.scenario import from_dict

    row: dict[str, Any] = {"index": task.index, "sample": task.sample}
    row.update({PARAM_PREFIX + k: v for k, v in task.fields.items()})
    with _captured_warnings(exclusive_logging) as captured:
        try:
            scenario = from_dict(task.document, name=task.name)
            row["push_impulse_ns"] = sum(p.force_n * p.duration_s for p in scenario.pushes)
            row.update(compute_metrics(run_scenario(scenario), scenario))
            row["error"] = None
        except Exception as e:  # noqa: BLE001 - any failure of the run is its result
            row["error"] = " ".join(f"{type(e).__name__}: {e}".split())
    row["warnings"] = "; ".join(captured.messages) or None
    return row


def tasks(spec: SweepSpec, indices: Iterable[int]) -> list[Task]:
    out = []
    for i in indices:
        run = spec.run(i)
        out.append(Task(i, run.sample, run.fields, spec.document(run), spec.run_name(i)))
    return out


# --- executors: each yields rows as runs end ----------------------------------------------


def _in_process(todo: list[Task]) -> Iterator[dict[str, Any]]:
    for task in todo:
        yield run_task(task, exclusive_logging=True)


def _local_pool(todo: list[Task], workers: int) -> Iterator[dict[str, Any]]:
    # Workers forked from a forkserver that has imported the simulator once (seconds: the
    # filters' imports pull in scipy) and has no threads; a plain fork would copy this
    # process's threads (the progress bar's monitor) mid-state.
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["escooter.sim", "plant.metrics", __name__])
    else:
        context = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=context)
    try:
        futures = [pool.submit(run_task, t) for t in todo]
        for future in cf.as_completed(futures):
            try:
                row = future.result()
            except cf.process.BrokenProcessPool as e:
                raise WorkerError(f"a worker process died ({e}); the same command resumes") from e
            yield row
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(todo: list[Task], address: str, sweep_id: str) -> Iterator[dict[str, Any]]:
    try:
        from distributed import Client, as_completed
    except ModuleNotFoundError as e:
        raise WorkerError(
            "--dask needs the cluster extra: pip install -e '.[cluster]' (or scripts/bootstrap.sh)"
        ) from e
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError, ValueError) as e:
        raise WorkerError(
            f"cannot reach the Dask scheduler at {address}: {e}; start one with "
            "`dask scheduler` and give its tcp://HOST:PORT"
        ) from e
    try:
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError as e:
            raise WorkerError(
                f"the Dask scheduler at {address} has no workers after 60 s: start some with "
                f"`dask worker {address}` on hosts where escooter is installed"
            ) from e
        # Named keys: the same run keeps its key, and tasks of two sweeps never mix.
        keys = [f"escooter-sweep-{sweep_id}-{t.index}" for t in todo]
        futures = client.map(run_task, todo, key=keys)
        for future in as_completed(futures):
            try:
                row = future.result()
            except Exception as e:  # run_task returns a run's own errors: this is the cluster
                raise WorkerError(
                    f"the cluster lost a run ({type(e).__name__}: {e}); the same command resumes"
                ) from e
            future.release()
            yield row
    finally:
        client.close()


def executor(
    todo: list[Task], workers: int, dask_address: str | None, sweep_id: str
) -> Iterator[dict[str, Any]]:
    if not todo:
        return iter(())
    if dask_address is not None:
        return _dask(todo, dask_address, sweep_id)
    if workers == 1:
        return _in_process(todo)
    return _local_pool(todo, min(workers, len(todo)))


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    workers: int | None = None,
    dask_address: str | None = None,
) -> Outcome:
    """Run whatever runs of `spec` are not yet in out_dir/results.csv."""
    results = ResultsFile(out_dir / "results.csv", spec.sweep_id, spec.fields)
    done = results.open()
    outcome = Outcome(total=spec.total, already_done=len(done))
    earlier = results.rows.values()
    fell = sum(r.get("fell") == "true" and not r.get("error") for r in earlier)
    errors = sum(bool(r.get("error")) for r in earlier)
    todo = tasks(spec, (i for i in range(spec.total) if i not in done))
    if done:
        log.info("resuming: %d of %d runs already in %s", len(done), spec.total, results.path)
    bar = tqdm(
        total=spec.total,
        initial=len(done),
        unit="run",
        desc=spec.name,
        file=sys.stderr,
        disable=None,  # only on a terminal
        dynamic_ncols=True,
        smoothing=0.1,
        postfix={"fell": fell, "errors": errors},
    )
    start = time.monotonic()
    try:
        for row in executor(todo, workers or default_workers(), dask_address, spec.sweep_id):
            results.append(row)
            outcome.ran += 1
            if row["error"] is not None:
                outcome.errors += 1
                outcome.error_messages.append(f"run {row['index']}: {row['error']}")
            elif row.get("fell"):
                outcome.fell += 1
            bar.update(1)
            bar.set_postfix(fell=fell + outcome.fell, errors=errors + outcome.errors, refresh=False)
        outcome.complete = len(results.rows) == spec.total
        if outcome.complete:
            results.finish()
    finally:
        outcome.wall_s = time.monotonic() - start
        bar.close()
        results.close()
    return outcome
