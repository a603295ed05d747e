"""``slmpcgen compare``: SLMPC, LTV and the NMPC baseline on the same plant and reference.

Every controller runs the closed loop of :func:`slmpcgen.tools.simulate.simulate` from the model's
``simulation`` initial condition against the same nonlinear plant and the same resampled
reference, so the rows of the table differ only by the controller:

* ``slmpc``: the generated C of the SLMPC mode (``mpc.mode: slmpc``), compiled and loaded with
  cffi (:class:`slmpcgen.native.loader.GeneratedController`);
* ``ltv``: the generated C of the LTV mode (``mpc.mode: ltv``), loaded the same way;
* ``nmpc``: the NMPC baseline :class:`slmpcgen.tools.nmpc.NmpcController` (CasADi + IPOPT, the
  optional extra ``slmpcgen[nmpc]``); it imposes every constraint hard, a model file's soft
  constraints included.

The step time of each row is what :func:`~slmpcgen.tools.simulate.simulate` measures around
``controller.step``, i.e. what a Python user of that controller waits for: for the generated C
the cffi calls of its two phases, ``<name>_prepare`` and ``<name>_feedback`` (what
``<name>_step`` calls; argument conversion included, so it is an upper bound of the C step
itself, which ``slmpcgen bench`` times without Python); for the NMPC the IPOPT call plus
CasADi's evaluations and the warm-start shift. :data:`TIMED` says which. The feedback column is
the latency a robot sees, from the measurement to the input: the C's feedback call alone, the
NMPC's whole step.

The figure (:func:`write_figure`) is ``simulate``'s (slmpcgen/tools/figures.py) with one line
per controller: each output with its reference, each input with its bounds, each constraint's
margin, the solver status of every step. It returns the line data read back from the figure's
axes after saving, so a test can check that what was plotted is the run in the table.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import cast

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.codegen.emit import OutputError, generate
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Mode, ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController, StepOutput
from slmpcgen.tools.casadi_model import import_casadi
from slmpcgen.tools.figures import FigureData as FigureData  # re-exported, as are the next
from slmpcgen.tools.figures import FigureUnavailableError as FigureUnavailableError
from slmpcgen.tools.figures import check_output as check_output
from slmpcgen.tools.figures import require_matplotlib as require_matplotlib
from slmpcgen.tools.figures import write_closed_loops_figure
from slmpcgen.tools.simulate import (
    Controller,
    Metrics,
    SimulationResult,
    find_reference,
    initial_conditions,
    load_reference,
    simulate,
)

#: The controllers :func:`run_compare` knows, in the order of the table.
CONTROLLERS: tuple[str, ...] = ("slmpc", "ltv", "sqp", "nmpc")
#: Row labels (the SQP rows: one per iteration bound K, :func:`sqp_label`).
LABELS: dict[str, str] = {"slmpc": "SLMPC (generated C)", "ltv": "LTV (generated C)",
                          "nmpc": "NMPC (CasADi + IPOPT)"}
#: What the step time of each row measures (the feedback column: its feedback alone).
TIMED: dict[str, str] = {
    "slmpc": "cffi calls of <name>_prepare and <name>_feedback (argument conversion included)",
    "ltv": "cffi calls of <name>_prepare and <name>_feedback (argument conversion included)",
    "sqp": "cffi calls of <name>_prepare and <name>_feedback (argument conversion included)",
    "nmpc": "Python step (IPOPT via CasADi, warm-start shift included; all of it is feedback)",
}
#: The SQP row's iteration bound when the model file's mode is not sqp (the file's
#: mpc.sqp_iterations otherwise).
SQP_ITERATIONS = 3


def sqp_label(iterations: int) -> str:
    return f"SQP, K = {iterations} (generated C)"


def default_sqp_iterations(spec: ModelSpec) -> int:
    """The SQP row's K: the model file's ``mpc.sqp_iterations`` in mode sqp, else 3."""
    return spec.mpc.sqp_iterations if spec.mpc.mode == "sqp" else SQP_ITERATIONS
Progress = Callable[[str, Iterable[int]], Iterator[int]]


@dataclass(frozen=True)
class ControllerRun:
    """One controller's closed loop.

    Attributes
    ----------
    key
        ``"slmpc"``, ``"ltv"`` or ``"nmpc"``.
    label
        The row label (:data:`LABELS`).
    timed
        What its step times measure (:data:`TIMED`).
    result
        The closed loop.
    setup_seconds
        Wall time to make the controller (generate and compile the C, or build the NLP).
    loop_seconds
        Wall time of the closed loop, plant integration included.
    """

    key: str
    label: str
    timed: str
    result: SimulationResult
    setup_seconds: float
    loop_seconds: float
    #: The latency of each step from the measurement to the input: the generated C's
    #: ``<name>_feedback`` call (its ``<name>_prepare`` ran before the measurement), the NMPC's
    #: whole step.
    feedback_seconds: tuple[float, ...] = ()

    @property
    def feedback_median(self) -> float:
        values = self.feedback_seconds or tuple(self.result.step_seconds)
        return float(np.median(values)) if len(values) else 0.0


class _Phases:
    """A generated controller run as its two phases (what ``<name>_step`` is): prepare, then
    the timed feedback."""

    def __init__(self, inner: GeneratedController) -> None:
        self.inner = inner
        self.seconds: list[float] = []

    def reset(self, u_prev: Array) -> None:
        self.inner.reset(u_prev)
        self.seconds.clear()

    def step(self, x: Array, preview: Array) -> StepOutput:
        self.inner.prepare()
        start = time.perf_counter()
        out = self.inner.feedback(x, preview)
        self.seconds.append(time.perf_counter() - start)
        return out


@dataclass(frozen=True)
class CompareResult:
    """The runs of one comparison, in the order asked for."""

    spec: ModelSpec
    reference_file: str
    runs: tuple[ControllerRun, ...]

    def run(self, key: str) -> ControllerRun:
        """The run of controller ``key`` (KeyError when it was not run)."""
        for run in self.runs:
            if run.key == key:
                return run
        raise KeyError(key)


def run_compare(spec_path: str | Path, reference_csv: str | Path | None,
                duration: float | None = None,
                controllers: Sequence[str] = CONTROLLERS,
                progress: Progress | None = None, hold_last: bool = False,
                sqp_iterations: Sequence[int] = ()) -> CompareResult:
    """Run each of ``controllers`` (a subset of :data:`CONTROLLERS`, in that order) in closed
    loop on the model of ``spec_path`` and the reference of ``reference_csv`` up to
    ``duration`` seconds (default: the whole reference).

    ``progress(label, steps)``, when given, wraps each closed loop's steps (a progress bar).
    ``sqp_iterations``: one SQP row per iteration bound K (default: one row,
    :func:`default_sqp_iterations`), keys ``sqp<K>``.

    Raises
    ------
    NmpcUnavailableError
        ``nmpc`` is asked for and CasADi is not installed (raised before any run).
    SlmpcgenError
        The model or reference file is bad, the C does not build, the loop cannot continue.
    """
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown or not controllers or len(set(controllers)) != len(controllers):
        raise ValueError(f"controllers must be distinct names of {CONTROLLERS}, got "
                         f"{tuple(controllers)}")
    if "nmpc" in controllers:
        import_casadi()  # fail before minutes of other runs
    spec = load_spec(spec_path)
    model = NumericModel(build_symbolic(spec))
    reference_path = find_reference(spec_path, spec, reference_csv)
    reference = load_reference(reference_path, spec, duration, hold_last)
    x0, u0 = initial_conditions(spec)
    rows: list[tuple[str, str, str, ModelSpec]] = []  # key, label, timed, the spec it builds
    for kind in (c for c in CONTROLLERS if c in controllers):
        if kind != "sqp":
            rows.append((kind, LABELS[kind], TIMED[kind], spec))
            continue
        for k in sqp_iterations or (default_sqp_iterations(spec),):
            rows.append((f"sqp{k}", sqp_label(k), TIMED["sqp"],
                         replace(spec, mpc=replace(spec.mpc, mode="sqp", sqp_iterations=k))))
    runs: list[ControllerRun] = []
    with tempfile.TemporaryDirectory(prefix="slmpcgen-compare-") as tmp:
        for key, label, timed, built in rows:
            start = time.perf_counter()
            controller = _make(key, built, Path(tmp))
            made = time.perf_counter()
            wrap = None if progress is None else \
                (lambda steps, label=label: progress(label, steps))
            phases = _Phases(controller) if isinstance(controller, GeneratedController) \
                else None
            result = simulate(spec, model, controller if phases is None else phases,
                              reference, x0, u0, progress=wrap)
            runs.append(ControllerRun(key=key, label=label, timed=timed,
                                      result=result, setup_seconds=made - start,
                                      loop_seconds=time.perf_counter() - made,
                                      feedback_seconds=() if phases is None
                                      else tuple(phases.seconds)))
    return CompareResult(spec=spec, reference_file=str(reference_path), runs=tuple(runs))


def _make(key: str, spec: ModelSpec, tmp: Path) -> Controller:
    """The controller ``key``: the NMPC baseline, or the generated C of that mode (given
    explicitly, so that a model file's own ``mpc.mode`` does not turn the SLMPC row into LTV;
    an SQP row's ``spec`` carries its iteration bound)."""
    if key == "nmpc":
        from slmpcgen.tools.nmpc import NmpcController

        return NmpcController(spec)
    folder = tmp / key / spec.name
    generate(spec, folder, mode=cast(Mode, "sqp" if key.startswith("sqp") else key))
    return GeneratedController(folder, tmp / key / "build")


def failed_steps(result: CompareResult) -> tuple[tuple[str, int], ...]:
    """The exit rule of ``slmpcgen compare``, that of ``simulate``: the runs whose closed loop
    has steps that did not solve (an error or a not-solved status, the table's ``not solved``
    row), as (label, count); empty when every step of every run solved."""
    return tuple((run.label, run.result.metrics.failures) for run in result.runs
                 if run.result.metrics.failures)


# --- the table -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Column:
    """One number of each row: its header and how to read and format it."""

    header: str
    value: Callable[[ControllerRun], float]
    fmt: str


def columns(spec: ModelSpec) -> tuple[Column, ...]:
    """The table's numbers, in order: per output RMSE and max |error| (display units), per
    constraint and bounded input the largest violation on the plant, the steps not solved, and
    the step time median, p90 and max and the feedback median [us]."""
    def m(run: ControllerRun) -> Metrics:
        return run.result.metrics

    units = spec.units
    cols: list[Column] = []
    for j, name in enumerate(spec.output_names):
        shown = units.shown(name)
        cols.append(Column(f"{name} RMSE{shown.suffix}",
                           _entry(lambda r: m(r).rmse, j, shown.factor), ".6g"))
        cols.append(Column(f"{name} max |error|{shown.suffix}",
                           _entry(lambda r: m(r).max_abs_error, j, shown.factor), ".6g"))
    for j, c in enumerate(spec.constraints):
        shown = units.shown(c.name)
        cols.append(Column(f"{c.name} max violation{shown.suffix}",
                           _entry(lambda r: m(r).max_violation, j, shown.factor), ".3g"))
    for j in spec.bounded_inputs:
        shown = units.shown(spec.inputs[j])
        cols.append(Column(f"{spec.inputs[j]} (input) max violation{shown.suffix}",
                           _entry(lambda r: m(r).max_input_violation, j, shown.factor), ".3g"))
    cols += [
        Column("not solved", lambda r: float(r.result.metrics.failures), ".0f"),
        Column("step median [us]", lambda r: r.result.metrics.step_seconds_median * 1e6, ".1f"),
        Column("step p90 [us]", lambda r: r.result.metrics.step_seconds_p90 * 1e6, ".1f"),
        Column("step max [us]", lambda r: r.result.metrics.step_seconds_max * 1e6, ".1f"),
        Column("feedback median [us]", lambda r: r.feedback_median * 1e6, ".1f"),
    ]
    return tuple(cols)


def _entry(values: Callable[[ControllerRun], tuple[float, ...]], index: int,
           factor: float = 1.0) -> Callable[[ControllerRun], float]:
    """Entry ``index`` of a per-output/per-constraint metric, times the display ``factor``."""
    return lambda run: values(run)[index] * factor


def _header(result: CompareResult) -> str:
    run = result.runs[0].result
    clock = result.spec.units.time_shown()
    duration = (run.t[-1] if len(run.t) else 0.0) * clock.factor
    return (f"compare: {result.spec.name}, {len(run.t)} steps ({duration:g} {clock.unit}) of "
            f"{result.reference_file}; errors and violations measured on the plant, in the "
            f"model's units or its display units where a header names one")


def _speedups(result: CompareResult) -> list[str]:
    """How many times faster the generated SLMPC's median step is than each other row's."""
    try:
        base = result.run("slmpc")
    except KeyError:
        return []
    fast = base.result.metrics.step_seconds_median
    return [f"median step: {base.label} {other.result.metrics.step_seconds_median / fast:.0f}x "
            f"faster than {other.label}" for other in result.runs
            if other.key != "slmpc" and fast > 0.0]


def _notes(result: CompareResult) -> list[str]:
    return [*(f"{run.label}: step time = {run.timed}; set-up {run.setup_seconds:.2f} s, closed "
              f"loop {run.loop_seconds:.2f} s" for run in result.runs), *_speedups(result)]


def format_table(result: CompareResult) -> str:
    """The plain-text table ``slmpcgen compare`` prints: one row per number, one column per
    controller (a terminal is narrower than one row per controller would be)."""
    cols = columns(result.spec)
    width = max(len(c.header) for c in cols) + 2
    cell = max(14, *(len(run.label) + 2 for run in result.runs))
    lines = [_header(result), "",
             " " * width + "".join(f"{run.label:>{cell}}" for run in result.runs)]
    for col in cols:
        lines.append(f"{col.header:<{width}}" + "".join(
            f"{format(col.value(run), col.fmt):>{cell}}" for run in result.runs))
    statuses = [f"{run.label}: " + ", ".join(f"{s} {n}" for s, n in
                                             run.result.metrics.status_counts)
                for run in result.runs]
    return "\n".join([*lines, "", "solver status: " + "; ".join(statuses), *_notes(result)])


def to_markdown(result: CompareResult) -> str:
    """The table as Markdown: one row per controller, the numbers of :func:`format_table`."""
    cols = columns(result.spec)
    lines = [_header(result), "",
             "| controller | " + " | ".join(c.header.replace("|", "\\|") for c in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for run in result.runs:
        lines.append(f"| {run.label} | " + " | ".join(format(c.value(run), c.fmt)
                                                      for c in cols) + " |")
    return "\n".join([*lines, "", *(f"- {note}" for note in _notes(result))]) + "\n"


# --- the figure ------------------------------------------------------------------------------


def write_figure(result: CompareResult, path: str | Path) -> FigureData:
    """Write the comparison figure as PNG (:func:`figures.write_closed_loops_figure`: one line
    per controller in the order of the table) and return the plotted data."""
    return write_closed_loops_figure(
        result.spec, [(run.label, run.result) for run in result.runs],
        f"compare on {Path(result.reference_file).name}", path)


def write_markdown(result: CompareResult, path: str | Path) -> None:
    """Write :func:`to_markdown` to ``path`` (:class:`OutputError` when it cannot)."""
    try:
        Path(path).write_text(to_markdown(result), encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the table ({exc.strerror})") from None
