"""One run of a sweep: the closed loop of one draw, measured into a :class:`RunRow`.

:func:`run_one` is what every executor calls (in this process or on a Dask worker) with the
same :class:`SweepJob`, so a row depends on the job and the draw only. The generated controller
travels inside the job as a :class:`~slmpcgen.tools.sweep.payload.ControllerPayload` and is
loaded once per process (:func:`~slmpcgen.tools.sweep.payload.controller`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import SlmpcgenError
from slmpcgen.formulations.choice import resolve
from slmpcgen.formulations.registry import formulation as formulation_of
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.plant import ParameterValue, PlantSpec
from slmpcgen.model.spec import Mode, ModelSpec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.plant import make_plant
from slmpcgen.tools.simulate import Controller, Reference, simulate
from slmpcgen.tools.sweep.draws import RunDraw
from slmpcgen.tools.sweep.payload import ControllerPayload, controller

#: ``ok``; ``failed``: some steps did not solve; ``error``: the run stopped (its message).
Status = Literal["ok", "failed", "error"]


@dataclass(frozen=True)
class SweepJob:
    """Everything a run needs, shipped once to every worker."""

    spec: ModelSpec
    reference: Reference
    plant: PlantSpec  # the fixed effects (the file's section and the options)
    x0: Array
    u0: Array
    mode: Mode
    payload: ControllerPayload | None  # None: the numpy reference controller

    @property
    def key(self) -> str:
        """What identifies the job's nominal model in a worker's cache."""
        return f"{self.spec.sha256}:{self.spec.name}"


@dataclass(frozen=True)
class RunRow:
    """The metrics of one run (``status`` "error": the run stopped, ``message`` says why)."""

    index: int
    seed: int
    values: tuple[tuple[str, float], ...]
    status: Status
    message: str
    steps: int
    failed_steps: int
    rmse: tuple[float, ...]
    max_error: tuple[float, ...]
    violation: tuple[float, ...]  # per constraint, on the plant
    #: Wall time of the run, of its controller steps and of building the plant's model (the
    #: rest is the plant's integration and the loop): measurements, never compared.
    seconds: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), compare=False)


_NOMINAL: dict[str, NumericModel] = {}


def nominal_model(job: SweepJob) -> NumericModel:
    """The job's nominal numpy model, built once per process."""
    model = _NOMINAL.get(job.key)
    if model is None:
        model = _NOMINAL[job.key] = NumericModel(build_symbolic(job.spec))
    return model


def run_plant(job: SweepJob, draw: RunDraw) -> PlantSpec:
    """The job's plant with the run's drawn parameters and seed."""
    changed = {p.name: p for p in job.plant.parameters}
    for name, value in draw.parameters:
        changed[name] = ParameterValue(name, value)
    return replace(job.plant, parameters=tuple(changed.values()), seed=draw.seed)


def run_one(job: SweepJob, draw: RunDraw) -> RunRow:
    """The closed loop of ``draw``; a run that stops (a diverging plant, a singular mass matrix,
    a plant model the drawn values break) is a row with status "error" and its message."""
    start = time.perf_counter()
    spec = job.spec
    x0 = np.array(job.x0, dtype=float)
    for state, value in draw.initial:
        x0[spec.states.index(state)] = value
    nan = (float("nan"),)
    try:
        nominal = nominal_model(job)
        chosen: Controller = controller(job.payload) if job.payload is not None else \
            formulation_of(job.mode, resolve(spec).mpc.formulation).reference(spec, nominal)
        built = time.perf_counter()
        plant = make_plant(spec, nominal, run_plant(job, draw))
        building = time.perf_counter() - built
        result = simulate(spec, nominal, chosen, job.reference, x0, job.u0, plant=plant)
    except (SlmpcgenError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        seconds = time.perf_counter() - start
        return RunRow(draw.index, draw.seed, draw.values, "error",
                      (str(exc) or type(exc).__name__).rstrip("."), len(job.reference.t), 0,
                      nan * spec.ny, nan * spec.ny, nan * len(spec.constraints),
                      (seconds, 0.0, 0.0))
    m = result.metrics
    seconds = time.perf_counter() - start
    control = float(result.step_seconds.sum())
    return RunRow(draw.index, draw.seed, draw.values, "failed" if m.failures else "ok", "",
                  len(result.t), m.failures, m.rmse, m.max_abs_error, m.max_violation,
                  (seconds, control, building))
