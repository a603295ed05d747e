"""The sparse formulation and its interior-point backend ``ipm`` (issue 13).

Independent references:
* the stage-wise QP is the condensed QP: for random increments, the states rolled out through
  its dynamics give objective values that differ from ``1/2 du'P du + q'du`` by one constant,
  and row margins equal the condensed rows' (the quadratic identity, to rounding);
* the interior-point twin against an exact solver of the condensed QP (the dual active-set
  method of :mod:`slmpcgen.backends.qp_dense`, exact up to its conditioning) where that QP is
  well conditioned: the same objective to 1e-9 relative;
* the generated C against the numpy twin, operation for operation: the same increments to
  rounding and the same iteration counts;
* on the double inverted pendulum at N = 100, where the condensed Hessian's condition is ~1e35,
  the generated C balances the pendulum through the reference's position steps.
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.optimize

from slmpcgen.backends import ipm
from slmpcgen.backends.ipm import TAU, IpmSettings, qp_scale, solve_stage_qp
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.backends.riccati_ipm import C_STATUS, ipm_settings
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.emit import generate
from slmpcgen.errors import ModelFileError
from slmpcgen.formulations.condensed import ReferenceController, steady_preview
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.sparse import (
    IpmStageSolver,
    SparseReferenceController,
    stage_objective,
    stage_qp,
)
from slmpcgen.formulations.stages import CondensedQP, StageQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import (
    Reference,
    SimulationResult,
    initial_conditions,
    load_reference,
    simulate,
)
from slmpcgen.tools.validate import format_report, validate_model
from tests.conftest import EXAMPLES, example

WELL_CONDITIONED = ("vsa_reaction_wheel", "cartpole")


def _with_cost_terms(spec: ModelSpec) -> ModelSpec:
    """The spec with terminal and input weights (every cost term of the formulation)."""
    return replace(spec, mpc=replace(
        spec.mpc, terminal_weights=tuple(3.0 * w for w in spec.mpc.output_weights),
        input_weights=tuple(0.1 for _ in range(spec.nu))))


def _points(spec: ModelSpec, model: NumericModel, count: int, seed: int
            ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Seeded states, previous inputs and previews around the initial condition."""
    x0, u0 = initial_conditions(spec)
    layout = make_layout(spec)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        x = x0 + 0.05 * rng.standard_normal(spec.nx)
        u = u0 + 0.05 * rng.standard_normal(spec.nu)
        lo = np.where(np.isfinite(layout.u_lower), layout.u_lower, -np.inf)
        hi = np.where(np.isfinite(layout.u_upper), layout.u_upper, np.inf)
        u = np.clip(u, lo, hi)
        preview = steady_preview(layout, model, x0, u0) + 0.3 * rng.standard_normal(
            (layout.horizon, layout.nr))
        out.append((x, u, preview))
    return out


def _rollout(qp: StageQP, v: np.ndarray) -> np.ndarray:
    n = qp.B.shape[0]
    z = np.zeros((n + 1, qp.z0.size))
    z[0] = qp.z0
    for i in range(n):
        z[i + 1] = qp.A[i] @ z[i] + qp.B[i] @ v[i] + qp.b[i]
    return z


def _stage_objective(qp: StageQP, v: np.ndarray) -> float:
    return stage_objective(qp, v, _rollout(qp, v))


