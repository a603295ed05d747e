"""The recording of ``slmpcgen bench``: the numpy reference controller runs the closed loop
against the nonlinear plant (:func:`slmpcgen.tools.simulate.simulate`) on the model's reference.
Every step records the measured state ``x_k``, the preview ``r[k+1..k+N]``, the previous input
``u_{k-1}`` and the reference's own step time (``time.perf_counter`` around
``ReferenceController.step``, as ``simulate`` measures it). The same recorded steps are then
replayed ``repeat - 1`` more times through a fresh reference controller (``u_prev`` set to the
recorded input each step), so both sides get ``repeat`` samples of every step; the recording is
written in the binary layout the C harness reads (:func:`write_recording`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import cast

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.condensed import ReferenceController, StepResult
from slmpcgen.formulations.condensed_ltv import LtvReferenceController, LtvStepResult
from slmpcgen.formulations.registry import formulation as formulation_of
from slmpcgen.formulations.sparse import SparseReferenceController, SparseStepResult
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import FormulationKind, Mode, ModelSpec
from slmpcgen.tools.bench.errors import BenchError
from slmpcgen.tools.simulate import Reference, initial_conditions, simulate
from slmpcgen.tools.simulate import find_reference as find_reference  # re-exported

#: First bytes of a recording file (see the harness template for the layout).
MAGIC = b"SLMPCB1\0"

Progress = Callable[[Iterable[int]], Iterator[int]]


@dataclass(frozen=True)
class Recording:
    """The reference closed loop, step by step: what both replays use.

    Attributes
    ----------
    u_init
        The input applied before the first step (``u_{-1}``, the spec's initial input).
    x
        ``(steps, nx)``: the state measured at step ``k``.
    preview
        ``(steps, N, ny)``: the references at ``k+1..k+N``.
    u_prev
        ``(steps, nu)``: the input applied at ``k-1`` (``u_init`` at ``k = 0``).
    u
        ``(steps, nu)``: the input the reference controller returned at step ``k``.
    iterations
        ``(steps,)``: the reference OSQP's iterations.
    statuses
        The reference OSQP's status of every step.
    seconds
        ``(repeat, steps)``: the reference's step times: the closed loop, then the replays.
    """

    u_init: Array
    x: Array
    preview: Array
    u_prev: Array
    u: Array
    iterations: Array
    statuses: tuple[str, ...]
    seconds: Array

    @property
    def steps(self) -> int:
        """Number of recorded steps."""
        return int(self.x.shape[0])


@dataclass(frozen=True)
class _Prefix(Reference):
    """The first steps of a reference whose previews still look into the whole reference, so a
    short run is exactly the beginning of the full one."""

    full: Reference | None = None

    def preview(self, k: int, horizon: int) -> Array:
        assert self.full is not None
        return self.full.preview(k, horizon)


def truncate(reference: Reference, steps: int | None) -> Reference:
    """The first ``steps`` samples of ``reference`` (all when ``None``), previews unchanged.

    Raises
    ------
    BenchError
        ``steps`` is not between 1 and the reference's length.
    """
    n = len(reference.t)
    if steps is None or steps == n:
        return reference
    if not 1 <= steps <= n:
        raise BenchError(f"--steps {steps}: the reference has {n} steps")
    inputs = None if reference.inputs is None else reference.inputs[:steps]
    return _Prefix(t=reference.t[:steps], values=reference.values[:steps], inputs=inputs,
                   full=reference)


class _Recorder:
    """A reference controller that records what every step received and took."""

    def __init__(self, inner: AnyReferenceController) -> None:
        self.inner = inner
        self.x: list[Array] = []
        self.preview: list[Array] = []
        self.u_prev: list[Array] = []
        self.seconds: list[float] = []
        self.results: list[StepResult | LtvStepResult | SparseStepResult] = []

    def reset(self, u_prev: Array) -> None:
        self.inner.reset(u_prev)

    def step(self, x: Array, preview: Array) -> StepResult | LtvStepResult | SparseStepResult:
        self.x.append(np.array(x, dtype=float))
        self.preview.append(np.array(preview, dtype=float))
        self.u_prev.append(self.inner.u_prev.copy())
        start = time.perf_counter()
        result = self.inner.step(x, preview)
        self.seconds.append(time.perf_counter() - start)
        self.results.append(result)
        return result


def closed_loop_qps(spec: ModelSpec, model: NumericModel,
                    reference: Reference) -> tuple[CondensedQP, ...]:
    """The condensed QP of every step of the reference closed loop on ``reference`` (realistic
    QPs, for solver tests and timings)."""
    x0, u0 = initial_conditions(spec)
    recorder = _Recorder(ReferenceController(spec, model=model))
    simulate(spec, model, recorder, reference, x0, u0)
    return tuple(r.qp for r in recorder.results if isinstance(r.qp, CondensedQP))


#: The numpy reference controllers a recording runs (one per formulation).
AnyReferenceController = ReferenceController | LtvReferenceController | SparseReferenceController


def reference_controller(spec: ModelSpec, model: NumericModel, mode: Mode = "slmpc",
                         kind: FormulationKind = "condensed") -> AnyReferenceController:
    """The numpy reference of the generated controller's formulation."""
    return cast(AnyReferenceController, formulation_of(mode, kind).reference(spec, model))


def record(spec: ModelSpec, model: NumericModel, reference: Reference, repeat: int = 1,
           progress: Progress | None = None, mode: Mode = "slmpc",
           kind: FormulationKind = "condensed") -> Recording:
    """Run the reference closed loop on ``reference`` and record every step, then replay the
    recorded steps ``repeat - 1`` times through a fresh reference controller for more timings.

    Parameters
    ----------
    spec, model
        The validated model and its numeric functions.
    reference
        The reference on the controller's grid: one step per sample.
    repeat
        Number of timing samples of every step (the closed loop is the first).
    progress
        Wraps the closed loop's step iterator (a progress bar), or ``None``.

    Returns
    -------
    Recording
    """
    x0, u0 = initial_conditions(spec)
    recorder = _Recorder(reference_controller(spec, model, mode, kind))
    simulate(spec, model, recorder, reference, x0, u0, progress=progress)
    recording = Recording(
        u_init=np.array(u0, dtype=float), x=np.array(recorder.x),
        preview=np.array(recorder.preview), u_prev=np.array(recorder.u_prev),
        u=np.array([r.u for r in recorder.results]),
        iterations=np.array([r.iterations for r in recorder.results]),
        statuses=tuple(r.status for r in recorder.results),
        seconds=np.array([recorder.seconds]))
    replays = [replay_reference(spec, model, recording, mode, kind) for _ in range(repeat - 1)]
    return replace(recording, seconds=np.vstack([recording.seconds, *replays]))


def replay_reference(spec: ModelSpec, model: NumericModel, recording: Recording,
                     mode: Mode = "slmpc", kind: FormulationKind = "condensed") -> Array:
    """Time the reference controller on the recorded steps (previous input set each step, the
    OSQP warm start carried over as in the closed loop).

    Returns
    -------
    Array
        ``(steps,)``: seconds of each ``ReferenceController.step``.
    """
    controller = reference_controller(spec, model, mode, kind)
    controller.reset(recording.u_init)
    seconds = np.zeros(recording.steps)
    for k in range(recording.steps):
        controller.u_prev = recording.u_prev[k].copy()
        start = time.perf_counter()
        controller.step(recording.x[k], recording.preview[k])
        seconds[k] = time.perf_counter() - start
    return seconds


def write_recording(path: Path, recording: Recording) -> None:
    """Write ``recording`` in the harness's binary layout (native byte order): :data:`MAGIC`,
    int32 ``nx, nu, ny, N, steps``, ``u_init``, then per step ``x``, ``r`` (row-major) and
    ``u_prev`` as doubles."""
    steps, horizon, ny = recording.preview.shape
    nx, nu = recording.x.shape[1], recording.u_prev.shape[1]
    rows = np.hstack([recording.x, recording.preview.reshape(steps, horizon * ny),
                      recording.u_prev])
    with open(path, "wb") as handle:
        handle.write(MAGIC)
        handle.write(np.array([nx, nu, ny, horizon, steps], dtype=np.int32).tobytes())
        handle.write(np.ascontiguousarray(recording.u_init, dtype=np.float64).tobytes())
        handle.write(np.ascontiguousarray(rows, dtype=np.float64).tobytes())
