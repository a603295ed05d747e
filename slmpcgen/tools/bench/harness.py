"""``slmpcgen bench``: the time of one control step of the generated C, stage by stage, on the
QPs of a realistic closed loop, next to the numpy + osqp reference measured in the same run.

How the numbers are made:

1. **Recording.** The numpy reference controller runs the closed loop against the nonlinear
   plant (:func:`slmpcgen.tools.simulate.simulate`) on the model's reference. Every step records the
   measured state ``x_k``, the preview ``r[k+1..k+N]``, the previous input ``u_{k-1}`` and the
   reference's own step time (``time.perf_counter`` around ``ReferenceController.step``, as
   ``simulate`` measures it). The same recorded steps are then replayed ``repeat - 1`` more
   times through a fresh reference controller (``u_prev`` set to the recorded input each step),
   so both sides get ``repeat`` samples of every step.
2. **C replay.** The generated controller and a harness (``templates/bench_main.c.j2``) are
   compiled with ``$CC`` (default ``gcc``) at ``-O2`` into a plain executable: no Python in the
   timed loop. The harness calls ``<p>_init`` once, then sets ``ws.u_prev`` to the recorded
   ``u_{k-1}`` before each step (so each QP is the reference's QP, while OSQP's warm start
   carries over as in the closed loop) and times with ``clock_gettime(CLOCK_MONOTONIC)``. Each
   replay is one process, so every replay starts from the solver's generated state. A replay
   in ``stages`` mode times linearize, discretize, condense and solve one by one; a separate
   replay in ``step`` mode times the whole ``<p>_step``.
3. **Statistics.** For every step the minimum over the ``repeat`` replays is kept (it removes
   preemption and interrupts of a shared machine, not the step-to-step differences of the QPs);
   medians, percentiles and maxima are over those per-step times.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import osqp
import scipy

from slmpcgen import __version__
from slmpcgen.backends.osqp import OSQP_INCLUDES, _static_bytes
from slmpcgen.codegen.creal import PRECISION_OF, Real
from slmpcgen.codegen.emit import (
    folder_backend,
    folder_mode,
    folder_real,
    folder_sources,
    generate,
    workspace_bytes,
)
from slmpcgen.errors import BuildError, ReferenceFileError, SlmpcgenError
from slmpcgen.formulations.condensed import CondensedQP, ReferenceController, StepResult
from slmpcgen.formulations.condensed_ltv import LtvReferenceController, LtvStepResult
from slmpcgen.formulations.layout import Array, make_layout
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Backend, ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.model.yamlio import read_limited
from slmpcgen.native.cbuild import render
from slmpcgen.tools.simulate import Reference, initial_conditions, load_reference, simulate

#: The stages of ``<p>_step``, in the order the harness times them.
STAGES: tuple[str, ...] = ("linearize", "discretize", "condense", "solve")
#: Optimization flags of every file (the generated Makefile's default ``CFLAGS``).
OPT_FLAGS: tuple[str, ...] = ("-O2",)
#: The generated Makefile's ``STRICT`` flags: our files and the harness compile warning-free.
STRICT_FLAGS: tuple[str, ...] = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror")
#: References of the examples that are not named ``<model>_reference.csv``.
KNOWN_REFERENCES: dict[str, str] = {"vsa_reaction_wheel": "vsa_reference_16s.csv"}
#: First bytes of a recording file (see the harness template for the layout).
MAGIC = b"SLMPCB1\0"
#: The harness's status codes (``<PREFIX>_OK`` ...) as the table names them.
STATUS_NAMES: dict[int, str] = {0: "solved", 1: "not solved (iterate used)", -1: "non-finite",
                                -2: "singular mass matrix", -3: "discretization failed",
                                -4: "solver error"}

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

Progress = Callable[[Iterable[int]], Iterator[int]]


class BenchError(SlmpcgenError):
    """The benchmark cannot run (bad arguments, a folder that does not fit, the harness failed)."""


# --------------------------------------------------------------------------- results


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
class CReplay:
    """What the harness measured over all replays of a recording.

    Attributes
    ----------
    stage_ns
        ``(repeat, steps, 4)``: nanoseconds of each stage of :data:`STAGES` (``stages`` mode).
    step_ns
        ``(repeat, steps)``: nanoseconds of the whole ``<p>_step`` (``step`` mode).
    iterations
        ``(steps,)``: OSQP iterations of each step (equal in every replay, both modes).
    codes
        ``(steps,)``: the status ``<p>_step`` returned.
    u
        ``(steps, nu)``: the inputs ``<p>_step`` returned.
    sizeof_workspace
        ``sizeof`` the workspace struct, as the compiler lays it out.
    clock_resolution_ns
        ``clock_getres(CLOCK_MONOTONIC)``.
    """

    stage_ns: Array
    step_ns: Array
    iterations: Array
    codes: Array
    u: Array
    sizeof_workspace: int
    clock_resolution_ns: int


@dataclass(frozen=True)
class Machine:
    """Where the numbers were measured."""

    cpu: str
    logical_cpus: int
    usable_cpus: int
    system: str
    compiler: str
    compiler_command: str
    flags: str
    python: str
    date: str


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

    def row(self, label: str) -> Percentiles:
        """The statistics of the row named ``label``."""
        for r in self.rows:
            if r.label == label:
                return r.seconds
        raise KeyError(label)


# --------------------------------------------------------------------------- recording


def find_reference(model_file: str | Path, spec: ModelSpec, explicit: str | Path | None) -> Path:
    """The reference CSV: ``explicit``, else the model file's sibling ``<name>_reference.csv``
    (``<name>`` the file's stem or the model's name), else the one of :data:`KNOWN_REFERENCES`.

    Raises
    ------
    ReferenceFileError
        Nothing was given and none of the candidates exists.
    """
    if explicit is not None:
        return Path(explicit)
    folder = Path(model_file).parent
    names = [f"{Path(model_file).stem}_reference.csv", f"{spec.name}_reference.csv"]
    if spec.name in KNOWN_REFERENCES:
        names.append(KNOWN_REFERENCES[spec.name])
    candidates = [folder / n for n in dict.fromkeys(names)]
    for path in candidates:
        if path.is_file():
            return path
    raise ReferenceFileError(f"{model_file}: no reference found (looked for "
                             f"{', '.join(str(c) for c in candidates)}): pass --reference "
                             f"REF.csv")


@dataclass(frozen=True)
class _Prefix(Reference):
    """The first steps of a reference whose previews still look into the whole reference, so a
    short run is exactly the beginning of the full one."""

    full: Reference

    def preview(self, k: int, horizon: int) -> Array:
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
    return _Prefix(t=reference.t[:steps], values=reference.values[:steps], full=reference)


class _Recorder:
    """A reference controller that records what every step received and took."""

    def __init__(self, inner: ReferenceController | LtvReferenceController) -> None:
        self.inner = inner
        self.x: list[Array] = []
        self.preview: list[Array] = []
        self.u_prev: list[Array] = []
        self.seconds: list[float] = []
        self.results: list[StepResult | LtvStepResult] = []

    def reset(self, u_prev: Array) -> None:
        self.inner.reset(u_prev)

    def step(self, x: Array, preview: Array) -> StepResult | LtvStepResult:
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
    return tuple(r.qp for r in recorder.results)


def reference_controller(spec: ModelSpec, model: NumericModel,
                         mode: str = "slmpc") -> ReferenceController | LtvReferenceController:
    """The numpy reference of the generated controller's mode."""
    if mode == "ltv":
        return LtvReferenceController(spec, model=model)
    return ReferenceController(spec, model=model)