@pytest.mark.parametrize("name", WELL_CONDITIONED)
def test_stage_qp_is_the_condensed_qp(name: str) -> None:
    spec, model = example(name)
    spec = _with_cost_terms(spec)
    layout = make_layout(spec)
    condensed = ReferenceController(spec, model=model)
    rng = np.random.default_rng(3)
    for x, u, preview in _points(spec, model, 3, seed=11):
        condensed.reset(u)
        lin, disc, _pred, qp = condensed.build_qp(x, preview)
        sparse = stage_qp(layout, lin, disc, x, u, preview)
        offsets = []
        for _ in range(4):
            du = rng.standard_normal(layout.n_du)
            v = du.reshape(layout.horizon, layout.nu)
            dense = 0.5 * du @ qp.P @ du + qp.q @ du
            offsets.append(_stage_objective(sparse, v) - dense)
            # the rows: g rows (then input rows) of step i are stage i's rows, same margins
            z = _rollout(sparse, v)
            stage_values = np.einsum("imz,iz->im", sparse.D[1:], z[1:])
            ng, nb = layout.ng, len(layout.bounded_inputs)
            g_rows = (qp.A[: layout.n_g_rows] @ du).reshape(layout.horizon, ng)
            u_rows = (qp.A[layout.n_g_rows:] @ du).reshape(layout.horizon, nb)
            np.testing.assert_allclose(
                stage_values[:, :ng] - sparse.lo[1:, :ng],
                g_rows - qp.l[: layout.n_g_rows].reshape(layout.horizon, ng),
                rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(
                stage_values[:, ng:] - sparse.lo[1:, ng:],
                u_rows - qp.l[layout.n_g_rows:].reshape(layout.horizon, nb),
                rtol=1e-9, atol=1e-9)
        scale = max(1.0, abs(offsets[0]))
        assert np.ptp(offsets) <= 1e-8 * scale, offsets


@pytest.mark.parametrize("name", WELL_CONDITIONED)
def test_ipm_twin_reaches_the_exact_optimum(name: str) -> None:
    """Against the exact dual active-set solution of the condensed QP (condition ~1e5-1e6 on
    these examples). The objective gap is at most what the stopping test allows: the duality
    gap rows * mu <= tol * scale (tol 1e-10, scale as the method computes it), and below 1e-8
    relative; the rows hold to 1e-8. Increments are compared loosely (1e-2 of their size):
    in a valley of curvature ~R (1e-3 on the cart-pole) a gap of 1e-6 moves them by up to
    sqrt(2e-6 / 1e-3) ~ 0.05."""
    spec, model = example(name)
    spec = _with_cost_terms(spec)
    layout = make_layout(spec)
    condensed = ReferenceController(spec, model=model)
    for x, u, preview in _points(spec, model, 4, seed=5):
        condensed.reset(u)
        lin, disc, _pred, qp = condensed.build_qp(x, preview)
        exact = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        assert exact.status == QpStatus.OK
        sparse = stage_qp(layout, lin, disc, x, u, preview)
        settings = IpmSettings()
        ours = solve_stage_qp(sparse, settings)
        assert ours.status == "solved"
        du = ours.v.reshape(-1)

        def objective(d: np.ndarray, qp: CondensedQP = qp) -> float:
            return float(0.5 * d @ qp.P @ d + qp.q @ d)

        finite = np.isfinite(sparse.lo[1:]), np.isfinite(sparse.hi[1:])
        rows = int(finite[0].sum() + finite[1].sum())
        scale = qp_scale(sparse)
        best = objective(exact.x)
        gap = objective(du) - best
        assert -1e-9 * abs(best) <= gap <= settings.tol * scale + 1e-12 * abs(best), (gap, rows)
        assert gap <= 1e-8 * max(1.0, abs(best)), gap
        values = qp.A @ du
        assert np.all(values >= qp.l - 1e-8) and np.all(values <= qp.u + 1e-8)
        np.testing.assert_allclose(du, exact.x, atol=1e-2 * max(1.0, np.abs(exact.x).max()))


@pytest.mark.parametrize("name", ["double_pendulum", *WELL_CONDITIONED])
def test_adaptive_fraction_takes_fewer_iterations_to_the_same_solution(name: str) -> None:
    """With the fraction to the boundary fixed at TAU no iteration can shrink a blocking slack
    by more than 200, and the tail converges linearly. The adaptive fraction
    (``fraction_to_boundary``) must solve the same QPs in no more iterations (fewer in all on
    the double pendulum, where the tail was the cost) and
    reach the same solution: both objectives within the stopping bound tol * scale of the
    optimum, so within twice it of each other."""
    spec, model = example(name)
    settings = IpmSettings()
    counts = []
    for x, u, preview in _points(spec, model, 4, seed=11):
        reference = SparseReferenceController(spec, model=model)
        reference.reset(u)
        qp = reference.build_qp(x, preview)[2]
        ours = solve_stage_qp(qp, settings)
        with pytest.MonkeyPatch.context() as patch:  # the fixed fraction, for comparison
            patch.setattr(ipm, "fraction_to_boundary", lambda *args: TAU)
            fixed = solve_stage_qp(qp, settings)
        assert ours.status == fixed.status == "solved"
        counts.append((ours.iterations, fixed.iterations))
        best = stage_objective(qp, fixed.v, fixed.z)  # the method's own stages: an open-loop
        # rollout of v would amplify rounding by |lambda_max(A_d)|^N on the pendulum
        assert abs(stage_objective(qp, ours.v, ours.z) - best) <= (
            2 * settings.tol * qp_scale(qp) + 1e-12 * abs(best))
    assert all(a <= b for a, b in counts), counts
    if name == "double_pendulum":
        assert sum(a for a, _ in counts) < sum(b for _, b in counts), counts


def test_fast_fraction_is_never_one() -> None:
    """A slack at the boundary is an infinite barrier Hessian: the fraction stays below 1 by
    at least the tolerance, whatever mu."""
    assert ipm.fraction_to_boundary(1.0, 0.0, 1.0, 1e-10) == 1.0 - 1e-10
    assert ipm.fraction_to_boundary(1.0, 1e-300, 1.0, 1e-5) == 1.0 - 1e-5
    assert ipm.fraction_to_boundary(0.5, 0.0, 1.0, 1e-10) == TAU  # not in the local phase
    assert ipm.fraction_to_boundary(1.0, 1.0, 1.0, 1e-10) == TAU  # 1 - mu / scale below TAU


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory: pytest.TempPathFactory) -> GeneratedController:
    spec, _ = example("double_pendulum")
    folder = tmp_path_factory.mktemp("pendulum") / spec.name
    generate(spec, folder, backend="ipm")
    return GeneratedController(folder, folder.parent / "build")


