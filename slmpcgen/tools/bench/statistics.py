"""The statistics of ``slmpcgen bench``: for every step the minimum over the ``repeat`` replays
is kept (it removes preemption and interrupts of a shared machine, not the step-to-step
differences of the QPs); medians, percentiles and maxima are over those per-step times. They go
into a :class:`BenchResult` with the C inputs' deviation from the reference's, which
:func:`failures` judges against :func:`input_tolerance`."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.bench.harness import STAGES, STATUS_NAMES, CReplay, Machine
from slmpcgen.tools.bench.recording import Recording

#: Tolerance of ``max |u_C - u_ref| / max(1, |u_ref|)``, the replayed C inputs against the
#: recorded reference inputs, above which ``slmpcgen bench`` fails (exit 1). The reference is
#: another solver, OSQP's Python interface stopped at ``eps`` 1e-5, and on these QPs its own
#: error is most of the difference. Measured (``--repeat 1``; both backends, double and float32,
#: on the four examples): at most 0.17 over the first 200 steps (cart-pole, osqp float32; 0.04
#: VSA chain, active_set double; 0.021 VSA, active_set double) and 0.29 over whole references
#: (cart-pole, active_set double, step 240: cond(P) 1.1e6, the C within 1e-9 of OSQP solved to
#: eps 1e-11, the reference 0.29 off it). 1.0 leaves a margin of 3.4 and fails a C input off by
#: its own size (a wrong sign, a held or garbage input); the fine check of the C's solver is
#: ``slmpcgen validate`` (1e-6 against the same algorithm on the same QP).
INPUT_TOLERANCE = 1.0
#: The same for a double build whose reference is the C's own numpy twin (backend ``ipm``):
#: the same method in the same precision, so the C's inputs must agree far closer. They are
#: not bitwise equal: the summation orders differ, and where the stage-wise QP is flat the
#: stopping bound (tol 1e-10 of the scale on residuals and gap) leaves the increments free
#: well above rounding. Measured over whole references (``--repeat 1``): 1.1e-14 double
#: pendulum, 1.7e-13 cart-pole, 1.9e-6 SEA arm, 3.5e-5 VSA; 1e-3 leaves a margin of 30. A float
#: build against the double twin keeps :data:`INPUT_TOLERANCE` (measured up to 0.14: float's
#: stopping bound is 1e-5 of the scale).
TWIN_TOLERANCE = 1e-3


def input_tolerance(result: BenchResult) -> float:
    """The tolerance ``result``'s inputs are judged by: :data:`TWIN_TOLERANCE` for a double
    build against its twin, else :data:`INPUT_TOLERANCE`."""
    if result.reference_solver == "ipm" and result.precision == "double":
        return TWIN_TOLERANCE
    return INPUT_TOLERANCE


@dataclass(frozen=True)
class Percentiles:
    """Median, 90th and 99th percentile and maximum of per-step samples (their unit)."""

    median: float
    p90: float
    p99: float
    max: float

    @classmethod
    def of(cls, samples: Array) -> Percentiles:
        """The statistics of ``samples`` (percentiles interpolated linearly, numpy's default).

        Parameters
        ----------
        samples
            One value per step.

        Returns
        -------
        Percentiles
        """
        values = np.asarray(samples, dtype=float)
        return cls(median=float(np.median(values)), p90=float(np.percentile(values, 90)),
                   p99=float(np.percentile(values, 99)), max=float(values.max()))


@dataclass(frozen=True)
class TimingRow:
    """One line of the timing table: per-step times in seconds.

    Attributes
    ----------
    worst_step
        The step of the maximum (step 0 runs with cold caches and, for the reference, sets up
        OSQP).
    over_sample_time
        Steps that took longer than the sample time.
    """

    label: str
    seconds: Percentiles
    worst_step: int
    over_sample_time: int

    @classmethod
    def of(cls, label: str, seconds: Array, sample_time: float) -> TimingRow:
        """The row of per-step times ``seconds``."""
        return cls(label, Percentiles.of(seconds), int(np.argmax(seconds)),
                   int(np.count_nonzero(seconds > sample_time)))


@dataclass(frozen=True)
class BenchResult:
    """Everything ``slmpcgen bench`` measured and prints.

    Attributes
    ----------
    rows
        The C stages (:data:`STAGES`), their per-step sum, the whole C step and the reference
        step, each as per-step minima over the replays.
    ratio
        Median reference step over median C step.
    max_input_deviation
        ``max |u_C - u_ref| / max(1, |u_ref|)`` over steps and inputs: the replayed C inputs
        against the recorded reference inputs (they differ by the solver tolerance: both
        OSQPs stop at ``eps`` from different scalings and warm starts).
    """

    model: str
    model_file: str
    reference_file: str
    backend: str
    steps: int
    repeat: int
    sample_time: float
    n_var: int
    n_con: int
    workspace_bytes: int
    solver_bytes: int
    machine: Machine
    rows: tuple[TimingRow, ...]
    ratio: float
    c_iterations: Percentiles
    reference_iterations: Percentiles
    c_statuses: tuple[tuple[str, int], ...]
    reference_statuses: tuple[tuple[str, int], ...]
    max_input_deviation: float
    recording: Recording
    replay: CReplay
    precision: str = "double"
    mode: str = "slmpc"
    #: ``mpc.formulation`` of the build: ``condensed`` or ``sparse``.
    formulation: str = "condensed"
    #: The reference's QP solver (``osqp``, or ``ipm``: the C's numpy twin).
    reference_solver: str = "osqp"

    def row(self, label: str) -> Percentiles:
        """The statistics of the row named ``label``."""
        for r in self.rows:
            if r.label == label:
                return r.seconds
        raise KeyError(label)


def summarize(spec: ModelSpec, model_file: str, reference_file: str, recording: Recording,
              replay: CReplay, machine: Machine, workspace_bytes: int,
              solver_bytes: int, backend: str) -> BenchResult:
    """Per-step minima over the replays, then their statistics, into a :class:`BenchResult`."""
    stages = replay.stage_ns.min(axis=0) * 1e-9  # (steps, 4)
    total = replay.stage_ns.sum(axis=2).min(axis=0) * 1e-9
    step = replay.step_ns.min(axis=0) * 1e-9
    ref = recording.seconds.min(axis=0)
    ts = spec.mpc.sample_time
    rows = (*(TimingRow.of(name, stages[:, i], ts) for i, name in enumerate(STAGES)),
            TimingRow.of("sum of stages", total, ts), TimingRow.of("step", step, ts),
            TimingRow.of("feedback", replay.feedback_ns.min(axis=0) * 1e-9, ts),
            TimingRow.of("step, one replay", replay.step_ns[0] * 1e-9, ts),
            TimingRow.of("reference step", ref, ts))
    width = np.maximum(np.abs(recording.u), 1.0)
    deviation = float(np.max(np.abs(replay.u - recording.u) / width))
    c_status = Counter(STATUS_NAMES.get(int(c), f"code {int(c)}") for c in replay.codes)
    layout = make_layout(spec)
    step_median = Percentiles.of(step).median
    return BenchResult(
        model=spec.name, model_file=model_file, reference_file=reference_file,
        backend=backend,
        steps=recording.steps, repeat=int(recording.seconds.shape[0]),
        sample_time=spec.mpc.sample_time, n_var=layout.n_var, n_con=layout.n_con,
        workspace_bytes=workspace_bytes, solver_bytes=solver_bytes, machine=machine,
        rows=rows, ratio=Percentiles.of(ref).median / step_median if step_median > 0
        else math.inf,
        c_iterations=Percentiles.of(replay.iterations),
        reference_iterations=Percentiles.of(recording.iterations),
        c_statuses=tuple(sorted(c_status.items())),
        reference_statuses=tuple(sorted(Counter(recording.statuses).items())),
        max_input_deviation=deviation, recording=recording, replay=replay)


def failures(result: BenchResult) -> tuple[str, ...]:
    """Why ``slmpcgen bench`` fails (exit 1) on ``result``, empty when it passes: the C inputs
    differ from the reference's beyond :func:`input_tolerance` (or are not finite), or a replayed
    C step returned an error status (a negative code; a step at the iteration limit applies its
    iterate and is not an error)."""
    reasons = []
    tolerance = input_tolerance(result)
    if not result.max_input_deviation <= tolerance:
        reasons.append(f"the C inputs differ from the reference's by "
                       f"{result.max_input_deviation:.2g} > {tolerance:g}")
    errors = int(np.count_nonzero(np.asarray(result.replay.codes) < 0))
    if errors:
        reasons.append(f"{errors} of {result.steps} C steps returned an error status")
    return tuple(reasons)
