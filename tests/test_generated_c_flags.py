"""The generated C under the flags embedded builds use, and the float32 build's literals (issue 18).

* ``-ffinite-math-only`` (alone, or implied by ``-ffast-math`` and ``-Ofast``) stops the build of
  every file of ours with one ``#error`` saying which flag to drop: it lets the compiler delete
  the NaN and infinity checks (``isfinite``) that keep non-finite states and references and
  overflowing QPs away from the solver and from ``u``. The other fast-math options are fine:
  with ``-fno-finite-math-only`` added, ``-ffast-math`` and ``-Ofast`` builds of the VSA, the
  cart-pole and a model whose mass matrix is singular on a whole region of states run the
  safety driver of ``tests/test_c_safety.py`` clean under ASan + UBSan, hostile inputs included.
* Memory safety does not rest on those checks: with the ``#error`` removed, a ``-ffast-math``
  build fed NaN, infinities and huge values writes nothing out of bounds. It used to: the
  active-set solver decided with a floating comparison (``d2 <= tol * dd``, false for a NaN)
  whether the row being added was dependent, and with all n rows active it appended an
  (n + 1)-th one past the end of R (ASan: index 40 out of bounds in ``cartpole_qp_factor``).
* float32 bounds are rounded inward (lower up, upper down), so an input clipped to them never
  leaves the model file's bounds as doubles; bounds with no float between them, and constants
  beyond float's range, are one-line errors naming the file and the key (exit 2).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES

from slmpcgen import __version__
from slmpcgen.cli import main
from slmpcgen.codegen.emit import folder_sources, generate
from slmpcgen.codegen.templates import render
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

#: A pendulum whose inertia 1 + tanh(100 q + 50) is exactly 0 in double for q < -0.69 (tanh
#: rounds to -1): the driver's random states (q in [-1, 1]) hit a singular mass matrix about one
#: step in seven, and near-singular ones (huge accelerations) around it.
SINGULAR_MASS = """\
name: singular_mass
parameters: {b: 0.5, k: 2.0}
states: [q, dq]
inputs: [tau]
dynamics:
  q: dq
  dq: tau - b*dq - k*sin(q)
mass_matrix:
  states: [dq]
  matrix: [[1 + tanh(100*q + 50)]]
outputs: {q: q}
constraints: {dq: [-5, 5]}
input_bounds: {tau: [-3, 3]}
mpc: {sample_time: 0.02, horizon: 10, output_weights: [10.0], input_rate_weights: [0.01]}
simulation: {initial_state: [0, 0], initial_input: [0]}
"""
MODELS = ("vsa_reaction_wheel", "cartpole", "singular_mass")
#: The flags that imply -ffinite-math-only: every file of ours refuses them.
REFUSED = {"fast-math": ("-O2", "-ffast-math"), "finite-math-only": ("-O2", "-ffinite-math-only"),
           "Ofast": ("-Ofast",)}
#: The rest of fast-math: runs clean (-Ofast on the cart-pole only: each sanitized build takes
#: ~8 s on the 2-core machine, and the whole module ~60 s).
ALLOWED = {"fast-math": ("-O2", "-ffast-math", "-fno-finite-math-only"),
           "Ofast": ("-Ofast", "-fno-finite-math-only")}
ALLOWED_CASES = [(name, "fast-math") for name in MODELS] + [("cartpole", "Ofast")]
SANITIZE = ("-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer")
STRICT = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror")
SANITIZER_REPORT = re.compile(r"Sanitizer|runtime error|==\d+==ERROR")
ENV = {**os.environ, "ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0",
       "UBSAN_OPTIONS": "print_stacktrace=1"}
STEPS = 300
SEED = 11


def refusal(prefix: str) -> str:
    return (f"{prefix}: -ffinite-math-only (implied by -ffast-math and -Ofast) removes the NaN "
            "and infinity checks the controller needs: drop it, or add -fno-finite-math-only")


@pytest.fixture(scope="module")
def specs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, ModelSpec]:
    path = tmp_path_factory.mktemp("models") / "singular_mass.yaml"
    path.write_text(SINGULAR_MASS, encoding="utf-8")
    return {name: load_spec(path if name == "singular_mass" else EXAMPLES / f"{name}.yaml")
            for name in MODELS}


@pytest.fixture(scope="module")
def folders(specs: dict[str, ModelSpec],
            tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The default (double, active-set) controller of each model."""
    return {name: generate(spec, tmp_path_factory.mktemp(name) / name).folder
            for name, spec in specs.items()}


def ours(folder: Path, prefix: str) -> list[Path]:
    return [path for path, _ in folder_sources(folder, prefix)]