@pytest.mark.parametrize("name", ["double_pendulum", "vsa_reaction_wheel"])
def test_generated_c_follows_the_twin(name: str, tmp_path: Path,
                                      pendulum: GeneratedController) -> None:
    """The double C against the numpy twin at seeded points: the same status and iterations,
    the increments to 1e-9 of their size (the twin does the same operations; rounding differs
    in the order of sums only)."""
    spec, model = example(name)
    if name == "double_pendulum":
        c = pendulum
    else:
        folder = tmp_path / spec.name
        generate(spec, folder, backend="ipm")
        c = GeneratedController(folder, tmp_path / "build")
    twin = SparseReferenceController(spec, model=model)
    solved = 0
    for x, u, preview in _points(spec, model, 4, seed=2):
        c.reset(u)
        twin.reset(u)
        out = c.step(x, preview)
        ref = twin.step(x, preview)
        assert out.status == C_STATUS[ref.status]
        assert int(c.ws.iterations) == ref.iterations
        if ref.status == "solved":
            solved += 1
            du = c._ws("du", c.n_var)
            np.testing.assert_allclose(du, ref.du, atol=1e-9 * max(1.0, np.abs(ref.du).max()))
        np.testing.assert_allclose(out.u, ref.u, atol=1e-9 * max(1.0, np.abs(ref.u).max()))
    assert solved >= 3


def _recorded_loop(spec: ModelSpec, model: NumericModel, controller: Any, run: Reference
                   ) -> tuple[SimulationResult, list[Any]]:
    """The closed loop of ``controller`` (the C or a reference) along ``run`` from the spec's
    initial conditions, with every step's output in order; no step may fail."""
    outputs: list[Any] = []
    step = controller.step

    def recording(x, preview):  # type: ignore[no-untyped-def]
        out = step(x, preview)
        outputs.append(out)
        return out

    controller.step = recording
    try:
        result = simulate(spec, model, controller, run, *initial_conditions(spec))
    finally:
        del controller.step
    assert result.metrics.failures == 0
    return result, outputs


@functools.cache
def _closed_loop_qps(name: str, steps: int) -> tuple[StageQP, ...]:
    """The QPs the sparse reference controller (warm-started, mode slmpc) solves on the first
    ``steps`` steps of the example's reference closed loop (computed once per module)."""
    spec, model = example(name)
    run = load_reference(EXAMPLES / f"{name}_reference.csv", spec,
                         (steps - 1) * spec.mpc.sample_time)
    _, outputs = _recorded_loop(spec, model, SparseReferenceController(spec, model=model), run)
    return tuple(out.qp for out in outputs)


