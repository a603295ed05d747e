"""The generated VSA controller runs on an emulated Cortex-M4F and returns the host's inputs.

QEMU's ``mps2-an386`` board (a Cortex-M4 with the FPv4-SP FPU) runs a harness
(``tests/qemu/``: vector table and reset code, linker script for the board's memory map, main)
linked with the controller cross-compiled exactly as :mod:`slmpcgen.native.crossbuild` compiles it
(``-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -std=c99 -O2`` and the strict
warnings) and newlib's libm. The harness replays a recorded window of states and reference
previews from the numpy reference controller's 16 s closed loop and prints every input as its bit
pattern through semihosting; the same window is stepped on the host through the cffi-loaded build
of the same folder, from the same ``init``. The controller is stateful (previous input, warm
start), so the builds must agree at every step for the window to stay comparable.

Why the builds can differ at all: both do IEEE-754 arithmetic in the same order (double is
libgcc's correctly rounded soft-float on the M4F, which has no double FPU, and SSE2 on the host;
float is the FPU's and SSE's; nothing is contracted into fused multiply-adds, as ``-std=c99``
implies ``-ffp-contract=off``; ``sqrt``, ``fabs``, ``frexp`` and ``ldexp`` are exact or correctly
rounded in both C libraries), so the only difference is the model's ``sin`` and ``cos`` (``sinf``
and ``cosf`` in float), newlib's against glibc's: on these windows they differ by one ulp at 17
of 814 double arguments (glibc's correctly rounded at all 17) and at 46 of 600 float ones. The
second run of each case proves that nothing else differs: with the host's values of those two
functions linked in instead of newlib's, the target's inputs, statuses and iterations are
bit-identical to the host's at every step, in all four cases.

Tolerances, absolute on inputs of size ~1 A (newlib's libm):

* ``double``: 1e-9, the issue's. Measured 4.0e-14 (active set) and 1.9e-14 (OSQP), with the
  same iteration counts at every step.
* ``float``: 1e-2. Measured 0 (OSQP: bit-identical) and 4.9e-3 (active set). The active-set
  replay is bit-identical through the first transient but for one ulp; in the steady phase after
  it the controller holds still, and the direction of the inputs that moves no output
  (co-contraction of the two actuators) is held only by the input-rate weights (1e-3), so a
  one-ulp difference of ``sinf`` or ``cosf`` in the linearization is carried from step to step
  through the previous input instead of decaying, up to 4.9e-3; the second step's saturations
  pin the inputs and bring the builds back within 1e-5. The float build is only that accurate
  there in any case: on the same window it differs from the double build by up to 3.1e-3 A.
  1e-2 is twice the measured gap.

Skipped when ``arm-none-eabi-gcc`` or ``qemu-system-arm`` is missing (``.ci/install-tools.sh``
installs both from Debian).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
from conftest import EXAMPLES, example, reference_closed_loop

from slmpcgen.codegen.emit import generate
from slmpcgen.model.spec import Backend
from slmpcgen.native import crossbuild
from slmpcgen.native.crossbuild import CrossBuildError, compile_folder, include_flags, tool
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import load_reference

QEMU = "qemu-system-arm"
if crossbuild.find_compiler() is None or shutil.which(QEMU) is None:
    pytest.skip("arm-none-eabi-gcc or qemu-system-arm not found: install Debian's "
                "gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm "
                "(bash .ci/install-tools.sh)", allow_module_level=True)

#: One worker runs the module: each of the four module-scoped cases (a cross build and a QEMU
#: replay, 10-30 s) is then built once, not once per worker its tests land on.
pytestmark = pytest.mark.xdist_group("qemu")

Real = Literal["double", "float"]
HARNESS = Path(__file__).resolve().parent / "qemu"
MODEL = "vsa_reaction_wheel"
REFERENCE_CSV = "vsa_reference_16s.csv"

#: Steps of the reference closed loop replayed per case, as (first, count). Steps 70..77 are at
#: rest; at 78 the reference steps, and Iw saturates at +-1.2 A while dth1 and dth2 ride their
#: +-5 rad/s constraints (79..136); the wheel speed dzeta then runs onto its -260 rad/s bound
#: (225..277), and at 279 the second step saturates Iw and the actuator speeds again. In float
#: (the M4F's FPU) the active-set solver replays all of it (300 steps, 2-3 s of QEMU). Double
#: is soft-float on the M4F, and an active-set step of the transients (50-110 iterations) takes
#: ~0.1 s of QEMU, so it replays 225..299: dzeta on its bound, then the second step's first 21
#: steps (3-10 s). OSQP's ADMM needs up to 3250 iterations a step in the transients (~1 ms each
#: in soft-float double), so it replays 250..281: dzeta on its bound and the onset of the second
#: step, 1450 iterations over 279..281 (7-15 s; float 2-4 s).
WINDOW: dict[tuple[Backend, Real], tuple[int, int]] = {
    ("active_set", "double"): (225, 75), ("active_set", "float"): (70, 300),
    ("osqp", "double"): (250, 32), ("osqp", "float"): (250, 32),
    ("ipm", "double"): (250, 32), ("ipm", "float"): (250, 32)}
#: max |u_qemu - u_host| allowed with newlib's libm, in A (the reasons are in the docstring).
TOLERANCE: dict[Real, float] = {"double": 1e-9, "float": 1e-2}
#: The libm functions the generated sources may call: those the table replaces (the model's,
#: of psi) and those both C libraries compute exactly or correctly rounded.
TABLED = ("sin", "cos")
EXACT = ("sqrt", "fabs", "frexp", "ldexp", "ceil", "floor")
#: C99's <math.h> functions of one or two reals that a generated source could call.
LIBM = frozenset({*TABLED, *EXACT, "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
                  "tanh", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "pow",
                  "cbrt", "hypot", "erf", "erfc", "lgamma", "tgamma", "fmod", "remainder",
                  "round", "trunc", "fmin", "fmax", "fma", "scalbn", "nextafter"})
#: QEMU is given this long; the slowest case (OSQP, double, 32 steps) takes 7-15 s.
QEMU_TIMEOUT_SECONDS = 120.0

CASES = [pytest.param(("active_set", "double"), id="active_set-double"),
         pytest.param(("osqp", "double"), id="osqp-double"),
         pytest.param(("active_set", "float"), id="active_set-float"),
         pytest.param(("osqp", "float"), id="osqp-float"),
         pytest.param(("ipm", "double"), id="ipm-double"),
         pytest.param(("ipm", "float"), id="ipm-float")]


@dataclass(frozen=True)
class Recorded:
    """A window of the closed loop: the input applied before it and each step's measurements."""

    first: int
    u_prev: np.ndarray  # (nu,)
    x: np.ndarray  # (steps, nx)
    r: np.ndarray  # (steps, N * ny): the previews k+1..k+N, row-major