def record(spec: ModelSpec, model: NumericModel, reference: Reference, repeat: int = 1,
           progress: Progress | None = None, mode: str = "slmpc") -> Recording:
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
    recorder = _Recorder(reference_controller(spec, model, mode))
    simulate(spec, model, recorder, reference, x0, u0, progress=progress)
    recording = Recording(
        u_init=np.array(u0, dtype=float), x=np.array(recorder.x),
        preview=np.array(recorder.preview), u_prev=np.array(recorder.u_prev),
        u=np.array([r.u for r in recorder.results]),
        iterations=np.array([r.iterations for r in recorder.results]),
        statuses=tuple(r.status for r in recorder.results),
        seconds=np.array([recorder.seconds]))
    replays = [replay_reference(spec, model, recording, mode) for _ in range(repeat - 1)]
    return replace(recording, seconds=np.vstack([recording.seconds, *replays]))


def replay_reference(spec: ModelSpec, model: NumericModel, recording: Recording,
                     mode: str = "slmpc") -> Array:
    """Time the reference controller on the recorded steps (previous input set each step, the
    OSQP warm start carried over as in the closed loop).

    Returns
    -------
    Array
        ``(steps,)``: seconds of each ``ReferenceController.step``.
    """
    controller = reference_controller(spec, model, mode)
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


