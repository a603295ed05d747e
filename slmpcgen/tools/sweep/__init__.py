"""``slmpcgen sweep``: Monte-Carlo closed loops with drawn plant parameters and initial states.

The pipeline: the options -> :class:`SweepSettings`; the model, reference, plant and draws ->
a :class:`~slmpcgen.tools.sweep.runs.SweepJob` (the generated C built once here and carried as
bytes, :mod:`~slmpcgen.tools.sweep.payload`); the runs on an executor
(:mod:`~slmpcgen.tools.sweep.execute`: this process or Dask); the rows -> CSV, summary and
histogram (:mod:`~slmpcgen.tools.sweep.report`). A run's draws come from the seed and its index
alone (:mod:`~slmpcgen.tools.sweep.draws`), so the rows do not depend on the executor.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from slmpcgen.codegen.creal import PRECISIONS
from slmpcgen.codegen.emit import generate
from slmpcgen.model.numeric import initial_conditions
from slmpcgen.model.plant import PlantSpec, with_options
from slmpcgen.model.spec import Backend, Mode, ModelSpec, Precision, load_spec
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import find_reference, load_reference
from slmpcgen.tools.sweep.draws import SweepOptionError, Vary, check_unique, draw_runs, parse_vary
from slmpcgen.tools.sweep.execute import (
    Progress,
    default_workers,
    import_dask,
    run_dask,
    run_serial,
)
from slmpcgen.tools.sweep.payload import ControllerPayload, make_payload
from slmpcgen.tools.sweep.runs import RunRow, SweepJob

#: The generated C (built once, carried to every worker) or the numpy reference controller.
ControllerKind = Literal["c", "reference"]
#: Runs of one sweep (each row is a few hundred bytes; each run seconds of work).
MAX_RUNS = 1_000_000

__all__ = ["MAX_RUNS", "RunRow", "SweepOptionError", "SweepResult", "SweepSettings",
           "run_sweep"]


@dataclass(frozen=True)
class SweepSettings:
    """What ``slmpcgen sweep`` was asked (also what the replay commands repeat)."""

    model: str
    runs: int
    reference: str | None = None
    duration: float | None = None
    hold_last: bool = False
    seed: int = 0
    vary: tuple[str, ...] = ()
    mismatch: tuple[str, ...] = ()
    noise: tuple[str, ...] = ()
    delay: int | None = None
    controller: ControllerKind = "c"
    mode: Mode | None = None
    backend: Backend | None = None
    precision: Precision | None = None
    workers: int | None = None  # 0: in this process; None: one per core
    scheduler: str | None = None


@dataclass(frozen=True)
class SweepResult:
    """The rows of every run, in run order, and what produced them."""

    settings: SweepSettings
    spec: ModelSpec
    reference: str  # the reference CSV used
    plant: PlantSpec  # the effects every run shares
    varies: tuple[Vary, ...]
    label: str  # the controller
    where: str  # the executor
    steps: int
    duration: float  # simulated seconds per run
    rows: tuple[RunRow, ...]
    seconds: float  # wall time of the runs
    payload_bytes: int  # the controller's payload (0 for the numpy reference)

    @property
    def errors(self) -> tuple[RunRow, ...]:
        return tuple(r for r in self.rows if r.status == "error")

    @property
    def failed(self) -> tuple[RunRow, ...]:
        return tuple(r for r in self.rows if r.status == "failed")


def run_sweep(settings: SweepSettings, progress: Progress | None = None) -> SweepResult:
    """Run the sweep of ``settings``: every input is checked (and Dask imported) before the C
    is built or any run starts.

    Raises
    ------
    SlmpcgenError
        A bad model file, reference or option, Dask missing or unreachable, the C not building.
        A run that stops is not an error here: its row says why.
    """
    if settings.scheduler is not None and settings.workers is not None:
        raise SweepOptionError("--workers and --scheduler exclude each other (a scheduler's "
                               "cluster has its own workers)")
    serial = settings.workers == 0 and settings.scheduler is None
    if not serial:
        import_dask()
    spec = load_spec(settings.model)
    reference_path = find_reference(settings.model, spec, settings.reference)
    reference = load_reference(reference_path, spec, settings.duration, settings.hold_last)
    varies = tuple(parse_vary(v, spec) for v in settings.vary)
    check_unique(varies)
    plant = with_options(spec.plant, dict(spec.parameters), spec.states, settings.mismatch,
                         settings.noise, settings.delay)
    x0, u0 = initial_conditions(spec)
    draws = draw_runs(settings.runs, settings.seed, varies, spec, plant, x0)
    mode = settings.mode or spec.mpc.mode
    payload: ControllerPayload | None = None
    label = "reference controller (numpy + osqp)"
    if settings.controller == "c":
        with tempfile.TemporaryDirectory(prefix="slmpcgen-sweep-") as tmp:
            folder = Path(tmp) / spec.name
            real = None if settings.precision is None else PRECISIONS[settings.precision]
            generate(spec, folder, real=real, backend=settings.backend, mode=settings.mode)
            loaded = GeneratedController(folder, Path(tmp) / "build")
            payload = make_payload(loaded, folder)
        label = (f"generated C, {settings.precision or spec.codegen.precision} (cffi; built "
                 f"once, {payload.size / 1024:.0f} KiB to each worker)")
    if mode != "slmpc":
        label += f", mode {mode}"
    job = SweepJob(spec, reference, plant, x0, u0, mode, payload)
    start = time.perf_counter()
    if serial:
        rows = run_serial(job, draws, progress)
        where = "in this process, one run after the other"
    else:
        rows = run_dask(job, draws, progress, settings.workers, settings.scheduler)
        where = f"on the Dask scheduler {settings.scheduler}" if settings.scheduler is not None \
            else f"on a Dask LocalCluster of {settings.workers or default_workers()} processes"
    seconds = time.perf_counter() - start
    return SweepResult(settings, spec, str(reference_path), plant, varies, label, where,
                       len(reference.t), float(reference.t[-1]) if len(reference.t) else 0.0,
                       tuple(rows), seconds, payload.size if payload is not None else 0)