@dataclass(frozen=True)
class LibmTable:
    """The host's sine and cosine at the arguments the replay evaluates them at."""

    x: np.ndarray
    sin: np.ndarray
    cos: np.ndarray


@dataclass(frozen=True)
class Run:
    """What one build returned at every step of a recorded window."""

    u: np.ndarray  # (steps, nu), float64 (exactly the float32 values in the float build)
    code: np.ndarray  # (steps,) status returned by <name>_step
    iterations: np.ndarray  # (steps,)
    seconds: float


@dataclass(frozen=True)
class Case:
    backend: Backend
    real: Real
    folder: Path
    recorded: Recorded
    host: Run
    qemu: Run  # newlib's libm
    qemu_host_libm: Run  # the host's sin and cos


def dtype_of(real: Real) -> type[np.floating]:
    return np.float32 if real == "float" else np.float64


def record(backend: Backend, real: Real) -> Recorded:
    """The case's window of the reference closed loop, in the build's real type (float32 values
    are rounded once here, so the host and the target see the same numbers)."""
    spec, _ = example(MODEL)
    loop = reference_closed_loop(MODEL, REFERENCE_CSV)
    reference = load_reference(EXAMPLES / REFERENCE_CSV, spec, None)
    first, count = WINDOW[backend, real]
    steps = range(first, first + count)
    dtype = dtype_of(real)
    x = np.asarray(loop.x[first:first + count], dtype=dtype)
    r = np.array([reference.preview(k, spec.mpc.horizon).reshape(-1) for k in steps], dtype=dtype)
    return Recorded(first, np.asarray(loop.u[first - 1], dtype=dtype), x, r)


