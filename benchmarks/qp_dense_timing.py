"""Time the dense dual active-set solver (``templates/qp_dense.c.j2``) on the VSA closed loop.

Not a test. Records the condensed QPs of the first ``--steps`` steps of the reference closed loop
of ``examples/vsa_reaction_wheel.yaml`` on ``examples/vsa_reference_16s.csv``, then:

* the C solver (rendered in double, compiled with the project's flags, ``-O2``) in a small C
  harness that times ``{p}_qp_solve`` alone with ``clock_gettime(CLOCK_MONOTONIC)`` over
  ``--repeat`` calls per QP (H is copied back before each call, outside the timed region, since
  the solver overwrites it), cold (no warm start) and warm (the previous step's final active
  set, chained as in a closed loop); A is the dense row-major matrix behind the ``row`` /
  ``product`` operator;
* OSQP's Python API on the same QPs in the same run, with the model's settings (eps 1e-5, no
  polishing) as the reference controller runs it: one solver, ``update(q, l, u, Px, Ax)`` then
  ``solve()`` per QP, timed with ``time.perf_counter`` around both calls (P and A change every
  step, and OSQP refactors in ``update``), warm-started and not.

Per QP the minimum over the repeats is kept; the medians (and p90, max) are over the QPs.

    python benchmarks/qp_dense_timing.py [--steps 200] [--repeat 20]
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import osqp

from slmpcgen.arrays import Array, Mask
from slmpcgen.backends.active_set import render_qp_dense
from slmpcgen.backends.qp_dense import QP_INFTY, solve_qp_dual
from slmpcgen.formulations.condensed import csc_pattern, csc_values
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.cbuild import DEFAULT_COMPILE_ARGS, load_c
from slmpcgen.tools.bench import closed_loop_qps
from slmpcgen.tools.simulate import load_reference

ROOT = Path(__file__).resolve().parent.parent
PREFIX = "qpb"

HARNESS_H = """\
#ifndef QPB_HARNESS_H
#define QPB_HARNESS_H
/* Solve `reps` times from fresh copies of H and of the warm start; seconds[k] is the time of
 * call k. Returns the status of the last call; active / n_active / iterations are its output. */
int qpb_time(int n, int m, const double *H, const double *g, const double *a, const double *lb,
             const double *ub, const int *warm, int n_warm, int reps, double *seconds,
             double *x, int *active, int *n_active, int *iterations);
#endif
"""

HARNESS_C = """\
#define _POSIX_C_SOURCE 199309L
#include <string.h>
#include <time.h>

#include "qpb_harness.h"
#include "qpb_qp_dense.h"

typedef struct {
    int n;
    int m;
    const double *a;
} qpb_dense;

static void qpb_row(const void *ctx, int i, double *a)
{
    const qpb_dense *d = ctx;
    memcpy(a, d->a + (size_t)i * (size_t)d->n, (size_t)d->n * sizeof *a);
}

static void qpb_product(const void *ctx, const double *x, double *ax)
{
    const qpb_dense *d = ctx;
    for (int i = 0; i < d->m; ++i) {
        const double *row = d->a + (size_t)i * (size_t)d->n;
        double sum = 0;
        for (int j = 0; j < d->n; ++j) {
            sum += row[j] * x[j];
        }
        ax[i] = sum;
    }
}

static double qpb_h[QPB_QP_MAX_N * QPB_QP_MAX_N];
static qpb_qp_work qpb_work;

int qpb_time(int n, int m, const double *H, const double *g, const double *a, const double *lb,
             const double *ub, const int *warm, int n_warm, int reps, double *seconds,
             double *x, int *active, int *n_active, int *iterations)
{
    const qpb_dense dense = {.n = n, .m = m, .a = a};
    const qpb_qp_rows rows = {.row = qpb_row, .product = qpb_product, .ctx = &dense};
    int status = 0;
    for (int k = 0; k < reps; ++k) {
        struct timespec t0;
        struct timespec t1;
        memcpy(qpb_h, H, (size_t)n * (size_t)n * sizeof *H);
        memcpy(active, warm, (size_t)n_warm * sizeof *warm);
        *n_active = n_warm;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        status = qpb_qp_solve(n, m, qpb_h, g, &rows, lb, ub, x, active, n_active, 10000,
                              &qpb_work, iterations);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        seconds[k] = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    }
    return status;
}
"""

CDEF = """
int qpb_time(int n, int m, const double *H, const double *g, const double *a, const double *lb,
             const double *ub, const int *warm, int n_warm, int reps, double *seconds,
             double *x, int *active, int *n_active, int *iterations);