@pytest.mark.parametrize("name", ["double_pendulum", "cartpole"])
def test_warm_start_solves_as_cold_in_fewer_iterations(name: str) -> None:
    """Mode slmpc's warm start (the last solution shifted by one stage and rolled out through
    the start factorization's gains, ``ipm.warm_point``) against the cold start on the QPs of
    the reference closed loop: both solve every QP, their objectives within twice the stopping
    bound tol * scale of each other (each is within it of the optimum), and the warm start
    takes at most 0.8 of the cold iterations in all (measured over whole loops: cart-pole 3.6
    against 6.7 per QP, double pendulum 3.0 against 5.1)."""
    settings = IpmSettings()
    last = None
    cold_total = warm_total = 0
    for qp in _closed_loop_qps(name, 45):
        cold = solve_stage_qp(qp, settings)
        warm = solve_stage_qp(qp, settings, warm_from=last)
        assert cold.status == warm.status == "solved"
        best = stage_objective(qp, cold.v, cold.z)
        assert abs(stage_objective(qp, warm.v, warm.z) - best) <= (
            2 * settings.tol * qp_scale(qp) + 1e-12 * abs(best))
        cold_total += cold.iterations
        warm_total += warm.iterations
        last = warm
    assert warm_total <= 0.8 * cold_total, (warm_total, cold_total)


def test_rollout_keeps_the_warm_start_near_the_shifted_plan() -> None:
    """On the unstable pendulum (poles at +10.6 and +4.5 rad/s, 100 stages of 0.04 s), during
    the reference's position step, the shifted increments run open loop through the new QP's
    dynamics leave the last solution's shifted stages by more than 1e6 (measured 3e12-4e14 at
    steps 30-44: the new linearization differs a little, and |lambda_max(A_d)|^100 amplifies it);
    the rollout through the start factorization's gains stays within 0.05 of them (measured
    4e-3 to 1.3e-2; positions in m and angles in rad)."""
    settings = IpmSettings()
    qps = _closed_loop_qps("double_pendulum", 45)
    last = solve_stage_qp(qps[39], settings)
    qp = qps[40]
    method = ipm._Method(qp, settings.tol)
    f0 = ipm.factorize(replace(qp, R=ipm.start_weights(qp.R)), qp.Q)
    assert f0 is not None
    start = ipm.warm_point(qp, method, f0, last, settings.t_start)
    shifted = np.vstack([last.z[1:], last.z[-1:]])
    open_loop = _rollout(qp, np.vstack([last.v[1:], np.zeros((1, last.v.shape[1]))]))
    assert float(np.max(np.abs(start.z - shifted))) <= 0.05
    assert float(np.max(np.abs(open_loop - shifted))) > 1e6


def test_init_makes_the_next_c_step_cold(pendulum: GeneratedController) -> None:
    """The C of mode slmpc keeps its last solution for the next step's warm start, as the twin
    does: along a closed loop the same iterations and inputs; ``<name>_init`` forgets it, so
    the step after it takes the cold start's iterations."""
    spec, model = example("double_pendulum")
    run = load_reference(EXAMPLES / "double_pendulum_reference.csv", spec,
                         9 * spec.mpc.sample_time)
    twin = SparseReferenceController(spec, model=model)
    _, c_steps = _recorded_loop(spec, model, pendulum, run)
    result, twin_steps = _recorded_loop(spec, model, twin, run)
    assert [out.iterations for out in c_steps] == [out.iterations for out in twin_steps]
    x, u = result.x[-1], result.u[-2]
    preview = run.preview(len(result.t) - 1, spec.mpc.horizon)
    pendulum.reset(u)
    twin.reset(u)
    out, ref = pendulum.step(x, preview), twin.step(x, preview)
    cold = solve_stage_qp(ref.qp, IpmSettings())
    assert out.iterations == ref.iterations == cold.iterations
    np.testing.assert_allclose(out.u, ref.u, atol=1e-9 * max(1.0, np.abs(ref.u).max()))