def host_libm(real: Real, arguments: np.ndarray) -> LibmTable:
    """The host C library's sin and cos (sinf and cosf) at each distinct argument: the very
    functions the cffi-loaded controller calls (same process, same libm)."""
    libm = ctypes.CDLL(ctypes.util.find_library("m"))
    ctype = ctypes.c_float if real == "float" else ctypes.c_double
    suffix = "f" if real == "float" else ""
    functions = []
    for name in TABLED:
        function = getattr(libm, name + suffix)
        function.restype, function.argtypes = ctype, [ctype]
        functions.append(function)
    x = np.unique(arguments)
    sin, cos = (np.array([f(float(v)) for v in x], dtype=dtype_of(real)) for f in functions)
    return LibmTable(x, sin, cos)


# -- the host build ------------------------------------------------------------------------------


def host_run(controller: GeneratedController, recorded: Recorded) -> Run:
    """Step the cffi-loaded controller through the window from ``init(u_prev)``. Called through
    its ``ffi`` with arrays of the build's own real type, so it serves the float build too."""
    ffi, lib, prefix = controller.c.ffi, controller.c.lib, controller.prefix
    ctype = "float" if ffi.sizeof(f"{prefix}_real") == 4 else "double"
    dtype = np.float32 if ctype == "float" else np.float64
    init, step = getattr(lib, f"{prefix}_init"), getattr(lib, f"{prefix}_step")
    ws = controller.ws

    def buffer(values: np.ndarray) -> object:
        return ffi.from_buffer(f"{ctype}[]", values)

    u_prev = np.ascontiguousarray(recorded.u_prev, dtype=dtype)
    assert init(ws, buffer(u_prev)) == 0
    steps = len(recorded.x)
    us = np.zeros((steps, controller.nu), dtype=dtype)
    codes = np.zeros(steps, dtype=int)
    iterations = np.zeros(steps, dtype=int)
    start = time.perf_counter()
    for k in range(steps):
        x = np.ascontiguousarray(recorded.x[k], dtype=dtype)
        r = np.ascontiguousarray(recorded.r[k], dtype=dtype)
        u = np.zeros(controller.nu, dtype=dtype)
        codes[k] = step(ws, buffer(x), buffer(r), buffer(u))
        iterations[k] = ws.iterations
        us[k] = u
    return Run(us.astype(np.float64), codes, iterations, time.perf_counter() - start)


# -- the target build ----------------------------------------------------------------------------


def c_literal(value: float, real: Real) -> str:
    """A C99 hexadecimal floating literal: the exact value, nothing lost to decimal."""
    if not np.isfinite(value):
        raise ValueError(f"not finite: {value}")
    return float(value).hex() + ("f" if real == "float" else "")