# --------------------------------------------------------------------------- the C side


def compiler_command() -> list[str]:
    """``$CC`` when set, else ``gcc`` (``cc`` when there is no ``gcc``)."""
    cc = os.environ.get("CC")
    if cc:
        return shlex.split(cc)
    return ["gcc"] if shutil.which("gcc") else ["cc"]


def _run_tool(command: Sequence[str], what: str) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run(list(command), capture_output=True, text=True, check=False)
    except OSError as exc:
        if what == "compiler":
            raise BuildError(f"cannot run the C compiler {command[0]!r}: {exc.strerror}") \
                from None
        raise BenchError(f"cannot run {command[0]}: {exc.strerror}") from None


def _first_line(output: str, fallback: str) -> str:
    lines = [line.strip() for line in output.splitlines() if line.strip()]
    for line in lines:
        if re.search(r"\berror\b", line, re.IGNORECASE):
            return line
    return lines[0] if lines else fallback


def check_folder(folder: Path, spec: ModelSpec) -> None:
    """A folder given with ``--generated`` must hold the controller of this very model file.

    Raises
    ------
    BenchError
        No ``<name>.h`` or OSQP workspace, or it was generated from another model file (other
        sha256).
    """
    header = folder / f"{spec.name}.h"
    needed = [header]
    if header.is_file() and folder_backend(folder, spec.name) == "osqp":
        needed.append(folder / "osqp" / f"{spec.name}_osqp_workspace.c")
    for path in needed:
        if not path.is_file():
            raise BenchError(f"{folder}: no {path.relative_to(folder)}: not the generated "
                             f"controller of {Path(spec.file).name}")
    raw = read_limited(header, MAX_GENERATED_FILE_BYTES, "a file of a generated folder",
                       lambda reason: BenchError(f"{header}: {reason}"))
    if f"sha256 {spec.sha256}".encode() not in raw:
        raise BenchError(f"{header}: generated from another version of {Path(spec.file).name} "
                         f"(regenerate it with slmpcgen build)")
    for source, _ in folder_sources(folder, spec.name):  # compiled whole by the harness build
        size = source.stat().st_size if source.is_file() else 0
        if size > MAX_GENERATED_FILE_BYTES:
            raise BenchError(f"{source}: file is {size} bytes, more than the "
                             f"{MAX_GENERATED_FILE_BYTES} a file of a generated folder may have")


def harness_source(prefix: str) -> str:
    """The harness C program of the controller ``prefix`` (``templates/bench_main.c.j2``)."""
    banner = (f"Generated by slmpcgen {__version__} for the {prefix} controller "
              f"(slmpcgen bench).")
    return render("bench_main.c.j2", {"banner": banner, "prefix": prefix,
                                      "PREFIX": prefix.upper()})


