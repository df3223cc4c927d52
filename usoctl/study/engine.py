"""Running a study's cases on Dask ``distributed``: a local cluster or any scheduler.

Default: a :class:`distributed.LocalCluster` with one worker process per core (one thread
each), started and stopped here. With ``scheduler`` (``tcp://host:8786``) or
``scheduler_file`` the same cases run on any Dask cluster (``dask scheduler`` plus
``dask worker``, or ``dask-jobqueue`` on Slurm); the workers need usoctl installed. Every
worker first warms the compiled tick (:class:`WarmUp`: one short case through the public API).

Rows go to the results table (:class:`usoctl.study.store.ResultStore`) as cases finish; the
cases that already have a row are skipped, so a rerun after a kill (or a lost worker: Dask
runs its cases again elsewhere) completes the table. Ctrl-C stops cleanly: the cases still
queued are cancelled, the rows written so far stay, the cluster is closed.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from distributed import WorkerPlugin

from ..errors import ConfigError
from .runner import run_case
from .spec import Study
from .store import ResultStore


def warm_up(study: Study) -> float:
    """Compile (or load from numba's cache) the tick's kernels: the study's first case that
    runs (of its first three), through the public API; returns the time it took [s]."""
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="usoctl-warm-up-") as folder:
        for index in range(min(3, study.runs)):
            if run_case(study, index, Path(folder) / str(index))["status"] != "invalid":
                break
    return time.perf_counter() - started


class WarmUp(WorkerPlugin):
    """A Dask worker plugin: import usoctl and warm the compiled tick once per worker.

    Args:
        study: The study (its first case is the warm-up).
    """

    name = "usoctl-warm-up"

    def __init__(self, study: Study):
        self.study = study

    def setup(self, worker: Any) -> None:
        warm_up(self.study)


def case_task(study: Study, index: int) -> dict[str, Any]:
    """One case on a worker, in a scratch folder of the worker's own (removed after the
    audit)."""
    with tempfile.TemporaryDirectory(prefix="usoctl-study-") as scratch:
        row = run_case(study, index, Path(scratch) / f"case_{index}")
    row["worker"] = f"{os.uname().nodename}:{os.getpid()}"
    return row


@dataclass
class Progress:
    """A progress line: done of total, rate, time left. On a terminal it is rewritten in
    place; else one line per update (at most one per ``every_s``)."""

    total: int
    done: int
    out: Any = sys.stderr
    every_s: float = 2.0

    def __post_init__(self) -> None:
        self.started = time.perf_counter()
        self.new = 0
        self._last = 0.0
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())

    def line(self) -> str:
        elapsed = time.perf_counter() - self.started
        rate = self.new / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        left_text = f"{left:.0f} s left" if left == left else "time left unknown"
        return f"study: {self.done}/{self.total} cases, {rate:.2f} cases/s, {left_text}"

    def update(self, final: bool = False) -> None:
        now = time.perf_counter()
        if not final and not self.tty and now - self._last < self.every_s:
            return
        self._last = now
        if self.tty:
            self.out.write("\r" + self.line().ljust(72) + ("\n" if final else ""))
        else:
            self.out.write(self.line() + "\n")
        self.out.flush()

    def case_done(self) -> None:
        self.done += 1
        self.new += 1
        self.update()


def make_client(
    workers: int | None = None,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
) -> Any:
    """A Dask client: of a new local cluster (``workers`` processes, default one per core),
    or of the scheduler at ``scheduler`` or named in ``scheduler_file``.

    Raises:
        ConfigError: both a scheduler and a scheduler file, workers with a scheduler, workers
            < 1, or the scheduler cannot be reached (the key names the argument).
    """
    from distributed import Client, LocalCluster

    if scheduler and scheduler_file:
        raise ConfigError(
            "a scheduler address and a scheduler file exclude each other; give one",
            key="scheduler_file",
        )
    if workers is not None and (scheduler or scheduler_file):
        raise ConfigError(
            "a number of workers is for the local cluster; a scheduler has its own workers",
            key="workers",
        )
    if workers is not None and workers < 1:
        raise ConfigError(f"{workers} not allowed; allowed: a whole number >= 1", key="workers")
    try:
        if scheduler:
            return Client(scheduler, timeout="20s")
        if scheduler_file:
            return Client(scheduler_file=scheduler_file, timeout="20s")
    except OSError as e:
        where = scheduler or scheduler_file
        key = "scheduler" if scheduler else "scheduler_file"
        raise ConfigError(f"cannot reach the Dask scheduler {where!r}: {e}", key=key) from e
    n = workers or os.cpu_count() or 1
    # The worker processes are started with Ctrl-C ignored (they keep it across their exec):
    # a terminal's Ctrl-C goes to the whole process group, and this process alone stops the
    # study (cancels the cases, closes the cluster) instead of each worker printing its own.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            host="127.0.0.1",
            silence_logs=logging.ERROR,  # not the workers' warnings of cancelled cases
        )
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    return Client(cluster)


def run_study(
    study: Study,
    out: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
    progress_out: Any = sys.stderr,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run every case of ``study`` that has no row yet in ``out``'s results table.

    Args:
        study: The study.
        out: The output folder (the results table, the report).
        workers: Local worker processes (default: one per core); not with a scheduler.
        scheduler: A Dask scheduler's address, ``tcp://host:port``.
        scheduler_file: A Dask scheduler file.
        progress_out: Where the progress line goes.
        on_row: Called with every new row (after it was committed).

    Returns:
        ``{"total", "skipped", "ran", "interrupted", "wall_s", "workers", "failed"}``;
        ``failed``: the cases whose task failed on the cluster (a worker lost on it more
        often than Dask retries): no row, so a rerun tries them again.
    """
    from distributed import as_completed

    store = ResultStore(out, study)
    done = store.done()
    todo = [i for i in range(study.runs) if i not in done]
    started = time.perf_counter()
    report: dict[str, Any] = {
        "total": study.runs,
        "skipped": len(done),
        "ran": 0,
        "interrupted": False,
        "workers": 0,
        "failed": [],
    }
    progress = Progress(study.runs, len(done), progress_out)
    if not todo:
        store.close()
        report["wall_s"] = 0.0
        return report
    client = None
    futures: list[Any] = []
    try:
        client = make_client(workers, scheduler, scheduler_file)
        client.register_plugin(WarmUp(study), name=WarmUp.name)
        report["workers"] = len(client.scheduler_info()["workers"])
        futures = client.map(case_task, [study] * len(todo), todo, pure=False)
        index_of = {f.key: i for f, i in zip(futures, todo, strict=True)}
        progress.started = time.perf_counter()  # the rate of the cases, not of the start-up
        for future, row in as_completed(futures, with_results=True, raise_errors=False):
            if isinstance(row, BaseException):  # the worker died on it (Dask's retries too)
                report["failed"].append(index_of[future.key])
                progress.out.write(f"study: case {index_of[future.key]} failed: {row!r}\n")
                continue
            store.append(row)
            report["ran"] += 1
            progress.case_done()
            if on_row is not None:
                on_row(row)
    except KeyboardInterrupt:
        report["interrupted"] = True
    finally:
        for f in futures:
            f.cancel()
        store.close()
        if client is not None:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None and not (scheduler or scheduler_file):
                cluster.close()
        progress.update(final=True)
    report["wall_s"] = time.perf_counter() - started
    return report
