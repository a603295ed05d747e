"""The generated C linear algebra (expm, LU) compiled through cffi, against scipy and numpy."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from conftest import compilers, defined_symbols, example, random_points

from slmpcgen.codegen.templates import PADE_THETAS, render, render_linalg
from slmpcgen.errors import BuildError
from slmpcgen.formulations.condensed import discretize, linearize
from slmpcgen.native.cbuild import DEFAULT_COMPILE_ARGS, LoadedC, load_c

# the kernels' largest order: the largest example's augmented matrix, vsa_chain3's 21 + 9 + 1
MAX_N = 32
CDEF = """
#define TST_LINALG_OK 0
#define TST_LINALG_ERR_SIZE -1
#define TST_LINALG_ERR_NONFINITE -2
#define TST_LINALG_ERR_SINGULAR -3
#define TST_LINALG_ERR_OVERFLOW -4
int tst_expm(int n, const double *a, double *e, double *work);
void tst_expm_params(double norm1, int *m, int *s);
int tst_lu_factor(int n, double *a, int *piv);
void tst_lu_solve(int n, const double *lu, const int *piv, double *b, int nrhs);
"""

# Tolerance of expm, relative in the Frobenius norm: EXPM_TOL * max(1, kappa), kappa the
# relative condition number of exp at A (see condition()). Both our result and scipy's come
# from scaling and squaring, which in practice behaves as backward stable (Higham 2005,
# Section 3; scipy runs Al-Mohy & Higham 2009): each is exp(A + dA) with ||dA|| of order
# n u ||A||, u = 1.1e-16, so each is within about kappa * n * u of exp(A), and their difference
# within twice that. Storing the result alone costs u, hence max(1, kappa) (kappa -> 0 with A).
# EXPM_TOL = 1e-12 is ~10^4 u: room for n <= 16 and the constants of the two evaluations.
EXPM_TOL = 1.0e-12
# LU solve of systems with condition number <= 10: the error is ~ 10 * n * u; 1e-12 is ample.
LU_TOL = 1.0e-12


@dataclass(frozen=True)
class Kernels:
    """The compiled kernels with numpy-facing wrappers."""

    c: LoadedC

    def expm(self, a: np.ndarray) -> tuple[int, np.ndarray]:
        n = a.shape[0] if a.ndim == 2 else 0
        a = np.ascontiguousarray(a, dtype=np.float64)
        e = np.full_like(a, np.nan)
        work = np.full(max(1, 7 * n * n), np.nan)  # TST_EXPM_WORK(n)
        status = self.c.lib.tst_expm(n, self._buf(a), self._buf(e), self._buf(work))
        return int(status), e

    def params(self, norm1: float) -> tuple[int, int]:
        m, s = self.c.ffi.new("int *"), self.c.ffi.new("int *")
        self.c.lib.tst_expm_params(norm1, m, s)
        return int(m[0]), int(s[0])

    def lu_factor(self, a: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        lu = np.array(a, dtype=np.float64, order="C")
        piv = np.full(max(1, lu.shape[0]), -1, dtype=np.intc)
        status = self.c.lib.tst_lu_factor(lu.shape[0], self._buf(lu),
                                          self.c.ffi.from_buffer("int[]", piv))
        return int(status), lu, piv

    def solve(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        status, lu, piv = self.lu_factor(a)
        assert status == self.c.lib.TST_LINALG_OK
        x = np.array(b, dtype=np.float64, order="C")
        self.c.lib.tst_lu_solve(a.shape[0], self._buf(lu), self.c.ffi.from_buffer("int[]", piv),
                                self._buf(x), x.shape[1])
        return x

    def _buf(self, array: np.ndarray) -> Any:
        return self.c.ffi.from_buffer("double[]", array)


def write_linalg(folder: Path, real: str = "double") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in render_linalg("tst", real, MAX_N).items():  # type: ignore[arg-type]
        (folder / name).write_text(text)
    return folder


@dataclass(frozen=True)
class FloatKernels:
    """The float build of expm: float32 in and out."""

    c: LoadedC

    def expm(self, a: np.ndarray) -> tuple[int, np.ndarray]:
        n = a.shape[0]
        a32 = np.ascontiguousarray(a, dtype=np.float32)
        e = np.full_like(a32, np.nan)
        work = np.full(max(1, 7 * n * n), np.nan, dtype=np.float32)
        buf = self.c.ffi.from_buffer
        status = self.c.lib.tst_expm(n, buf("float[]", a32), buf("float[]", e),
                                     buf("float[]", work))
        return int(status), e.astype(np.float64)

    def params(self, norm1: float) -> tuple[int, int]:
        m, s = self.c.ffi.new("int *"), self.c.ffi.new("int *")
        self.c.lib.tst_expm_params(norm1, m, s)
        return int(m[0]), int(s[0])


@pytest.fixture(scope="module")
def float_kernels(tmp_path_factory: pytest.TempPathFactory) -> FloatKernels:
    src = write_linalg(tmp_path_factory.mktemp("linalg_f32_src"), "float")
    cdef = CDEF.replace("double", "float")
    flags = (*DEFAULT_COMPILE_ARGS, "-Wdouble-promotion", "-Wfloat-conversion")
    c = load_c(cdef, [src / "tst_linalg.c"], [src], tmp_path_factory.mktemp("linalg_f32"),
               flags, headers=["tst_linalg.h"])
    return FloatKernels(c)


@pytest.fixture(scope="module")
def kernels(tmp_path_factory: pytest.TempPathFactory) -> Kernels:
    src = write_linalg(tmp_path_factory.mktemp("linalg_src"))
    c = load_c(CDEF, [src / "tst_linalg.c"], [src], tmp_path_factory.mktemp("linalg_build"),
               headers=["tst_linalg.h"])
    return Kernels(c)


def fro(x: np.ndarray) -> float:
    """Frobenius norm that does not overflow for entries near 1e300 (it scales first)."""
    scale = float(np.max(np.abs(x), initial=0.0))
    return scale * float(np.linalg.norm(x / scale)) if scale > 0.0 else 0.0


def relative_error(ours: np.ndarray, ref: np.ndarray) -> float:
    return fro(ours - ref) / fro(ref)


def condition(a: np.ndarray, iterations: int = 3) -> float:
    """max(1, kappa), kappa = ||L_A||_F ||A||_F / ||exp(A)||_F the relative condition number
    of exp at A (L_A the Frechet derivative, Frobenius operator norm).

    ||L_A|| comes from the power method on L_A^* L_A = L_(A^T) L_A (Higham, Functions of
    Matrices, Algorithm 3.20), a few Frechet derivatives instead of the n^2 with which
    scipy.linalg.expm_cond forms L_A (seconds per matrix at n = 15). It is a lower bound, so
    a tolerance built on it is if anything stricter than one built on the exact kappa.
    """
    rng = np.random.default_rng(0)
    e = rng.normal(size=a.shape)
    e /= fro(e)
    gain = 0.0
    for _ in range(iterations):
        z = scipy.linalg.expm_frechet(a, e, compute_expm=False)
        gain = max(gain, fro(z))
        w = scipy.linalg.expm_frechet(a.T, z / fro(z), compute_expm=False)
        e = w / fro(w)
    kappa = gain * fro(a) / fro(scipy.linalg.expm(a))
    assert np.isfinite(kappa)
    return max(1.0, kappa)


def check_expm(kernels: Kernels, a: np.ndarray, label: str) -> tuple[np.ndarray, float]:
    """Assert the condition-scaled tolerance against scipy; return our exp(A) and kappa."""
    status, e = kernels.expm(a)
    assert status == 0, f"{label}: status {status}"
    kappa = condition(a)
    err = relative_error(e, scipy.linalg.expm(a))
    assert err <= EXPM_TOL * kappa, f"{label}: error {err:.3g}, kappa {kappa:.3g}"
    return e, kappa


def random_matrix(rng: np.random.Generator, n: int, norm1: float) -> np.ndarray:
    """A Gaussian matrix scaled to the given 1-norm. Above norm 100 it is first shifted so
    that its rightmost eigenvalue has real part 0: unshifted, exp(A) of a small matrix with
    norm 1e3 over- or underflows (exp(+-1000)), which tests nothing. A 1 x 1 matrix cannot be
    shifted without becoming 0, so its norm is capped at 300 instead (exp(+-300) is finite, and
    so are the squared entries scipy.linalg.expm_cond sums)."""
    if n == 1:
        return np.array([[rng.choice([-1.0, 1.0]) * min(norm1, 300.0)]])
    g = rng.normal(size=(n, n))
    if norm1 > 100.0:
        g -= np.linalg.eigvals(g).real.max() * np.eye(n)
    return g * (norm1 / np.linalg.norm(g, 1))


# --------------------------------------------------------------------------- expm


def test_expm_random_sizes_and_norms(kernels: Kernels) -> None:
    rng = np.random.default_rng(20050101)
    for n in range(1, 16):
        for norm1 in np.logspace(-6, 3, 10):
            check_expm(kernels, random_matrix(rng, n, float(norm1)), f"n={n} |A|={norm1:.1e}")


def test_expm_nilpotent(kernels: Kernels) -> None:
    """Strictly upper triangular: exp is a finite series, compared also with that series."""
    rng = np.random.default_rng(7)
    for n in range(1, 16):
        for scale in (1e-3, 1.0, 30.0):
            a = np.triu(rng.normal(size=(n, n)), 1) * scale
            e, kappa = check_expm(kernels, a, f"nilpotent n={n} scale={scale}")
            series, term = np.eye(n), np.eye(n)
            for k in range(1, n):
                term = term @ a / k
                series = series + term
            assert relative_error(e, series) <= EXPM_TOL * kappa


def test_expm_diagonal_is_exact_exponential(kernels: Kernels) -> None:
    rng = np.random.default_rng(8)
    for n in range(1, 16):
        d = rng.uniform(-20.0, 20.0, size=n)
        e, _ = check_expm(kernels, np.diag(d), f"diagonal n={n}")
        # Off the diagonal every Pade and squaring step works on zeros: exactly zero.
        assert np.all(e[~np.eye(n, dtype=bool)] == 0.0)
        # exp of a diagonal is conditioned by max |d_i| (per entry): kappa_i = |d_i|.
        np.testing.assert_allclose(np.diag(e), np.exp(d), rtol=EXPM_TOL * 20.0, atol=0.0)


def test_expm_badly_scaled(kernels: Kernels) -> None:
    """D A D^-1, D spanning 1e-4..1e4: the 1-norm grows by up to 1e8 and forces ~20 squarings.

    Known limitation, measured: Higham's 2005 algorithm over-scales these (s comes from
    ||D A D^-1||_1, not from the much smaller ||(D A D^-1)^k||^(1/k)), and each squaring
    amplifies the rounding, so the result is off exp(D A D^-1) = D exp(A) D^-1 by up to ~2e-2
    relative, where scipy (Al-Mohy & Higham 2009) is at 1e-16; an independent numpy transcription
    of Algorithm 2.3 shows the same errors. The condition-scaled tolerance still holds because
    kappa is huge here (up to ~1e15: a relative perturbation of a tiny entry moves the large
    ones), so this test checks the stated bound, not high accuracy.
    """
    rng = np.random.default_rng(9)
    for n in range(2, 16):
        d = np.logspace(-4, 4, n)
        a = rng.normal(size=(n, n)) / n
        b = (d[:, None] * a) / d[None, :]
        e, kappa = check_expm(kernels, b, f"badly scaled n={n}")
        # The similarity is exact in exact arithmetic: exp(D A D^-1) = D exp(A) D^-1.
        exact = (d[:, None] * scipy.linalg.expm(a)) / d[None, :]
        assert relative_error(e, exact) <= EXPM_TOL * kappa


def test_expm_zero_and_empty(kernels: Kernels) -> None:
    for n in range(1, 16):
        status, e = kernels.expm(np.zeros((n, n)))
        assert status == 0 and np.array_equal(e, np.eye(n))
    status, _ = kernels.expm(np.zeros((0, 0)))
    assert status == 0


def augmented(a: np.ndarray, b: np.ndarray, k: np.ndarray, ts: float) -> np.ndarray:
    nx, nu = b.shape
    aug = np.zeros((nx + nu + 1, nx + nu + 1))
    aug[:nx, :nx], aug[:nx, nx:nx + nu], aug[:nx, nx + nu] = a, b, k
    return aug * ts


def test_expm_augmented_random(kernels: Kernels) -> None:
    """[[A, B, K], [0, 0, 0]] T_s as in reference.discretize: singular, with zero rows."""
    rng = np.random.default_rng(10)
    for nx in range(1, 13):
        for nu in (1, 3):
            for ts in (1e-3, 1e-1, 1.0):
                a = rng.normal(size=(nx, nx)) * 10.0
                aug = augmented(a, rng.normal(size=(nx, nu)), rng.normal(size=nx), ts)
                check_expm(kernels, aug, f"augmented nx={nx} nu={nu} ts={ts}")


def test_expm_augmented_matches_reference_discretize(kernels: Kernels, example_name: str) -> None:
    spec, model = example(example_name)
    ts = spec.mpc.sample_time
    for x, u in random_points(example_name, 5, seed=11):
        lin = linearize(model, x, u)
        aug = augmented(lin.A_c, lin.B_c, lin.K_c, ts)
        assert aug.shape[0] <= MAX_N, (example_name, aug.shape)
        e, kappa = check_expm(kernels, aug, f"{example_name} at {x}")
        disc = discretize(lin, ts)
        nx, nu = lin.B_c.shape
        ref = np.column_stack([disc.A_d, disc.B_d, disc.K_d])
        assert relative_error(e[:nx], ref) <= EXPM_TOL * kappa
        # The bottom rows of the exponential are [0, I, 0] exactly: they stay zero throughout.
        bottom = np.zeros((nu + 1, nx + nu + 1))
        bottom[:nu, nx:nx + nu] = np.eye(nu)
        bottom[nu, nx + nu] = 1.0
        np.testing.assert_array_equal(e[nx:], bottom)


def test_pade_degree_and_scaling_follow_the_thresholds(kernels: Kernels) -> None:
    thetas = PADE_THETAS["double"]
    degrees = sorted(thetas)
    for i, m in enumerate(degrees[:-1]):
        theta = thetas[m]
        assert kernels.params(theta) == (m, 0)
        assert kernels.params(np.nextafter(theta, np.inf)) == (degrees[i + 1], 0)
    theta13 = thetas[13]
    assert kernels.params(0.0) == (3, 0)
    assert kernels.params(theta13) == (13, 0)
    for k in range(1, 40):
        assert kernels.params(theta13 * 2.0**k) == (13, k)
        assert kernels.params(np.nextafter(theta13 * 2.0**k, np.inf)) == (13, k + 1)
    rng = np.random.default_rng(12)
    for norm1 in 10.0 ** rng.uniform(-8, 12, size=200):
        m, s = kernels.params(norm1)
        assert m == min(d for d in degrees if d == 13 or norm1 <= thetas[d])
        if m == 13:
            assert norm1 / 2.0**s <= theta13 and (s == 0 or norm1 / 2.0 ** (s - 1) > theta13)


# Float build: the same condition-scaled bound with the single-precision unit roundoff,
# u = 6.0e-8: each evaluation is exp(A + dA) with ||dA|| of order n u ||A|| (the float Pade
# degrees 3, 5, 7 are chosen for a backward error <= u). Measured worst error / kappa over the
# cases below: 1.2e-7 (2 u). 1e-5 is ~170 u: room for n <= 16 and float's rounding in the
# squarings, and still 10^4 times tighter than what a double algorithm run in float without
# its own thresholds would be judged by.
EXPM_TOL_FLOAT = 1.0e-5


def test_float_pade_degrees_follow_the_single_precision_thresholds(
        float_kernels: FloatKernels) -> None:
    thetas = PADE_THETAS["float"]
    assert sorted(thetas) == [3, 5, 7]
    for m in (3, 5):
        theta = float(np.float32(thetas[m]))
        assert float_kernels.params(theta) == (m, 0)
        assert float_kernels.params(float(np.nextafter(np.float32(theta), np.float32(np.inf)))) \
            [0] == m + 2
    theta7 = float(np.float32(thetas[7]))
    for k in range(1, 20):
        m, s = float_kernels.params(theta7 * 2.0**k)
        assert (m, s) == (7, k)


def test_float_expm_against_scipy(float_kernels: FloatKernels, example_name: str) -> None:
    """Random matrices of every size and of norms up to 30 (exp(+-30) is well inside float's
    range; a larger norm tests over- and underflow of float, not the algorithm), and the
    examples' augmented matrices."""
    rng = np.random.default_rng(32)
    cases = [(random_matrix(rng, n, float(norm1)), f"n={n} |A|={norm1:.1e}")
             for n in range(1, 13, 3) for norm1 in np.logspace(-4, 1.5, 6)]
    spec, model = example(example_name)
    for x, u in random_points(example_name, 3, seed=33):
        lin = linearize(model, x, u)
        aug = augmented(lin.A_c, lin.B_c, lin.K_c, spec.mpc.sample_time)
        assert aug.shape[0] <= MAX_N, (example_name, aug.shape)
        cases.append((aug, f"{example_name} augmented"))
    worst = 0.0
    for a, label in cases:
        a = a.astype(np.float32).astype(np.float64)  # the matrix the float build sees
        status, e = float_kernels.expm(a)
        assert status == 0, label
        kappa = condition(a)
        err = relative_error(e, scipy.linalg.expm(a))
        worst = max(worst, err / kappa)
        assert err <= EXPM_TOL_FLOAT * kappa, f"{label}: error {err:.3g}, kappa {kappa:.3g}"
    print(f"float expm, {example_name}: worst error / kappa {worst:.3g}")