def _max_violation(qp: StageQP) -> float:
    """The least largest row violation over the QP's feasible dynamics (HiGHS: an LP in the
    stages and one bound s on every row's violation): 0 when the QP is feasible."""
    n, nz, nv = qp.B.shape
    nvar = n * nv + n * nz + 1

    def zi(i: int) -> int:
        return n * nv + (i - 1) * nz

    a_eq = np.zeros((n * nz, nvar))
    b_eq = np.zeros(n * nz)
    for i in range(n):
        r = slice(i * nz, (i + 1) * nz)
        a_eq[r, zi(i + 1):zi(i + 1) + nz] = np.eye(nz)
        a_eq[r, i * nv:(i + 1) * nv] = -qp.B[i]
        if i == 0:
            b_eq[r] = qp.A[0] @ qp.z0 + qp.b[0]
        else:
            a_eq[r, zi(i):zi(i) + nz] = -qp.A[i]
            b_eq[r] = qp.b[i]
    rows, rhs = [], []
    for i in range(1, n + 1):
        for j in range(qp.D.shape[1]):
            row = np.zeros(nvar)
            row[zi(i):zi(i) + nz] = qp.D[i, j]
            row[-1] = -1.0
            if np.isfinite(qp.hi[i, j]):
                rows.append(row)
                rhs.append(qp.hi[i, j])
            if np.isfinite(qp.lo[i, j]):
                low = -row
                low[-1] = -1.0
                rows.append(low)
                rhs.append(-qp.lo[i, j])
    cost = np.zeros(nvar)
    cost[-1] = 1.0
    result = scipy.optimize.linprog(cost, A_ub=np.array(rows), b_ub=np.array(rhs), A_eq=a_eq,
                                    b_eq=b_eq, bounds=[(None, None)] * (nvar - 1) + [(0, None)],
                                    method="highs")
    assert result.status == 0
    return float(result.fun)


def test_ipm_solves_exactly_the_feasible_qps() -> None:
    """On the pendulum's seeded points (some infeasible: a link tilted 4 degrees against the
    other with F within +-4 N), the twin solves a QP if and only if an LP finds it feasible;
    on an infeasible one mu diverges and it says not_solved (the C holds its input)."""
    spec, model = example("double_pendulum")
    twin = SparseReferenceController(spec, model=model)
    verdicts = []
    for x, u, preview in _points(spec, model, 6, seed=2):
        twin.reset(u)
        _, _, qp = twin.build_qp(x, preview)
        violation = _max_violation(qp)
        status = solve_stage_qp(qp, ipm_settings("double")).status
        verdicts.append((violation, status))
        assert (status == "solved") == (violation <= 1e-9), verdicts
    assert {s for _, s in verdicts} == {"solved", "not_solved"}, verdicts