def safety_driver(spec: ModelSpec) -> str:
    """``templates/safety_main.c.j2`` for ``spec`` (as tests/test_c_safety.py renders it)."""
    x0, u0 = initial_conditions(spec)
    y0 = NumericModel(build_symbolic(spec)).outputs(x0, u0)

    def literals(values: np.ndarray) -> str:
        return ", ".join(repr(float(v)) for v in values)

    return render("safety_main.c.j2", {
        "banner": f"Generated by slmpcgen {__version__} for the {spec.name} controller "
                  "(tests/test_generated_c_flags.py).",
        "prefix": spec.name, "PREFIX": spec.name.upper(), "example_x0": literals(x0),
        "example_u0": literals(u0), "example_r": literals(y0)})


#: A driver that checks nothing but survives everything: random states and references, about one
#: step in two made hostile (NaN, +-inf, +-1e300, +-DBL_MAX in one entry, or a state 10^(1..12)
#: away),
#: a re-init at u0 whenever u comes back non-finite. It counts those (expected under fast-math:
#: nothing detects NaN any more); the sanitizers judge the memory.
LENIENT = r"""
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "@P@.h"
#define NX @UP@_NX
#define NU @UP@_NU
#define NR (@UP@_N * @UP@_NY)
static @P@_workspace ws;
static const @P@_real x0[NX] = { @X0@ };
static const @P@_real u0[NU] = { @U0@ };
static const @P@_real y0[@UP@_NY] = { @Y0@ };
static unsigned long long rng;
static double uniform(void)
{
    unsigned long long z = (rng += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    z ^= z >> 31;
    return 2.0 * ((double)(z >> 11) * (1.0 / 9007199254740992.0)) - 1.0;
}
int main(int argc, char **argv)
{
    static const double special[7] = {0, 0, 0, 1e300, -1e300, DBL_MAX, -DBL_MAX};
    @P@_real x[NX], r[NR], u[NU];
    long k, steps = argc > 1 ? strtol(argv[1], NULL, 10) : 100, nonfinite = 0;
    int i;
    rng = argc > 2 ? strtoull(argv[2], NULL, 10) : 1;
    if (@P@_init(&ws, u0) != 0) {
        return 1;
    }
    for (k = 0; k < steps; ++k) {
        double scale = 1;
        int kind = (int)(7 * (uniform() + 1)), e = (int)((NX + NR) * 0.5 * (uniform() + 1));
        if (kind == 7) {
            scale = pow(10, 1 + 11 * 0.5 * (uniform() + 1));
        }
        for (i = 0; i < NX; ++i) {
            x[i] = x0[i] + scale * (1 + fabs(x0[i])) * uniform();
        }
        for (i = 0; i < NR; ++i) {
            r[i] = y0[i % @UP@_NY] + (1 + fabs(y0[i % @UP@_NY])) * uniform();
        }
        if (kind < 7) {
            double v = kind == 0 ? NAN : (kind == 1 ? INFINITY : (kind == 2 ? -INFINITY
                                                                            : special[kind]));
            if (e < NX) {
                x[e] = v;
            } else {
                r[e - NX] = v;
            }
        }
        (void)@P@_step(&ws, x, r, u);
        for (i = 0; i < NU; ++i) {
            if (!isfinite(u[i])) {
                ++nonfinite;
                (void)@P@_init(&ws, u0);
                break;
            }
        }
    }
    printf("steps %ld\nnonfinite_u %ld\n", steps, nonfinite);
    return 0;
}
"""


def lenient_driver(spec: ModelSpec) -> str:
    x0, u0 = initial_conditions(spec)
    y0 = NumericModel(build_symbolic(spec)).outputs(x0, u0)
    fill = {"@P@": spec.name, "@UP@": spec.name.upper(),
            "@X0@": ", ".join(repr(float(v)) for v in x0),
            "@U0@": ", ".join(repr(float(v)) for v in u0),
            "@Y0@": ", ".join(repr(float(v)) for v in y0)}
    text = LENIENT
    for key, value in fill.items():
        text = text.replace(key, value)
    return text