def test_expm_statuses(kernels: Kernels) -> None:
    lib = kernels.c.lib
    for bad in (np.nan, np.inf, -np.inf):
        a = np.eye(3)
        a[1, 2] = bad
        assert kernels.expm(a)[0] == lib.TST_LINALG_ERR_NONFINITE
    assert kernels.expm(np.zeros((MAX_N + 1, MAX_N + 1)))[0] == lib.TST_LINALG_ERR_SIZE
    assert kernels.expm(np.array([[1000.0]]))[0] == lib.TST_LINALG_ERR_OVERFLOW
    assert kernels.expm(np.zeros((MAX_N, MAX_N)))[0] == lib.TST_LINALG_OK


# --------------------------------------------------------------------------- LU


def well_conditioned(rng: np.random.Generator, n: int) -> np.ndarray:
    """U diag(s) V' with singular values in [1, 10]: condition number <= 10."""
    u, _ = np.linalg.qr(rng.normal(size=(n, n)))
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    a: np.ndarray = (u * rng.uniform(1.0, 10.0, size=n)) @ v.T
    return a


def test_lu_solve_matches_numpy(kernels: Kernels) -> None:
    rng = np.random.default_rng(13)
    for n in range(1, 16):
        for nrhs in sorted({1, 3, n}):
            a = well_conditioned(rng, n)
            b = rng.normal(size=(n, nrhs))
            x = kernels.solve(a, b)
            assert relative_error(x, np.linalg.solve(a, b)) <= LU_TOL, (n, nrhs)