def build_harness(folder: Path, prefix: str, build_dir: Path,
                  cc: Sequence[str] | None = None) -> Path:
    """Compile the harness with the controller of ``folder`` into one executable.

    Our files and the harness get :data:`OPT_FLAGS` and :data:`STRICT_FLAGS`; OSQP's sources
    the same plus their silencers (:data:`~slmpcgen.backends.osqp.OSQP_SOURCES`), as the
    generated Makefile builds them.

    Returns
    -------
    Path
        The executable ``build_dir/bench_main``.

    Raises
    ------
    BuildError
        The compiler is missing or rejected a file (its first error line).
    """
    command = list(cc) if cc is not None else compiler_command()
    build_dir.mkdir(parents=True, exist_ok=True)
    main_c = build_dir / "bench_main.c"
    main_c.write_text(harness_source(prefix), encoding="utf-8")
    sources = [(main_c, ""), *folder_sources(folder, prefix)]
    includes = [f"-I{folder}", *(f"-I{folder / d}" for d in OSQP_INCLUDES)]
    objects = [build_dir / f"{i:02d}_{src.stem}.o" for i, (src, _) in enumerate(sources)]

    def compile_one(index: int) -> subprocess.CompletedProcess[str]:
        source, flags = sources[index]
        return _run_tool([*command, *OPT_FLAGS, *STRICT_FLAGS, *flags.split(), *includes, "-c",
                          str(source), "-o", str(objects[index])], "compiler")

    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        done = list(pool.map(compile_one, range(len(sources))))
    for (source, _), result in zip(sources, done):
        if result.returncode != 0:
            raise BuildError(_first_line(result.stderr + result.stdout,
                                         f"{command[0]} failed on {source.name}"))
    exe = build_dir / "bench_main"
    result = _run_tool([*command, *OPT_FLAGS, "-o", str(exe), *map(str, objects), "-lm"],
                       "compiler")
    if result.returncode != 0:
        raise BuildError(_first_line(result.stderr + result.stdout, f"{command[0]}: link failed"))
    return exe


def _header(lines: list[str], key: str) -> int:
    for line in lines:
        parts = line.split()
        if len(parts) >= 3 and parts[0] == "#" and parts[1] == key:
            return int(parts[2])
    raise BenchError(f"bench_main printed no '# {key}' line")


def run_harness(exe: Path, data: Path, mode: str, steps: int) -> tuple[Array, list[str]]:
    """One replay: run the harness in ``mode`` (``stages`` or ``step``) on ``data``.

    Returns
    -------
    rows, header
        The per-step lines as a float array (columns as the harness prints them) and the
        ``#`` lines.
    """
    result = _run_tool([str(exe), str(data), mode], "harness")
    if result.returncode != 0:
        raise BenchError(_first_line(result.stderr, f"bench_main exited with "
                                                    f"{result.returncode}"))
    lines = result.stdout.splitlines()
    header = [line for line in lines if line.startswith("#")]
    body = [line.split() for line in lines if line and not line.startswith("#")]
    if len(body) != steps:
        raise BenchError(f"bench_main printed {len(body)} steps, expected {steps}")
    return np.array(body, dtype=float), header


def replay_c(exe: Path, data: Path, steps: int, nu: int, repeat: int) -> CReplay:
    """Replay the recording ``repeat`` times in each mode (one process per replay).

    Raises
    ------
    BenchError
        The harness failed, or two replays took different iterations (they must not: every
        replay starts from the same solver state and solves the same QPs).
    """
    stage_ns, step_ns = [], []
    iterations: Array | None = None
    u = codes = np.zeros(0)
    sizeof_ws = resolution = 0
    for _ in range(repeat):
        for mode in ("stages", "step"):
            rows, header = run_harness(exe, data, mode, steps)
            its = rows[:, 6] if mode == "stages" else rows[:, 3]
            if iterations is None:
                iterations = its
            elif not np.array_equal(iterations, its):
                raise BenchError("the C replays took different solver iterations on the same "
                                 "QPs (the harness does not start from one solver state)")
            if mode == "stages":
                stage_ns.append(rows[:, 1:5])
            else:
                step_ns.append(rows[:, 1])
                codes, u = rows[:, 2].astype(int), rows[:, 4:4 + nu]
                sizeof_ws = _header(header, "sizeof_workspace")
                resolution = _header(header, "clock_resolution_ns")
    assert iterations is not None
    return CReplay(stage_ns=np.array(stage_ns), step_ns=np.array(step_ns),
                   iterations=iterations.astype(int), codes=codes, u=u,
                   sizeof_workspace=sizeof_ws, clock_resolution_ns=resolution)