def test_pendulum_balances_through_the_position_steps(pendulum: GeneratedController) -> None:
    """The generated C at N = 100 (condensed: condition ~1e35, every step fails) on the whole
    reference: every step solved, the links within 20 degrees of upright, the cart's position
    tracked."""
    spec, model = example("double_pendulum")
    reference = load_reference(EXAMPLES / "double_pendulum_reference.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    result = simulate(spec, model, pendulum, reference, x0, u0)
    assert result.metrics.failures == 0, result.statuses[:5]
    angles = result.x[:, 1:3]
    assert np.max(np.abs(angles)) < np.radians(20.0)
    assert result.metrics.rmse[0] < 0.5


def _with_equalities(qp: CondensedQP, stages: StageQP, solution: tuple[np.ndarray, np.ndarray],
                     layout: QpLayout, rng: np.random.Generator) -> tuple[CondensedQP, StageQP]:
    """The same QP in both forms with one row ``j`` made an equality at a third of the stages,
    at its value at ``solution`` (increments and stages) shifted by up to 1% of the row's
    range: the condensed row of step ``s`` is stage ``s + 1``'s row (see
    test_stage_qp_is_the_condensed_qp), so both hold the same equalities."""
    n, m = layout.horizon, stages.D.shape[1]
    ng = layout.ng
    j = int(rng.integers(m))
    lo, hi, low, high = stages.lo.copy(), stages.hi.copy(), qp.l.copy(), qp.u.copy()
    du, z = solution
    values = qp.A @ du
    for s in rng.choice(n, size=max(1, n // 3), replace=False):
        span = hi[s + 1, j] - lo[s + 1, j]
        shift = 0.01 * (span if np.isfinite(span) else 1.0) * rng.uniform(-1.0, 1.0)
        r = s * ng + j if j < ng else layout.n_g_rows + s * (m - ng) + (j - ng)
        lo[s + 1, j] = hi[s + 1, j] = stages.D[s + 1, j] @ z[s + 1] + shift
        low[r] = high[r] = values[r] + shift
    return replace(qp, l=low, u=high), replace(stages, lo=lo, hi=hi)


@pytest.mark.parametrize("name", WELL_CONDITIONED)
def test_ipm_solves_equality_rows_exactly(name: str) -> None:
    """Equality rows (lower == upper) have no interior: the method gives them no slacks but a
    free multiplier, its Newton systems regularized by ``tol * scale`` (ipm.py). Against the
    exact dual active-set solution of the same QP with the same equalities: the twin solves it
    if and only if the exact method finds it feasible (some are not: a shifted equality can
    contradict the rate bounds), with the objective within the stopping
    bound (as test_ipm_twin_reaches_the_exact_optimum) and the equalities to the tolerance."""
    spec, model = example(name)
    spec = _with_cost_terms(spec)
    layout = make_layout(spec)
    condensed = ReferenceController(spec, model=model)
    rng = np.random.default_rng(1)
    settings = IpmSettings()
    outcomes = []
    for x, u, preview in _points(spec, model, 8, seed=5):
        condensed.reset(u)
        lin, disc, _pred, qp = condensed.build_qp(x, preview)
        plain = stage_qp(layout, lin, disc, x, u, preview)
        free = solve_stage_qp(plain, settings)
        assert free.status == "solved"
        qp, stages = _with_equalities(qp, plain, (free.v.reshape(-1), free.z), layout, rng)
        assert np.any(qp.l == qp.u) and np.any(stages.lo[1:] == stages.hi[1:])
        exact = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        ours = solve_stage_qp(stages, settings)
        outcomes.append((exact.status.name, ours.status, ours.iterations))
        assert (exact.status == QpStatus.OK) == (ours.status == "solved"), outcomes
        if exact.status != QpStatus.OK:
            continue
        du = ours.v.reshape(-1)
        scale = qp_scale(stages)

        def objective(d: np.ndarray, qp: CondensedQP = qp) -> float:
            return float(0.5 * d @ qp.P @ d + qp.q @ d)

        best = objective(exact.x)
        gap = objective(du) - best
        assert -1e-9 * abs(best) <= gap <= settings.tol * scale + 1e-12 * abs(best), gap
        equal = qp.l == qp.u
        assert np.max(np.abs((qp.A @ du - qp.l)[equal])) <= settings.tol * scale
    assert sum(o[1] == "solved" for o in outcomes) >= 4, outcomes


def test_generated_c_solves_an_equality_constraint(tmp_path: Path) -> None:
    """The cart-pole with its speed held at 0 (``dp: [0, 0]``, every stage), sparse: the C
    follows the twin (status, iterations, increments to 1e-9 of their size) and the twin's
    increments are the exact condensed minimizer with the same equality (objective within the
    stopping bound)."""
    source = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    model_file = tmp_path / "cartpole.yaml"
    model_file.write_text(source.replace("  dp: [-1.0, 1.0]", "  dp: [0.0, 0.0]", 1).replace(
        "  input_rate_weights: [1.0e-3]\n",
        "  input_rate_weights: [1.0e-3]\n  formulation: sparse\n"), encoding="utf-8")
    spec = load_spec(model_file)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "ipm")
    model = NumericModel(build_symbolic(spec))
    generate(spec, tmp_path / spec.name)
    c = GeneratedController(tmp_path / spec.name, tmp_path / "build")
    twin = SparseReferenceController(spec, model=model)
    condensed = ReferenceController(replace(spec, mpc=replace(spec.mpc, formulation="condensed")),
                                    model=model)
    for x, u, preview in _points(spec, model, 4, seed=2):
        c.reset(u)
        twin.reset(u)
        condensed.reset(u)
        out = c.step(x, preview)
        ref = twin.step(x, preview)
        assert (out.status, ref.status) == ("solved", "solved")
        assert int(c.ws.iterations) == ref.iterations
        du = c._ws("du", c.n_var)
        np.testing.assert_allclose(du, ref.du, atol=1e-9 * max(1.0, np.abs(ref.du).max()))
        *_, qp = condensed.build_qp(x, preview)
        assert np.count_nonzero(qp.l == qp.u) == spec.mpc.horizon
        exact = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        assert exact.status == QpStatus.OK
        stages = twin.build_qp(x, preview)[2]
        gap = (0.5 * ref.du @ qp.P @ ref.du + qp.q @ ref.du
               - 0.5 * exact.x @ qp.P @ exact.x - qp.q @ exact.x)
        assert abs(gap) <= ipm_settings("double").tol * qp_scale(stages) + 1e-12 * abs(
            exact.x @ qp.q), gap


def test_soft_constraints_are_accepted(tmp_path: Path) -> None:
    """A soft constraint is built sparse (tests/test_sparse_soft.py)."""
    source = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    model = tmp_path / "cartpole.yaml"
    text = source.replace("  p: [-1.0, 1.0]",
                          "  p: {bounds: [-1.0, 1.0], soft: {linear: 10.0, quadratic: 1.0}}", 1)
    model.write_text(text.replace("  input_rate_weights: [1.0e-3]\n",
                                  "  input_rate_weights: [1.0e-3]\n  formulation: sparse\n"),
                     encoding="utf-8")
    spec = load_spec(model)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "ipm")
    assert make_layout(spec).n_soft == 1


@pytest.mark.parametrize(("text", "key"), [
    ("  formulation: sparse\nsolver:\n  backend: active_set\n", "solver.backend"),
    ("  formulation: dense\n", "mpc.formulation"),
    ("  formulation: sparse\nsolver:\n  warm_start: 1\n", "solver.warm_start"),
    ("  formulation: sparse\nsolver:\n  warm_start: \"no\"\n", "solver.warm_start"),
    ("solver:\n  backend: active_set\n  warm_start: true\n", "solver.warm_start"),
    ("  formulation: condensed\nsolver:\n  warm_start: false\n", "solver.warm_start"),
])
def test_inconsistent_formulation_is_refused(tmp_path: Path, text: str, key: str) -> None:
    source = (EXAMPLES / "cartpole.yaml").read_text()
    model = tmp_path / "cartpole.yaml"
    model.write_text(source.replace("  input_rate_weights: [1.0e-3]\n",
                                    "  input_rate_weights: [1.0e-3]\n" + text))
    with pytest.raises(ModelFileError) as caught:
        load_spec(model)
    assert caught.value.key == key, str(caught.value)


def test_warm_start_false_starts_every_c_solve_cold(tmp_path: Path) -> None:
    """``solver: {warm_start: false}``: the generated C has no warm start and every step of a
    closed loop takes the cold start's iterations (the twin, set up from the same spec, starts
    cold too), where the default build takes fewer."""
    source = (EXAMPLES / "cartpole.yaml").read_text()
    counts = {}
    for warm in (True, False):
        model = tmp_path / f"warm_{warm}" / "cartpole.yaml"
        model.parent.mkdir()
        model.write_text(source + f"\nsolver:\n  backend: ipm\n  warm_start: {str(warm).lower()}\n")
        spec = load_spec(model)
        assert spec.solver.warm_start is warm
        folder = generate(spec, tmp_path / f"warm_{warm}" / spec.name).folder
        assert ("ipm_warm_start" in (folder / "cartpole_solver.c").read_text()) is warm
        numeric = NumericModel(build_symbolic(spec))
        run = load_reference(EXAMPLES / "cartpole_reference.csv", spec,
                             29 * spec.mpc.sample_time)
        twin = SparseReferenceController(spec, model=numeric)
        assert isinstance(twin.solver, IpmStageSolver) and twin.solver.warm is warm
        c_steps = _recorded_loop(spec, numeric, GeneratedController(
            folder, tmp_path / f"warm_{warm}" / "build"), run)[1]
        twin_steps = _recorded_loop(spec, numeric, twin, run)[1]
        counts[warm] = [out.iterations for out in c_steps]
        assert counts[warm] == [out.iterations for out in twin_steps]
    assert sum(counts[True]) < sum(counts[False])


def test_backend_ipm_implies_the_sparse_formulation(tmp_path: Path) -> None:
    source = (EXAMPLES / "cartpole.yaml").read_text()
    model = tmp_path / "cartpole.yaml"
    model.write_text(source + "\nsolver:\n  backend: ipm\n")
    assert load_spec(model).mpc.formulation == "sparse"
    model.write_text(source.replace("  input_rate_weights: [1.0e-3]\n",
                                    "  input_rate_weights: [1.0e-3]\n  formulation: sparse\n"))
    spec = load_spec(model)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "ipm")