def test_lu_pivots_and_factors(kernels: Kernels) -> None:
    """P A = L U with the LAPACK pivot convention (row k swapped with piv[k] >= k)."""
    rng = np.random.default_rng(14)
    for n in (1, 2, 5, 15):
        a = well_conditioned(rng, n)
        status, lu, piv = kernels.lu_factor(a)
        assert status == 0 and np.all(piv[:n] >= np.arange(n))
        permuted = a.copy()
        for k, p in enumerate(piv[:n]):
            permuted[[k, p]] = permuted[[p, k]]
        lower = np.tril(lu, -1) + np.eye(n)
        np.testing.assert_allclose(lower @ np.triu(lu), permuted, rtol=0, atol=1e-13)
    # A zero leading entry needs the swap.
    x = kernels.solve(np.array([[0.0, 1.0], [2.0, 0.0]]), np.array([[3.0], [4.0]]))
    # exact on any CPU: 4/2 and 3/1 are exact in binary floating point
    np.testing.assert_array_equal(x, [[2.0], [3.0]])


def test_lu_singular_and_nonfinite(kernels: Kernels) -> None:
    lib = kernels.c.lib
    # 4 - 0.5 * 2 * 4 is exactly 0 after the pivot swap.
    assert kernels.lu_factor(np.array([[1.0, 2.0], [2.0, 4.0]]))[0] == lib.TST_LINALG_ERR_SINGULAR
    assert kernels.lu_factor(np.zeros((3, 3)))[0] == lib.TST_LINALG_ERR_SINGULAR
    a = np.random.default_rng(15).normal(size=(5, 5))
    a[:, 2] = 0.0
    assert kernels.lu_factor(a)[0] == lib.TST_LINALG_ERR_SINGULAR
    a = np.eye(4)
    a[3, 0] = np.nan
    assert kernels.lu_factor(a)[0] == lib.TST_LINALG_ERR_NONFINITE
    assert lib.TST_LINALG_ERR_SINGULAR not in (lib.TST_LINALG_OK, lib.TST_LINALG_ERR_NONFINITE,
                                               lib.TST_LINALG_ERR_SIZE,
                                               lib.TST_LINALG_ERR_OVERFLOW)


