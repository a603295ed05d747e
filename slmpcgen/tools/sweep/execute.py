"""Where a sweep's runs execute: in this process, one after the other (``workers=0``), or on
Dask (a ``LocalCluster`` of processes, one worker per core and one thread each, or the user's
cluster at a scheduler address). Every executor calls :func:`~slmpcgen.tools.sweep.runs.run_one`
with the same job, and rows come back in run order whatever order they completed in.
"""

from __future__ import annotations

import logging
import os
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from slmpcgen.errors import SlmpcgenError, escaped
from slmpcgen.tools.sweep.draws import RunDraw
from slmpcgen.tools.sweep.runs import RunRow, SweepJob, run_one

Progress = Callable[[Iterable[int]], Iterator[int]]
INSTALL_HINT = "pip install 'slmpcgen[sweep]'"
#: Seconds to wait for a user's scheduler to answer.
CONNECT_TIMEOUT_S = 30


class SweepUnavailableError(SlmpcgenError):
    """Dask is not installed, or its scheduler cannot be reached."""


def _steps(progress: Progress | None, n: int) -> Iterable[int]:
    return progress(range(n)) if progress is not None else range(n)


def run_serial(job: SweepJob, draws: Sequence[RunDraw],
               progress: Progress | None = None) -> list[RunRow]:
    """Every run in this process, in order."""
    return [run_one(job, draws[i]) for i in _steps(progress, len(draws))]


def import_dask() -> Any:
    """``dask.distributed``, or a one-line error naming the extra to install."""
    try:
        import dask.distributed as distributed
    except ImportError:
        raise SweepUnavailableError(
            f"sweep runs on Dask, which is not installed: {INSTALL_HINT} (or run in this "
            "process with --workers 0)") from None
    return distributed


def default_workers() -> int:
    """One worker per core."""
    return max(1, os.cpu_count() or 1)


def run_dask(job: SweepJob, draws: Sequence[RunDraw], progress: Progress | None = None,
             workers: int | None = None, scheduler: str | None = None) -> list[RunRow]:
    """Every run as a Dask task: on a ``LocalCluster`` of ``workers`` processes (default: one
    per core) with one thread each, or on the cluster of ``scheduler`` (``tcp://HOST:PORT``).
    The job (model, reference, the controller's bytes) is scattered once to every worker."""
    distributed = import_dask()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepUnavailableError(f"--scheduler {escaped(scheduler, 80)}: cannot connect "
                                        f"({escaped(exc, 200)})") from None
        with client:
            return _submit(distributed, client, job, draws, progress)
    cluster = distributed.LocalCluster(
        n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
        dashboard_address=":0", silence_logs=logging.ERROR)
    with cluster, distributed.Client(cluster) as client:
        return _submit(distributed, client, job, draws, progress)


def _submit(distributed: Any, client: Any, job: SweepJob, draws: Sequence[RunDraw],
            progress: Progress | None) -> list[RunRow]:
    shared = client.scatter(job, broadcast=True)
    token = uuid.uuid4().hex[:12]  # keys unique on a shared scheduler
    futures = [client.submit(run_one, shared, draw, key=f"slmpcgen-run-{token}-{draw.index}",
                             pure=False) for draw in draws]
    rows: dict[int, RunRow] = {}
    completed = distributed.as_completed(futures)
    for _ in _steps(progress, len(futures)):
        row: RunRow = next(completed).result()
        rows[row.index] = row
    return [rows[d.index] for d in draws]