"""


def record_vsa_qps(steps: int) -> tuple[list[CondensedQP], tuple[Mask, Mask]]:
    """The condensed QPs of the first ``steps`` steps of the reference VSA closed loop, and the
    sparsity patterns of P and A."""
    spec = load_spec(ROOT / "examples" / "vsa_reaction_wheel.yaml")
    model = NumericModel(build_symbolic(spec))
    reference = load_reference(ROOT / "examples" / "vsa_reference_16s.csv", spec,
                               (steps - 1) * spec.mpc.sample_time)
    recorded = list(closed_loop_qps(spec, model, reference))
    layout = make_layout(spec)
    return recorded, (layout.p_pattern(), layout.a_pattern())


def build_harness(folder: Path, max_n: int, max_m: int, flags: list[str]) -> Any:
    """The rendered solver and the timing harness, compiled and loaded through cffi."""
    for name, text in render_qp_dense(PREFIX, "double", max_n, max_m).items():
        (folder / name).write_text(text)
    (folder / "qpb_harness.h").write_text(HARNESS_H)
    (folder / "qpb_harness.c").write_text(HARNESS_C)
    return load_c(CDEF, [folder / "qpb_qp_dense.c", folder / "qpb_harness.c"], [folder],
                  folder / "build", flags, headers=["qpb_harness.h"])


class CTimer:
    """Calls the harness on numpy arrays."""

    def __init__(self, loaded: Any, max_n: int) -> None:
        self.ffi, self.lib, self.max_n = loaded.ffi, loaded.lib, max_n

    def run(self, qp: CondensedQP, warm: tuple[int, ...], reps: int
            ) -> tuple[float, int, int, tuple[int, ...], Array]:
        """(min seconds, status, iterations, final active set, x)."""
        ffi = self.ffi
        n, m = qp.P.shape[0], qp.A.shape[0]
        arrays = [np.ascontiguousarray(v, dtype=np.float64) for v in
                  (qp.P, qp.q, qp.A, np.clip(qp.l, -QP_INFTY, QP_INFTY),
                   np.clip(qp.u, -QP_INFTY, QP_INFTY))]
        warm_buf = np.array([*warm, 0], dtype=np.intc)
        seconds = np.zeros(reps)
        x = np.zeros(n)
        active = np.zeros(self.max_n, dtype=np.intc)
        count, iterations = ffi.new("int *"), ffi.new("int *")
        status = self.lib.qpb_time(n, m, *(ffi.from_buffer("double[]", v) for v in arrays),
                                   ffi.from_buffer("int[]", warm_buf), len(warm), reps,
                                   ffi.from_buffer("double[]", seconds),
                                   ffi.from_buffer("double[]", x),
                                   ffi.from_buffer("int[]", active), count, iterations)
        return (float(seconds.min()), int(status), int(iterations[0]),
                tuple(int(v) for v in active[: count[0]]), x)


def time_osqp(qps: list[CondensedQP], masks: tuple[Mask, Mask], reps: int, warm: bool,
              eps: float) -> Array:
    """Per QP, the minimum over ``reps`` passes of update + solve with OSQP's Python API, with
    the reference controller's sparsity patterns (P's upper triangle, A's structural nonzeros).
    """
    p_mask, a_mask = masks
    best = np.full(len(qps), np.inf)
    for _ in range(reps):
        solver = osqp.OSQP()
        first = qps[0]
        solver.setup(csc_pattern(p_mask, csc_values(first.P, p_mask)), first.q,
                     csc_pattern(a_mask, csc_values(first.A, a_mask)),
                     np.maximum(first.l, -QP_INFTY), np.minimum(first.u, QP_INFTY),
                     eps_abs=eps, eps_rel=eps, max_iter=4000, verbose=False,
                     warm_starting=warm, polishing=False)
        for k, qp in enumerate(qps):
            px, ax = csc_values(qp.P, p_mask), csc_values(qp.A, a_mask)
            low, up = np.maximum(qp.l, -QP_INFTY), np.minimum(qp.u, QP_INFTY)
            start = time.perf_counter()
            solver.update(q=qp.q, l=low, u=up, Px=px, Ax=ax)
            solver.solve(raise_error=False)
            best[k] = min(best[k], time.perf_counter() - start)
    return best


def stats(label: str, seconds: Array) -> str:
    us = np.asarray(seconds) * 1e6
    return (f"{label:<40s} {np.median(us):9.1f} {np.percentile(us, 90):9.1f} "
            f"{us.max():9.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--cflags", default="",
                        help="flags appended to the project's (e.g. '-O3 -march=native')")
    args = parser.parse_args(argv)
    flags = [*DEFAULT_COMPILE_ARGS, *args.cflags.split()]

    qps, masks = record_vsa_qps(args.steps)
    n, m = qps[0].P.shape[0], qps[0].A.shape[0]
    with tempfile.TemporaryDirectory() as tmp:
        timer = CTimer(build_harness(Path(tmp), n, m, flags), n)
        cold_t, warm_t, cold_it, warm_it = [], [], [], []
        previous: tuple[int, ...] = ()
        worst_first_input = 0.0
        for qp in qps:
            t, status, it, _, x_cold = timer.run(qp, (), args.repeat)
            assert status == 0, status
            cold_t.append(t)
            cold_it.append(it)
            t, status, it, previous, x_warm = timer.run(qp, previous, args.repeat)
            assert status == 0, status
            warm_t.append(t)
            warm_it.append(it)
            ref = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
            worst_first_input = max(worst_first_input, float(np.abs(x_cold[:3] - ref.x[:3]).max()),
                                    float(np.abs(x_warm[:3] - ref.x[:3]).max()))
    osqp_warm = time_osqp(qps, masks, max(1, args.repeat // 5), True, 1e-5)
    osqp_cold = time_osqp(qps, masks, max(1, args.repeat // 5), False, 1e-5)

    constrained = np.array(cold_it) > 0
    cc = subprocess.run(["cc", "--version"], capture_output=True, text=True, check=False)
    print(f"qp_dense timing: {len(qps)} VSA QPs (n={n}, m={m}) of the first {args.steps} steps "
          f"of examples/vsa_reference_16s.csv; {int(constrained.sum())} have active rows")
    print(f"machine: {platform.processor() or platform.machine()}, {platform.system()} "
          f"{platform.release()}; Python {sys.version.split()[0]}, osqp {osqp.__version__}")
    print(f"C: {cc.stdout.splitlines()[0] if cc.stdout else 'cc'} {' '.join(flags)}"
          f"; min of {args.repeat} calls per QP (clock_gettime); OSQP: min of "
          f"{max(1, args.repeat // 5)} passes, update + solve (perf_counter), eps 1e-5")
    print(f"{'time per QP [us]':<40s} {'median':>9s} {'p90':>9s} {'max':>9s}")
    print(stats("C qp_dense cold", np.array(cold_t)))
    print(stats("C qp_dense warm", np.array(warm_t)))
    print(stats("C qp_dense cold, QPs with active rows", np.array(cold_t)[constrained]))
    print(stats("C qp_dense warm, QPs with active rows", np.array(warm_t)[constrained]))
    print(stats("OSQP Python warm-started", osqp_warm))
    print(stats("OSQP Python not warm-started", osqp_cold))
    print(stats("OSQP Python warm, QPs with active rows", osqp_warm[constrained]))
    ci, wi = np.array(cold_it), np.array(warm_it)
    print(f"iterations (additions + drops): cold median {np.median(ci):.0f} max {ci.max()}; "
          f"warm median {np.median(wi):.0f} max {wi.max()}; with active rows: cold median "
          f"{np.median(ci[constrained]):.0f}, warm median {np.median(wi[constrained]):.0f}")
    print(f"C vs numpy reference, first input: max |du_0 difference| = {worst_first_input:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