def harness_data(prefix: str, real: Real, recorded: Recorded, libm: LibmTable | None) -> str:
    """``harness_data.h``: the controller's names for tests/qemu/harness.c, the window and,
    when given, the host's sine and cosine table."""

    def values(row: np.ndarray) -> str:
        return "{" + ", ".join(c_literal(v, real) for v in row) + "}"

    def array(name: str, dims: str, data: np.ndarray) -> str:
        body = values(data) if data.ndim == 1 else \
            "{\n" + ",\n".join(f"    {values(row)}" for row in data) + "\n}"
        return f"static const harness_real {name}{dims} = {body};"

    steps, nx = recorded.x.shape
    lines = [
        "/* The recorded window of tests/test_qemu.py (generated by the test). */",
        f'#include "{prefix}.h"',
        f"typedef {prefix}_real harness_real;",
        f"typedef {prefix}_workspace harness_workspace;",
        f"#define HARNESS_INIT {prefix}_init",
        f"#define HARNESS_STEP {prefix}_step",
        f"#define HARNESS_NX {nx}",
        f"#define HARNESS_NU {len(recorded.u_prev)}",
        f"#define HARNESS_NR {recorded.r.shape[1]}",
        f"#define HARNESS_STEPS {steps}",
        array("harness_u0", "[HARNESS_NU]", recorded.u_prev),
        array("harness_x", "[HARNESS_STEPS][HARNESS_NX]", recorded.x),
        array("harness_r", "[HARNESS_STEPS][HARNESS_NR]", recorded.r),
    ]
    if libm is not None:
        suffix = "f" if real == "float" else ""
        lines += ["#define HARNESS_LIBM_TABLE 1",
                  f"#define HARNESS_SIN {TABLED[0]}{suffix}",
                  f"#define HARNESS_COS {TABLED[1]}{suffix}",
                  f"#define HARNESS_LIBM_COUNT {len(libm.x)}",
                  array("harness_libm_x", "[HARNESS_LIBM_COUNT]", libm.x),
                  array("harness_libm_sin", "[HARNESS_LIBM_COUNT]", libm.sin),
                  array("harness_libm_cos", "[HARNESS_LIBM_COUNT]", libm.cos)]
    return "\n".join([*lines, ""])


def _tool(command: list[str]) -> None:
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise CrossBuildError(f"{Path(command[0]).name} failed:\n{done.stderr}")