def build(folder: Path, prefix: str, driver: str, out: Path, flags: tuple[str, ...],
          driver_flags: tuple[str, ...], only: str | None = None) -> Path:
    """``driver`` compiled with ``driver_flags``, our sources of ``folder`` with ``flags`` (both
    with the sanitizers and the strict warnings), linked with ``flags``. ``only``: recompile
    that source alone, the other objects in ``out`` being those of an earlier call."""
    out.mkdir(parents=True, exist_ok=True)
    main_c = out / "driver.c"
    main_c.write_text(driver, encoding="utf-8")
    every = [(main_c, driver_flags), *((path, flags) for path in ours(folder, prefix))]
    objects = [out / f"{i:02d}_{path.stem}.o" for i, (path, _) in enumerate(every)]
    jobs = [(i, job) for i, job in enumerate(every) if only is None or job[0].name == only]

    def compile_one(job: tuple[int, tuple[Path, tuple[str, ...]]]
                    ) -> subprocess.CompletedProcess[str]:
        i, (path, extra) = job
        return subprocess.run(["gcc", *STRICT, *extra, *SANITIZE, f"-I{folder}", "-c", str(path),
                               "-o", str(objects[i])], capture_output=True, text=True,
                              check=False)

    with ThreadPoolExecutor(max_workers=2) as pool:
        for (_, (path, _)), done in zip(jobs, pool.map(compile_one, jobs)):
            assert done.returncode == 0, f"{path.name}: {done.stderr}"
    exe = out / "driver"
    done = subprocess.run(["gcc", *flags, *SANITIZE, "-o", str(exe), *map(str, objects), "-lm"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    return exe


def run(exe: Path, steps: int = STEPS) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(exe), str(steps), str(SEED)], capture_output=True, text=True,
                          check=False, env=ENV, timeout=300)


# ----------------------------------------------------------------------------- (a) flags

@pytest.mark.parametrize("flag", sorted(REFUSED))
@pytest.mark.parametrize("name", MODELS)
def test_finite_math_only_stops_the_build(folders: dict[str, Path], name: str,
                                          flag: str) -> None:
    """Every source of ours fails with the one #error line that names the flag to drop; the
    public header alone does not (the application may use any flags)."""
    folder = folders[name]
    compilers = ["gcc"] + (["clang"] if shutil.which("clang") and name == MODELS[0] else [])
    for cc in compilers:
        for path in ours(folder, name):
            done = subprocess.run([cc, "-std=c99", *REFUSED[flag], f"-I{folder}",
                                   "-fsyntax-only", str(path)], capture_output=True, text=True,
                                  check=False)
            assert done.returncode != 0, (cc, path.name)
            errors = [line for line in done.stderr.splitlines() if ": error:" in line]
            assert len(errors) == 1 and refusal(name) in errors[0], (cc, path.name, done.stderr)
        example = subprocess.run([cc, "-std=c99", *REFUSED[flag], *STRICT[1:], f"-I{folder}",
                                  "-fsyntax-only", str(folder / "example_main.c")],
                                 capture_output=True, text=True, check=False)
        assert example.returncode == 0, (cc, example.stderr)


@pytest.mark.parametrize(("name", "flag"), ALLOWED_CASES,
                         ids=[f"{n}-{f}" for n, f in ALLOWED_CASES])
def test_fast_math_without_finite_math_only_runs_clean(
        specs: dict[str, ModelSpec], folders: dict[str, Path], name: str, flag: str,
        tmp_path: Path) -> None:
    """-ffast-math / -Ofast with -fno-finite-math-only (driver and controller alike), ASan and
    UBSan: the safety driver's random and special steps, every check of it passing (u finite and
    within its bounds, non-finite x or r refused, errors hold the previous input)."""
    exe = build(folders[name], name, safety_driver(specs[name]), tmp_path, ALLOWED[flag],
                ALLOWED[flag])
    done = run(exe)
    assert SANITIZER_REPORT.search(done.stderr) is None, done.stderr
    assert done.returncode == 0, done.stderr
    counts = dict(re.findall(r"^status (-?\d+) (\d+)$", done.stdout, re.M))
    assert int(counts.get("-1", 0)) > 0 and int(counts.get("0", 0)) > 0, done.stdout
    if name == "singular_mass":
        assert int(counts.get("-2", 0)) > 0, done.stdout  # the singular region was reached