@pytest.mark.parametrize("name", ["double_pendulum", "vsa_reaction_wheel", "cartpole"])
def test_validate_checks_every_stage_of_the_sparse_build(name: str, tmp_path: Path) -> None:
    """``slmpcgen validate`` on sparse builds: the qp stage compares the C's stage data with the
    numpy stage-wise QP, the solver stage the C step with the twin on the C's own QP at
    HiGHS-feasible points (same status, same iterations, u_k to 1e-6)."""
    model = EXAMPLES / f"{name}.yaml"
    if name != "double_pendulum":  # auto keeps these condensed: force the sparse one
        model = tmp_path / model.name
        source = (EXAMPLES / f"{name}.yaml").read_text(encoding="utf-8")
        model.write_text(source.replace("\n  horizon:", "\n  formulation: sparse\n  horizon:", 1),
                         encoding="utf-8")
    report = validate_model(model, count=6)
    by_stage = {(c.stage, c.point_class): c for c in report.checks}
    assert {c.stage for c in report.checks} == {"dynamics", "linearization", "discretization",
                                                 "qp", "solver"}
    assert report.passed, format_report(report)
    assert all(c.points >= 6 for c in report.checks), format_report(report)
    assert by_stage[("solver", "near")].statuses.count("solved") >= 5