def build_harness(objects: list[Path], folder: Path, data: str, out: Path) -> Path:
    """Compile the harness (crossbuild's flags) and the startup code and link them with the
    controller's objects for the mps2-an386, with newlib's libm (and its nosys stubs, which
    nothing calls); returns the ELF."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "harness_data.h").write_text(data, encoding="utf-8")
    gcc = [tool("gcc"), *crossbuild.TARGET_FLAGS]
    _tool([*gcc, *crossbuild.STRICT_FLAGS, *include_flags(folder), f"-I{out}", "-c",
           str(HARNESS / "harness.c"), "-o", str(out / "harness.o")])
    _tool([*gcc, "-c", str(HARNESS / "startup.S"), "-o", str(out / "startup.o")])
    elf = out / "harness.elf"
    _tool([*gcc, "-nostartfiles", "-T", str(HARNESS / "mps2_an386.ld"), "-Wl,--gc-sections",
           str(out / "startup.o"), str(out / "harness.o"), *(str(o) for o in objects),
           "--specs=nosys.specs", "-lm", "-o", str(elf)])
    return elf


def qemu_command(elf: Path) -> list[str]:
    return [QEMU, "-M", "mps2-an386", "-nographic", "-monitor", "none",
            "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)]


@dataclass
class Emulation:
    """A running QEMU."""

    process: subprocess.Popen[str]
    started: float

    @classmethod
    def start(cls, elf: Path) -> Emulation:
        process = subprocess.Popen(qemu_command(elf), stdin=subprocess.DEVNULL,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        return cls(process, time.perf_counter())

    def kill(self) -> None:
        self.process.kill()
        self.process.communicate()

    def finish(self) -> tuple[str, float]:
        """QEMU's output (semihosting's SYS_WRITE0 goes to its stderr) and the seconds it ran;
        fails the test with what the harness printed when QEMU does not exit 0 in time."""
        try:
            stdout, stderr = self.process.communicate(timeout=QEMU_TIMEOUT_SECONDS)
        except subprocess.TimeoutExpired:
            self.process.kill()
            stdout, stderr = self.process.communicate()
            pytest.fail(f"QEMU did not exit within {QEMU_TIMEOUT_SECONDS} s; output:\n"
                        f"{stdout}{stderr}")
        seconds = time.perf_counter() - self.started
        if self.process.returncode != 0:
            pytest.fail(f"QEMU exited with status {self.process.returncode}; output:\n"
                        f"{stdout}{stderr}")
        return stdout + stderr, seconds


def parse_harness(output: str, seconds: float, real: Real, steps: int, nu: int) -> Run:
    """The harness's lines as a :class:`Run`; fails the test with the whole output when a step
    is missing or malformed or the END line is absent."""
    bits = np.uint32 if real == "float" else np.uint64
    lines = [line.split() for line in output.splitlines() if line.startswith(("S ", "END "))]
    body = [f for f in lines if f[0] == "S"]
    if (len(body) != steps or lines[-1:] != [["END", str(steps)]]
            or any(len(f) != 4 + nu or f[1] != str(k) for k, f in enumerate(body))):
        pytest.fail(f"the harness did not print {steps} steps and END:\n{output}")
    u = np.array([[int(h, 16) for h in f[4:]] for f in body], dtype=bits).view(dtype_of(real))
    return Run(u.astype(np.float64), np.array([int(f[2]) for f in body]),
               np.array([int(f[3]) for f in body]), seconds)


@pytest.fixture(scope="module", params=CASES)
def case(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Case:
    backend: Backend
    real: Real
    backend, real = request.param
    spec, _ = example(MODEL)
    root = tmp_path_factory.mktemp(f"qemu_{backend}_{real}")
    folder = generate(spec, root / spec.name, real=real, backend=backend).folder
    recorded = record(backend, real)
    objects = [obj for _, obj, _ in compile_folder(folder, spec.name, root / "obj")]
    libm = host_libm(real, recorded.x[:, 0])
    elves = [build_harness(objects, folder, harness_data(spec.name, real, recorded, table),
                           root / name)
             for name, table in (("newlib", None), ("host_libm", libm))]
    # both emulations run while the host build compiles
    emulations = [Emulation.start(elf) for elf in elves]
    try:
        host = host_run(GeneratedController(folder, root / "host"), recorded)
        runs = [parse_harness(*emulation.finish(), real, len(recorded.x), spec.nu)
                for emulation in emulations]
    finally:
        for emulation in emulations:
            if emulation.process.returncode is None:
                emulation.kill()
    return Case(backend, real, folder, recorded, host, *runs)


def test_the_window_has_active_constraints_and_solver_work(case: Case) -> None:
    """The replay is not only steady state: in the recorded closed loop at least two constraints
    sit on a bound (within 1e-3 of their range) during the window, and the solver works (its
    iteration counts vary: by at least 3 values for the condensed backends, 2 for the
    interior-point method, whose count hardly depends on the active set), so a difference of the
    builds there would show."""
    spec, _ = example(MODEL)
    loop = reference_closed_loop(MODEL, REFERENCE_CSV)
    first, count = case.recorded.first, len(case.recorded.x)
    g = loop.g[first:first + count]
    lower = np.array([c.bound.lower for c in spec.constraints], dtype=float)
    upper = np.array([c.bound.upper for c in spec.constraints], dtype=float)
    on_bound = np.minimum(np.abs(g - lower), np.abs(upper - g)) <= 1e-3 * (upper - lower)
    assert on_bound.any(axis=1).sum() >= 10, on_bound.sum(axis=0)
    assert on_bound.any(axis=0).sum() >= 2, on_bound.sum(axis=0)
    varied = 2 if case.backend == "ipm" else 3
    assert len(set(case.host.iterations.tolist())) >= varied, case.host.iterations


def test_qemu_inputs_match_the_host_build(case: Case) -> None:
    """With newlib's libm: the same statuses, the inputs within the stated tolerance."""
    gap = np.abs(case.qemu.u - case.host.u)
    worst = int(np.argmax(gap.max(axis=1)))
    identical = int(np.sum(case.qemu.u == case.host.u))
    print(f"\n{case.backend}/{case.real}: {len(case.host.u)} steps from k = "
          f"{case.recorded.first}; max |u_qemu - u_host| = {gap.max():.3e} A (step "
          f"{case.recorded.first + worst}), {identical}/{gap.size} inputs bit-identical, "
          f"{int(np.sum(case.qemu.iterations != case.host.iterations))} steps with other "
          f"iteration counts; QEMU {case.qemu.seconds:.1f} s "
          f"({case.qemu_host_libm.seconds:.1f} s with the host's libm), "
          f"host {case.host.seconds * 1e3:.1f} ms")
    assert np.all(np.isfinite(case.qemu.u))
    np.testing.assert_array_equal(case.qemu.code, case.host.code)
    assert gap.max() <= TOLERANCE[case.real], (worst, case.qemu.u[worst], case.host.u[worst])
    if case.real == "double":
        # the same arithmetic up to libm's last bits: the solvers take the same path (a
        # robustness claim, not a CPU's bits: the active-set decisions of this window are
        # far from ties, so sin/cos values a few ulps apart do not change them)
        np.testing.assert_array_equal(case.qemu.iterations, case.host.iterations)