# --------------------------------------------------------------------------- machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Model", "Hardware") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def describe_machine(cc: Sequence[str]) -> Machine:
    """CPU model (``/proc/cpuinfo``, else :mod:`platform`), CPU counts, OS, compiler version
    (first line of ``$CC --version``), the flags, the reference's library versions and today's
    date."""
    version = _run_tool([*cc, "--version"], "compiler")
    first = (version.stdout.strip().splitlines() or [" ".join(cc)])[0]
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)
    return Machine(
        cpu=_cpu_model(), logical_cpus=os.cpu_count() or 1, usable_cpus=usable,
        system=f"{platform.system()} {platform.release()} {platform.machine()}",
        compiler=first, compiler_command=" ".join(cc),
        flags=" ".join([*OPT_FLAGS, *STRICT_FLAGS]),
        python=f"Python {platform.python_version()}, numpy {np.__version__}, "
               f"scipy {scipy.__version__}, osqp {osqp.__version__}",
        date=datetime.date.today().isoformat())


# --------------------------------------------------------------------------- the benchmark


def run_bench(model_file: str | Path, reference_file: str | Path | None = None,
              steps: int | None = None, repeat: int = 3, generated: str | Path | None = None,
              progress: Progress | None = None, backend: Backend | None = None,
              real: Real | None = None, mode: str | None = None) -> BenchResult:
    """Measure the generated C controller of ``model_file`` against the reference controller.

    Parameters
    ----------
    model_file
        The model YAML.
    reference_file
        The reference CSV; default: :func:`find_reference`.
    steps
        Number of control steps (the first ones of the closed loop); default: the whole
        reference.
    repeat
        Replays of the recorded steps on each side; per-step minima are kept.
    generated
        An existing generated folder of this model file; default: generate into a temporary
        folder.
    backend
        The QP solver to generate (default: the model file's); not with ``generated``.
    progress
        Wraps the closed loop's step iterator (a progress bar), or ``None``.

    Returns
    -------
    BenchResult

    Raises
    ------
    SlmpcgenError
        Bad model, reference, arguments or folder; the compiler or the harness failed.
    """
    if repeat < 1:
        raise BenchError(f"--repeat {repeat}: must be at least 1")
    spec = load_spec(model_file)
    reference_path = find_reference(model_file, spec, reference_file)
    full = load_reference(reference_path, spec, None)
    reference = truncate(full, steps)
    folder = Path(generated) if generated is not None else None
    if folder is not None:
        check_folder(folder, spec)
    cc = compiler_command()
    machine = describe_machine(cc)
    numeric = NumericModel(build_symbolic(spec))
    chosen = folder_mode(folder, spec.name) if folder is not None else (mode or spec.mpc.mode)
    recording = record(spec, numeric, reference, repeat, progress, chosen)
    layout = make_layout(spec)
    with tempfile.TemporaryDirectory(prefix="slmpcgen-bench-") as tmp:
        if folder is None:
            folder = Path(tmp) / spec.name
            made = generate(spec, folder, real=real, backend=backend, mode=mode)
            ws_bytes, solver_bytes = made.workspace_bytes, made.solver_bytes
        else:
            # the numbers generate reports, from the same functions
            used = folder_backend(folder, spec.name)
            ws_bytes = workspace_bytes(spec, layout, folder_real(folder, spec.name), used,
                                       folder_mode(folder, spec.name))
            solver_bytes = _static_bytes(folder / "osqp" / f"{spec.name}_osqp_workspace.c",
                                         folder_real(folder, spec.name)) \
                if used == "osqp" else 0
        exe = build_harness(folder, spec.name, Path(tmp) / "build", cc)
        data = Path(tmp) / "recording.bin"
        write_recording(data, recording)
        replay = replay_c(exe, data, recording.steps, spec.nu, repeat)
        used = folder_backend(folder, spec.name)
        built = (PRECISION_OF[folder_real(folder, spec.name)], folder_mode(folder, spec.name))
    result = summarize(spec, str(model_file), str(reference_path), recording, replay, machine,
                       ws_bytes, solver_bytes, used)
    return dataclasses.replace(result, precision=built[0], mode=built[1])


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
    differ from the reference's beyond :data:`INPUT_TOLERANCE` (or are not finite), or a replayed
    C step returned an error status (a negative code; a step at the iteration limit applies its
    iterate and is not an error)."""
    reasons = []
    if not result.max_input_deviation <= INPUT_TOLERANCE:
        reasons.append(f"the C inputs differ from the reference's by "
                       f"{result.max_input_deviation:.2g} > {INPUT_TOLERANCE:g}")
    errors = int(np.count_nonzero(np.asarray(result.replay.codes) < 0))
    if errors:
        reasons.append(f"{errors} of {result.steps} C steps returned an error status")
    return tuple(reasons)


def format_table(result: BenchResult) -> str:
    """The table ``slmpcgen bench`` prints; it ends with a ``FAILED`` line when
    :func:`failures` has reasons."""
    m = result.machine
    ram = result.workspace_bytes + result.solver_bytes
    duration = (result.steps - 1) * result.sample_time
    over = f"> {result.sample_time * 1e3:g} ms"
    labels = {"linearize": "C linearize", "discretize": "C discretize",
              "condense": "C condense", "solve": "C solve", "sum of stages": "C sum of stages",
              "step": "C step", "reference step": "reference step"}

    def statuses(counts: tuple[tuple[str, int], ...]) -> str:
        return ", ".join(f"{s} {n}" for s, n in counts)

    lines = [
        f"bench: {result.model}, {result.steps} steps ({duration:g} s) of "
        f"{result.reference_file}, {result.repeat} replay{'s' if result.repeat != 1 else ''}"
        f" of each, per-step minimum",
        f"controller: backend {result.backend}, {result.precision}, mode {result.mode}"
        + ("  (ltv: C condense includes the N interval linearizations and discretizations; "
           "C linearize/discretize are the single-point stages, not part of the step)"
           if result.mode == "ltv" else ""),
        f"QP: {result.n_var} variables, {result.n_con} constraint rows; static RAM: workspace "
        f"{result.workspace_bytes} B + solver data {result.solver_bytes} B = {ram} B "
        f"({ram / 1024:.1f} KiB)",
        f"machine: {m.cpu}, {m.logical_cpus} logical CPUs ({m.usable_cpus} usable), {m.system}, "
        f"{m.date}",
        f"C: {m.compiler}; {m.compiler_command} {m.flags} (OSQP files: + their silencers); "
        f"clock_gettime(CLOCK_MONOTONIC), resolution {result.replay.clock_resolution_ns} ns",
        f"reference: {m.python}; time.perf_counter around "
        f"{'LtvReferenceController' if result.mode == 'ltv' else 'ReferenceController'}.step",
        "C stages: one replay timing each stage; C step: a separate replay timing the whole "
        "step",
        "",
        f"{'time per step [us]':<22}{'median':>10}{'p90':>10}{'p99':>10}{'max':>10}"
        f"{'max at':>8}{over:>9}",
    ]
    for row in result.rows:
        s = row.seconds
        lines.append(f"{labels[row.label]:<22}{s.median * 1e6:>10.1f}{s.p90 * 1e6:>10.1f}"
                     f"{s.p99 * 1e6:>10.1f}{s.max * 1e6:>10.1f}{row.worst_step:>8d}"
                     f"{row.over_sample_time:>9d}")
    lines += [
        f"{'reference / C step':<22}{result.ratio:>9.1f}x  (medians); max at: the step of the "
        f"maximum; {over.strip()}: steps longer than the sample time",
        "",
        f"{'solver iterations':<22}{'median':>10}{'p99':>10}{'max':>10}",
    ]
    for label, its in ((f"C ({result.backend})", result.c_iterations),
                       ("reference (osqp)", result.reference_iterations)):
        lines.append(f"{label:<22}{its.median:>10g}{its.p99:>10.1f}{its.max:>10g}")
    lines += [
        "",
        f"C status: {statuses(result.c_statuses)}; reference status: "
        f"{statuses(result.reference_statuses)}",
        f"C inputs vs reference inputs: max |u_C - u_ref| / max(1, |u_ref|) = "
        f"{result.max_input_deviation:.2g} (tolerance {INPUT_TOLERANCE:g}: "
        f"{'pass' if result.max_input_deviation <= INPUT_TOLERANCE else 'FAIL'})",
    ]
    reasons = failures(result)
    if reasons:
        lines.append(f"FAILED: {'; '.join(reasons)}; exit status 1")
    return "\n".join(lines)