# --------------------------------------------------------------------------- build


@pytest.mark.parametrize("real", ["double", "float"])
@pytest.mark.parametrize("cc", list(compilers()))
def test_generated_c_compiles_strictly(tmp_path: Path, cc: str, real: str) -> None:
    src = write_linalg(tmp_path, real)
    for source in ("tst_linalg.c",):
        done = subprocess.run(
            [cc, *DEFAULT_COMPILE_ARGS, f"-I{src}", "-c", str(src / source),
             "-o", str(tmp_path / "linalg.o")], capture_output=True, text=True, check=False)
        assert done.returncode == 0, done.stderr
    # The header stands alone.
    (tmp_path / "only_header.c").write_text('#include "tst_linalg.h"\nint tst_dummy;\n')
    done = subprocess.run([cc, *DEFAULT_COMPILE_ARGS, f"-I{src}", "-c",
                           str(tmp_path / "only_header.c"), "-o", str(tmp_path / "h.o")],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr


def test_rendering_is_deterministic() -> None:
    assert render_linalg("tst", "double", MAX_N) == render_linalg("tst", "double", MAX_N)
    files = render_linalg("vsa", "float", 8)
    text = "".join(files.values())
    assert "tst" not in text and "VSA_MAX_N 8" in text
    assert "double *" not in text and "const float *a" in text


def test_every_global_symbol_is_prefixed(tmp_path: Path) -> None:
    src = write_linalg(tmp_path)
    obj = tmp_path / "linalg.o"
    subprocess.run(["cc", *DEFAULT_COMPILE_ARGS, "-c", f"-I{src}", str(src / "tst_linalg.c"),
                    "-o", str(obj)], check=True)
    assert defined_symbols(obj) == ["tst_expm", "tst_expm_params", "tst_lu_factor",
                                    "tst_lu_solve"]


def test_compiler_error_is_one_line_build_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.c"
    bad.write_text("int broken(void) { return undeclared_name; }\n")
    with pytest.raises(BuildError) as info:
        load_c("int broken(void);", [bad], [tmp_path], tmp_path / "build")
    message = str(info.value)
    assert "\n" not in message and "error" in message and "undeclared_name" in message


def test_warning_is_an_error_under_default_flags(tmp_path: Path) -> None:
    src = tmp_path / "warn.c"
    src.write_text("int warn(int x) { int unused; return x; }\n")
    with pytest.raises(BuildError, match="unused"):
        load_c("int warn(int x);", [src], [tmp_path], tmp_path / "build")


def test_cdef_header_mismatch_is_a_build_error(tmp_path: Path) -> None:
    """The extension includes the headers, so a cdef they contradict fails in the wrapper."""
    (tmp_path / "f.h").write_text("double *f(double *x);\n")
    (tmp_path / "f.c").write_text('#include "f.h"\ndouble *f(double *x) { return x; }\n')
    for cdef, needle in (("float *f(float *x);", "incompatible"), ("int g(int x);", "g")):
        with pytest.raises(BuildError, match=needle) as info:
            load_c(cdef, [tmp_path / "f.c"], [tmp_path], tmp_path / "build", headers=["f.h"])
        assert "\n" not in str(info.value) and "error" in str(info.value)


def test_two_builds_load_side_by_side(tmp_path: Path) -> None:
    loaded = []
    for value in (1, 2):
        src = tmp_path / f"v{value}" / "v.c"
        src.parent.mkdir()
        src.write_text(f"int version(void) {{ return {value}; }}\n")
        loaded.append(load_c("int version(void);", [src], [src.parent], tmp_path / "build"))
    assert loaded[0].module_name != loaded[1].module_name
    assert (loaded[0].lib.version(), loaded[1].lib.version()) == (1, 2)
    again = load_c("int version(void);", [tmp_path / "v1" / "v.c"], [tmp_path / "v1"],
                   tmp_path / "build")
    assert again.module_name == loaded[0].module_name and again.lib.version() == 1


def test_templates_are_found_as_package_resources() -> None:
    import importlib.resources

    names = {p.name for p in importlib.resources.files("slmpcgen.templates").iterdir()}
    assert {"linalg.h.j2", "linalg.c.j2"} <= names
    assert render("linalg.h.j2", {"prefix": "p", "PREFIX": "P", "real": "double", "max_n": 3,
                                  "header": "p_linalg.h"}).startswith("/*\n * p_linalg.h")