def test_with_the_hosts_sin_and_cos_the_target_is_bit_identical(case: Case) -> None:
    """Only libm differs: the generated sources and headers call no libm function besides the
    tabled and the exact ones, and with the host's sin and cos the target returns the host's
    bits at every step."""
    call = re.compile(r"\b([A-Za-z_][A-Za-z0-9_]*)\s*\(")
    found = set()
    for source in sorted(p for p in case.folder.rglob("*") if p.suffix in (".c", ".h")):
        text = re.sub(r"/\*.*?\*/", "", source.read_text(encoding="utf-8"), flags=re.S)
        for name in call.findall(text):
            base = name[:-1] if name.endswith("f") and name[:-1] in LIBM else name
            if base in LIBM:
                found.add(base)
    assert found <= set(TABLED + EXACT), sorted(found)
    assert set(TABLED) <= found  # the table is used: the check is not vacuous
    # exact on any host CPU: both sides run the same C with the same sin/cos values (the
    # host's, tabled into the target) and IEEE basic operations, correctly rounded on both;
    # -std=c99 keeps gcc from contracting a*b+c into an FMA (-ffp-contract=off)
    np.testing.assert_array_equal(case.qemu_host_libm.u, case.host.u)
    np.testing.assert_array_equal(case.qemu_host_libm.code, case.host.code)
    np.testing.assert_array_equal(case.qemu_host_libm.iterations, case.host.iterations)


@pytest.mark.parametrize(("body", "status", "says"), [
    ("return 0;", 0, ""),
    ("return 3;", 1, ""),
    ("__builtin_trap(); return 0;", 1, "FAULT: the harness took an exception"),
], ids=["returns-0", "returns-3", "faults"])
def test_the_emulation_ends_with_mains_status(body: str, status: int, says: str,
                                              tmp_path: Path) -> None:
    """startup.S ends QEMU in every case, so a broken harness fails the test instead of hanging
    it: main's 0 exits 0, anything else 1, and a fault (here an undefined instruction) prints
    one line and exits 1."""
    main_c = tmp_path / "main.c"
    main_c.write_text(f"int main(void);\nint main(void)\n{{\n    {body}\n}}\n", encoding="utf-8")
    elf = tmp_path / "main.elf"
    _tool([tool("gcc"), *crossbuild.TARGET_FLAGS, *crossbuild.STRICT_FLAGS, "-nostartfiles",
           "-T", str(HARNESS / "mps2_an386.ld"), str(HARNESS / "startup.S"), str(main_c),
           "-o", str(elf)])
    done = subprocess.run(qemu_command(elf), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=QEMU_TIMEOUT_SECONDS, check=False)
    assert done.returncode == status, done.stderr
    assert (says in done.stderr) if says else "FAULT" not in done.stderr, done.stderr