def test_without_the_guard_fast_math_is_still_memory_safe(
        specs: dict[str, ModelSpec], folders: dict[str, Path], tmp_path: Path) -> None:
    """The cart-pole with the #error removed and -O2 -ffast-math: nothing detects NaN any more,
    yet nothing is written out of bounds over 1000 steps, half of them hostile (measured the
    same on the VSA and the singular-mass model); the solver without its integer guard
    (q >= n) shows the driver finding the write it used to make."""
    name = "cartpole"
    folder = Path(shutil.copytree(folders[name], tmp_path / name))
    for path in [*ours(folder, name), folder / f"{name}_data.h"]:
        text = path.read_text(encoding="utf-8")
        path.write_text(re.sub(r"^#error .*$", "", text, flags=re.M), encoding="utf-8")
    flags = REFUSED["fast-math"]
    exe = build(folder, name, lenient_driver(specs[name]), tmp_path / "build", flags, ("-O1",))
    done = run(exe, 1000)
    assert SANITIZER_REPORT.search(done.stderr) is None, done.stderr
    assert done.returncode == 0 and "steps 1000" in done.stdout, done.stderr
    solver = folder / f"{name}_qp_dense.c"
    text = solver.read_text(encoding="utf-8")
    assert text.count("const int dependent = q >= n || ") == 1
    solver.write_text(text.replace("q >= n || ", ""), encoding="utf-8")
    exe = build(folder, name, lenient_driver(specs[name]), tmp_path / "build", flags, ("-O1",),
                only=solver.name)
    done = run(exe, 1000)
    assert done.returncode != 0
    assert f"{name}_qp_dense.c" in done.stderr and "out of bounds" in done.stderr, done.stderr


# ----------------------------------------------------------------------------- (b) float bounds

#: Bounds a float cannot hold: 0.3 and 1e-8 round outward to nearest (0.300000012, 9.99999994e-9),
#: -0.7 and -0.3 inward; the soft constraint's bounds are printed the same way.
FLOAT_BOUNDS = """\
name: float_bounds
parameters: {b: 0.1}
states: [p1, v1, p2, v2]
inputs: [a1, a2]
dynamics: {p1: v1, v1: a1 - b*v1, p2: v2, v2: a2 - b*v2}
outputs: {p1: p1, p2: p2}
constraints:
  v1: [-0.7, 0.3]
  p2: {bounds: [1.0e-8, 0.3], soft: {linear: 100, quadratic: 1}}
input_bounds: {a1: [-0.7, 0.3], a2: [1.0e-8, 0.3]}
mpc: {sample_time: 0.05, horizon: 8, output_weights: [10.0, 10.0], input_rate_weights: [0.01, 0.01]}
codegen: {precision: float32}
simulation: {initial_state: [0, 0, 0, 0], initial_input: [0, 0.1]}
"""
USER_BOUNDS = {"u": ((-0.7, 1e-8), (0.3, 0.3)), "g": ((-0.7, 1e-8), (0.3, 0.3))}
#: The nearest floats inside: 0.3 and 1e-8 are one ulp in from their nearest float, -0.7's
#: nearest (-0.699999988) is already inside.
assert float(np.float32(0.3)) > 0.3 and float(np.float32(1e-8)) < 1e-8
assert float(np.float32(-0.7)) > -0.7
UPPER_03 = float(np.nextafter(np.float32(0.3), np.float32(-np.inf)))
LOWER_1E8 = float(np.nextafter(np.float32(1e-8), np.float32(np.inf)))
LOWER_07 = float(np.float32(-0.7))


def c_array(text: str, name: str) -> list[float]:
    """The values the C compiler gives the entries of array ``name`` (float literals)."""
    match = re.search(rf"{name}\[\d+\] = \{{ (.*?) \}};", text)
    assert match is not None, name
    values = []
    for literal in match.group(1).split(", "):
        assert literal.endswith("f"), literal
        values.append(float(np.float32(literal[:-1])))  # the float nearest the decimal
    return values


def test_float_bounds_are_rounded_inward(tmp_path: Path) -> None:
    model = tmp_path / "float_bounds.yaml"
    model.write_text(FLOAT_BOUNDS, encoding="utf-8")
    spec = load_spec(model)
    folder = generate(spec, tmp_path / "float_bounds").folder
    data = (folder / "float_bounds_data.h").read_text(encoding="utf-8")
    for what, (lowers, uppers) in USER_BOUNDS.items():
        for printed, user, outward in ((c_array(data, f"float_bounds_{what}_lower"), lowers,
                                        -np.inf),
                                       (c_array(data, f"float_bounds_{what}_upper"), uppers,
                                        np.inf)):
            for value, bound in zip(printed, user):
                assert (value >= bound) if outward < 0 else (value <= bound), (what, value)
                # the nearest such float: one ulp further out is outside the user's bound
                beyond = float(np.nextafter(np.float32(value), np.float32(outward)))
                assert value == bound or ((beyond < bound) if outward < 0 else (beyond > bound))
    for what in ("u", "g"):
        assert c_array(data, f"float_bounds_{what}_upper") == [UPPER_03] * 2
        assert c_array(data, f"float_bounds_{what}_lower") == [LOWER_07, LOWER_1E8]

    # The C step, through cffi: u (float, read back as double) never leaves the user's bounds,
    # and reaches the bounds as printed, from the solver (references far away) and from the clip
    # of the held input (an init beyond the bounds, then an error step).
    c = GeneratedController(folder, tmp_path / "cffi")
    lower, upper = np.array([-0.7, 1e-8]), np.array([0.3, 0.3])
    rng = np.random.default_rng(SEED)
    seen = []
    for k in range(400):
        if k % 50 == 0:
            c.reset(rng.choice([-5.0, 5.0], size=2))
        x = rng.uniform(-1, 1, 4)
        target = rng.choice([-100.0, 100.0, 0.0], size=2)
        if k % 50 == 1:
            x[0] = np.nan  # an error step: the held input, clipped
        out = c.step(x, np.tile(target, (spec.mpc.horizon, 1)))
        assert np.all(out.u >= lower) and np.all(out.u <= upper), (k, out)
        seen.append(out.u)
    u = np.array(seen)
    assert u[:, 0].max() == UPPER_03 and u[:, 1].max() == UPPER_03
    assert u[:, 0].min() == LOWER_07 and u[:, 1].min() == LOWER_1E8