@pytest.mark.parametrize("name", ["double_pendulum", "vsa_reaction_wheel", "cartpole"])
def test_validate_judges_the_float32_sparse_solution(name: str) -> None:
    """The float32 sparse build's solver stage: where the double twin solves the C's float QP,
    the C must return a usable status, and its whole solution (increments and stages) must
    solve that QP in double to within 10 times the float method's stopping bound (objective
    excess relative to max(scale, |optimum|), dynamics residual, row violation; measured at
    most 3.9, cart-pole box). Every other stage as in double. The pendulum's far (box) points
    are the hard case: their costates reach 1e3 times the QP's scale, and before the residuals'
    rounding floor (ipm.COSTATE_ROUNDING) 4 of its 20 ended in err_solver (1 of the 6 here)."""
    report = validate_model(EXAMPLES / f"{name}.yaml", count=6, real="float",
                            formulation="sparse")
    by_stage = {(c.stage, c.point_class): c for c in report.checks}
    solver = [by_stage[("solver", k)] for k in ("near", "box")]
    assert all(not c.skipped and c.points >= 6 for c in solver), format_report(report)
    assert report.passed, format_report(report)
    assert all(0.0 <= c.max_rel <= c.tolerance for c in solver), format_report(report)
    assert all(c.statuses.count("solved") == c.points for c in solver), format_report(report)


@pytest.mark.parametrize("real", ["double", "float"])
def test_validate_passes_the_equality_constrained_build(real: Real, tmp_path: Path) -> None:
    """The cart-pole with its speed held at 0, sparse, in both precisions: every stage of
    validate passes at 20 points per class. In float32 the solver stage is the test of the
    equality rows' regularization (ipm.EQ_DELTA): with delta = tol * scale the worst box
    point's objective excess was 17.7 against the 10 allowed, with 0.01 of it 0.61."""
    source = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    model_file = tmp_path / "cartpole.yaml"
    model_file.write_text(source.replace("  dp: [-1.0, 1.0]", "  dp: [0.0, 0.0]", 1),
                          encoding="utf-8")
    report = validate_model(model_file, count=20, real=real,
                            formulation="sparse")
    assert report.passed, format_report(report)
    solver = [c for c in report.checks if c.stage == "solver"]
    assert all(c.points == 20 and c.statuses.count("solved") == 20 for c in solver), \
        format_report(report)


def test_float32_pendulum_tracks_as_the_double_build(tmp_path: Path) -> None:
    """The float32 sparse build on the whole pendulum reference: every step solved and the
    same tracking as the double build to 1e-3 (measured: x RMSE 4.09469 mm against 4.09468;
    the float IPM stops at 1e-5 of the QP's scale): the closed-loop evidence, beside
    validate's (test_validate_judges_the_float32_sparse_solution)."""
    spec, model = example("double_pendulum")
    reference = load_reference(EXAMPLES / "double_pendulum_reference.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    rmse = {}
    for real in ("double", "float"):
        folder = tmp_path / real / spec.name
        generate(spec, folder, real=real)  # type: ignore[arg-type]
        result = simulate(spec, model, GeneratedController(folder, tmp_path / real / "build"),
                          reference, x0, u0)
        assert result.metrics.failures == 0, (real, result.statuses[:5])
        rmse[real] = np.asarray(result.metrics.rmse)
    np.testing.assert_allclose(rmse["float"], rmse["double"], rtol=1e-3)
