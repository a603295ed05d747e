"""The C side of ``slmpcgen bench``: the generated controller and a harness
(``templates/bench_main.c.j2``) are compiled with ``$CC`` (default ``gcc``) at ``-O2`` into a
plain executable: no Python in the timed loop. The harness calls ``<p>_init`` once, then sets
``ws.u_prev`` to the recorded ``u_{k-1}`` before each step (so each QP is the reference's QP,
while OSQP's warm start carries over as in the closed loop) and times with
``clock_gettime(CLOCK_MONOTONIC)``. Each replay is one process, so every replay starts from the
solver's generated state. A replay in ``stages`` mode times linearize, discretize, condense and
solve one by one; a separate replay in ``step`` mode times the whole ``<p>_step``. Here too: what
a generated folder was built with (:class:`FolderBuild`) and the machine that measured."""

from __future__ import annotations

import datetime
import os
import platform
import re
import shlex
import shutil
import subprocess
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import osqp
import scipy

from slmpcgen import __version__
from slmpcgen.arrays import Array
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.manifest import BuildRecord, mismatch, read_build
from slmpcgen.codegen.templates import render
from slmpcgen.errors import BuildError
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES
from slmpcgen.model.spec import Backend, Mode, ModelSpec
from slmpcgen.tools.bench.errors import BenchError

#: The stages of ``<p>_step``, in the order the harness times them.
STAGES: tuple[str, ...] = ("linearize", "discretize", "condense", "solve")
#: Optimization flags of every file (the generated Makefile's default ``CFLAGS``).
OPT_FLAGS: tuple[str, ...] = ("-O2",)
#: The generated Makefile's ``STRICT`` flags: our files and the harness compile warning-free.
STRICT_FLAGS: tuple[str, ...] = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror")
#: The harness's status codes (``<PREFIX>_OK`` ...) as the table names them.
STATUS_NAMES: dict[int, str] = {0: "solved", 1: "not solved (iterate used)", -1: "non-finite",
                                -2: "singular mass matrix", -3: "discretization failed",
                                -4: "solver error"}


@dataclass(frozen=True)
class CReplay:
    """What the harness measured over all replays of a recording.

    Attributes
    ----------
    stage_ns
        ``(repeat, steps, 4)``: nanoseconds of each stage of :data:`STAGES` (``stages`` mode).
    step_ns
        ``(repeat, steps)``: nanoseconds of the whole step, ``<p>_prepare`` then
        ``<p>_feedback`` (what ``<p>_step`` calls; ``step`` mode).
    feedback_ns
        ``(repeat, steps)``: nanoseconds of its ``<p>_feedback`` alone, the latency from the
        measurement to the input.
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
    feedback_ns: Array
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


# --------------------------------------------------------------------------- the folder's build
# What a generated folder was built with comes from its manifest (slmpcgen.json) alone:
# everything else of the benchmark asks a FolderBuild.


@dataclass(frozen=True)
class FolderBuild:
    """What the generated folder ``folder`` of the controller ``prefix`` was built with, read
    from its manifest once, on first use (:func:`slmpcgen.codegen.manifest.read_build`)."""

    folder: Path
    prefix: str

    @cached_property
    def record(self) -> BuildRecord:
        built = read_build(self.folder)
        if built.prefix != self.prefix:
            raise BenchError(f"{self.folder}: holds the controller {built.prefix}, not "
                             f"{self.prefix}")
        return built

    def backend(self) -> Backend:
        return self.record.backend

    def real(self) -> Real:
        return self.record.real

    def mode(self) -> Mode:
        return self.record.mode

    def sources(self) -> tuple[tuple[Path, str], ...]:
        """Every C source with its extra flags (a vendor's silencers ...)."""
        return self.record.source_paths()

    def include_paths(self) -> tuple[Path, ...]:
        return self.record.include_paths()

    def ram(self) -> tuple[int, int]:
        """The static RAM ``generate`` reported for this folder: bytes of the workspace struct
        and of the backend's vendor data (0 for a backend without)."""
        built = self.record
        return built.size("workspace_bytes"), built.size("solver_bytes")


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
    """A folder given with ``--generated`` must hold the controller of this very model file,
    as generated (the one staleness rule, :func:`slmpcgen.codegen.manifest.mismatch`).

    Raises
    ------
    BenchError
        The folder is another model's, stale, or a file of it is too large to compile.
    """
    build = FolderBuild(folder, spec.name)
    found = mismatch(spec, folder)
    if found is not None:
        raise BenchError(found.message)
    for name, _ in build.record.files:  # sources and headers, compiled by the harness build
        path = folder / name
        size = path.stat().st_size if path.is_file() else 0
        if size > MAX_GENERATED_FILE_BYTES:
            raise BenchError(f"{path}: file is {size} bytes, more than the "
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
    build = FolderBuild(folder, prefix)
    sources = [(main_c, ""), *build.sources()]
    includes = [f"-I{path}" for path in build.include_paths()]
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
    stage_ns, step_ns, feedback_ns = [], [], []
    iterations: Array | None = None
    u = codes = np.zeros(0)
    sizeof_ws = resolution = 0
    for _ in range(repeat):
        for mode in ("stages", "step"):
            rows, header = run_harness(exe, data, mode, steps)
            its = rows[:, 6] if mode == "stages" else rows[:, 4]
            if iterations is None:
                iterations = its
            elif not np.array_equal(iterations, its):
                raise BenchError("the C replays took different solver iterations on the same "
                                 "QPs (the harness does not start from one solver state)")
            if mode == "stages":
                stage_ns.append(rows[:, 1:5])
            else:
                step_ns.append(rows[:, 1])
                feedback_ns.append(rows[:, 2])
                codes, u = rows[:, 3].astype(int), rows[:, 5:5 + nu]
                sizeof_ws = _header(header, "sizeof_workspace")
                resolution = _header(header, "clock_resolution_ns")
    assert iterations is not None
    return CReplay(stage_ns=np.array(stage_ns), step_ns=np.array(step_ns),
                   feedback_ns=np.array(feedback_ns),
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