def test_double_bounds_are_the_users(tmp_path: Path) -> None:
    model = tmp_path / "float_bounds.yaml"
    model.write_text(FLOAT_BOUNDS.replace("float32", "double"), encoding="utf-8")
    folder = generate(load_spec(model), tmp_path / "float_bounds").folder
    data = (folder / "float_bounds_data.h").read_text(encoding="utf-8")
    assert "float_bounds_u_lower[2] = { -0.7, 1e-08 };" in data
    assert "float_bounds_u_upper[2] = { 0.3, 0.3 };" in data


def invoke_build(tmp_path: Path, text: str) -> tuple[int, str, Path]:
    model = tmp_path / "model.yaml"
    model.write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["build", str(model), "-o", str(out)])
    return result.exit_code, result.stderr, out


@pytest.mark.parametrize(("old", "new", "key"), [
    ("a1: [-0.7, 0.3]", "a1: [0.1, 0.10000000000000002]", "input_bounds.a1"),
    ("a2: [1.0e-8, 0.3]", "a2: [0.3, 0.3]", "input_bounds.a2"),
    ("v1: [-0.7, 0.3]", "v1: [1.0e-8, 1.0000000000000001e-08]", "constraints.v1"),
    ("bounds: [1.0e-8, 0.3]", "bounds: [0.7, 0.7]", "constraints.p2.bounds"),
])
def test_bounds_without_a_float_between_them(tmp_path: Path, old: str, new: str,
                                             key: str) -> None:
    assert FLOAT_BOUNDS.count(old) == 1
    code, stderr, out = invoke_build(tmp_path, FLOAT_BOUNDS.replace(old, new))
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'model.yaml'}: {key}: "
                                                   "no float32 value lies within"), stderr
    assert not out.exists()


# ----------------------------------------------------------------------------- (c) huge constants

@pytest.mark.parametrize(("edit", "key"), [
    (("dynamics: {p1: v1, v1: a1 - b*v1,", "dynamics: {p1: v1, v1: a1 - b*v1 + k*p1,"),
     "dynamics.v1"),
    (("output_weights: [10.0, 10.0]", "output_weights: [10.0, 1.0e300]"),
     "mpc.output_weights[1]"),
    (("linear: 100,", "linear: 1.0e39,"), "constraints.p2.soft.linear"),
])
def test_a_constant_beyond_float_range_is_one_line(tmp_path: Path, edit: tuple[str, str],
                                                   key: str) -> None:
    text = FLOAT_BOUNDS.replace("parameters: {b: 0.1}", "parameters: {b: 0.1, k: 1.0e300}")
    assert text.count(edit[0]) == 1
    code, stderr, out = invoke_build(tmp_path, text.replace(*edit))
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'model.yaml'}: {key}: "
                                                   "constant "), stderr
    assert "overflows a float" in lines[0] and "build in double" in lines[0]
    if key.startswith("dynamics"):
        assert "parameters.k = 1e+300" in lines[0]
    assert not out.exists()


def test_a_huge_parameter_that_folds_away_is_emitted(tmp_path: Path) -> None:
    """k / k folds to 1 before printing: nothing to print is beyond float, so the build works."""
    text = FLOAT_BOUNDS.replace("parameters: {b: 0.1}", "parameters: {b: 0.1, k: 1.0e300}")
    model = tmp_path / "model.yaml"
    model.write_text(text.replace("v1: a1 - b*v1,", "v1: a1*k/k - b*v1,"), encoding="utf-8")
    folder = generate(load_spec(model), tmp_path / "out").folder
    assert "e+300" not in (folder / "float_bounds_model.c").read_text(encoding="utf-8")
