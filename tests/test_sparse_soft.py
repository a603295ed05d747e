"""Soft constraints in the sparse formulation (:func:`slmpcgen.formulations.sparse.soften_stages`):
the slacks as constant states of every stage, set by stage 0's input ``e``.

Independent references:

* the condensed soft QP (:func:`slmpcgen.formulations.condensed.soften`, one slack per soft
  constraint over the horizon) solved exactly by the dual active-set method: the stage-wise QP
  has the same minimizer, increments and slacks;
* the numpy twin for the generated C (the same operations): the same statuses and iterations,
  increments and slacks to 1e-9 of their size;
* ``slmpcgen validate``'s stage checks on the soft sparse build, in double and float32;
* closed loop: the VSA impulse of ``test_soft_constraints.py`` with the sparse C against the
  condensed C.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLES, example

from slmpcgen.backends.ipm import IpmSettings, solve_stage_qp, start_weights
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.backends.riccati_ipm import C_STATUS
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.sparse import (
    SparseReferenceController,
    increments,
    stage_objective,
    stage_qp,
)
from slmpcgen.formulations.stages import CondensedQP, StageQP
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate
from slmpcgen.tools.validate import format_report, validate_model

VSA = EXAMPLES / "vsa_reaction_wheel.yaml"


def soft_vsa(folder: Path, linear: float = 1000.0, quadratic: float = 10.0,
             extra: str = "") -> Path:
    """The VSA example, sparse, with its actuator-speed constraints soft (``extra``: more
    lines of its ``mpc`` section)."""
    text = VSA.read_text(encoding="utf-8")
    for name in ("dth1", "dth2"):
        old = f"  {name}: [-5, 5]"
        assert old in text
        text = text.replace(old, f"  {name}: {{bounds: [-5, 5], soft: {{linear: {linear}, "
                                 f"quadratic: {quadratic}}}}}", 1)
    text = text.replace("mpc:\n", "mpc:\n  formulation: sparse\n" + extra, 1)
    path = folder / VSA.name
    path.write_text(text, encoding="utf-8")
    return path


def _points(spec: ModelSpec, count: int, seed: int, push: float
            ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Seeded states and previews near the initial state; from the second half on the actuator
    speeds start ``push`` rad/s beyond their +-5 rad/s (the hard QP is then infeasible, the
    slacks take the violation)."""
    x0, _ = initial_conditions(spec)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        x = x0 + rng.normal(size=spec.nx) * 0.05
        if k >= count // 2:
            x[5:7] += np.sign(rng.normal(size=2)) * push
        out.append((x, rng.normal(size=(spec.mpc.horizon, spec.ny)) * 0.1))
    return out


def _rollout(qp: StageQP, v: np.ndarray) -> np.ndarray:
    z = np.zeros((qp.B.shape[0] + 1, qp.z0.size))
    z[0] = qp.z0
    for i in range(qp.B.shape[0]):
        z[i + 1] = qp.A[i] @ z[i] + qp.B[i] @ v[i] + qp.b[i]
    return z


def test_soft_stage_qp_is_the_hard_one_plus_constant_slacks(tmp_path: Path) -> None:
    """Entry by entry: the hard stage QP's blocks copied, the slack a constant state set by e_0
    alone, 1/N of the penalty per stage, and the three kinds of rows."""
    spec = load_spec(soft_vsa(tmp_path))
    hard_spec, model = example("vsa_reaction_wheel")
    hard_spec = replace(hard_spec, mpc=replace(hard_spec.mpc, formulation="sparse"))
    layout, hard_layout = make_layout(spec), make_layout(hard_spec)
    x0, u0 = initial_conditions(spec)
    controller = ReferenceController(hard_spec, model=model)
    controller.reset(u0)
    lin, disc, *_ = controller.build_qp(x0, np.zeros((spec.mpc.horizon, spec.ny)))
    h = stage_qp(hard_layout, lin, disc, x0, u0, np.zeros((spec.mpc.horizon, spec.ny)))
    s = stage_qp(layout, lin, disc, x0, u0, np.zeros((spec.mpc.horizon, spec.ny)))
    n, nz0, nv0 = h.B.shape
    m0, ns = h.D.shape[1], layout.n_soft
    assert (layout.stage_size, layout.stage_inputs, layout.stage_rows) == (
        nz0 + ns, nv0 + ns, m0 + 2 * ns)
    np.testing.assert_array_equal(s.A[:, :nz0, :nz0], h.A)
    np.testing.assert_array_equal(s.A[:, nz0:, nz0:], np.tile(np.eye(ns), (n, 1, 1)))
    assert not s.A[:, :nz0, nz0:].any() and not s.A[:, nz0:, :nz0].any()
    np.testing.assert_array_equal(s.B[:, :nz0, :nv0], h.B)
    np.testing.assert_array_equal(s.B[0, nz0:, nv0:], np.eye(ns))
    assert not s.B[1:, :, nv0:].any() and not s.B[:, nz0:, :nv0].any()
    np.testing.assert_array_equal(s.R[:, :nv0, :nv0], h.R)
    assert not s.R[0, nv0:, nv0:].any()
    np.testing.assert_array_equal(s.R[1:, nv0:, nv0:], np.tile(np.eye(ns), (n - 1, 1, 1)))
    np.testing.assert_array_equal(s.Q[1:, :nz0, :nz0], h.Q[1:])
    np.testing.assert_allclose(s.Q[1:, nz0:, nz0:], np.tile(np.eye(ns) * 10.0 / n, (n, 1, 1)),
                               rtol=1e-15)
    np.testing.assert_allclose(s.q[1:, nz0:], 1000.0 / n, rtol=1e-15)
    np.testing.assert_array_equal(s.z0, np.concatenate([h.z0, np.zeros(ns)]))
    for k, c in enumerate(layout.soft):
        np.testing.assert_array_equal(s.D[1:, c, :nz0], h.D[1:, c])
        assert np.all(s.D[1:, c, nz0 + k] == 1.0) and np.all(s.hi[1:, c] == np.inf)
        np.testing.assert_array_equal(s.lo[1:, c], h.lo[1:, c])
        upper, slack = m0 + k, m0 + ns + k
        np.testing.assert_array_equal(s.D[1:, upper, :nz0], h.D[1:, c])
        assert np.all(s.D[1:, upper, nz0 + k] == -1.0)
        assert np.all(s.lo[1:, upper] == -np.inf)
        np.testing.assert_array_equal(s.hi[1:, upper], h.hi[1:, c])
        expected = np.zeros(nz0 + ns)
        expected[nz0 + k] = 1.0
        np.testing.assert_array_equal(s.D[1:, slack], np.tile(expected, (n, 1)))
        assert np.all(s.lo[1:, slack] == 0.0) and np.all(s.hi[1:, slack] == np.inf)
    # the start's factorization counts e_0's zero weight as 1, nothing else changes
    start = start_weights(s.R)
    np.testing.assert_array_equal(start[0, nv0:, nv0:], np.eye(ns))
    np.testing.assert_array_equal(start[:, :nv0, :nv0], s.R[:, :nv0, :nv0])


@pytest.mark.parametrize(("linear", "quadratic"), [(1000.0, 10.0), (100.0, 1e-6)])
def test_sparse_soft_qp_has_the_condensed_minimizer(tmp_path: Path, linear: float,
                                                    quadratic: float) -> None:
    """The twin on the stage-wise soft QP against the exact dual active-set solution of the
    condensed soft QP at the same linearization: the objective (the condensed one, slacks
    included) within 1e-8 relative of the optimum (the twin stops at 1e-10 of the QP's scale,
    a few hundred here), the slacks to 1e-6 of their size, and the slacks are active (the
    pushed points: the hard QP is infeasible there)."""
    spec = load_spec(soft_vsa(tmp_path, linear, quadratic))
    model = example("vsa_reaction_wheel")[1]
    layout = make_layout(spec)
    condensed = ReferenceController(spec, model=model)
    sparse = SparseReferenceController(spec, model=model)
    _, u0 = initial_conditions(spec)
    active = 0
    for x, preview in _points(spec, 12, seed=1, push=25.0):
        condensed.reset(u0)
        sparse.reset(u0)
        *_, cq = condensed.build_qp(x, preview)
        *_, sq = sparse.build_qp(x, preview)
        exact = solve_qp_dual(cq.P, cq.q, cq.A, cq.l, cq.u, max_iter=1000)
        assert exact.status == QpStatus.OK
        ours = solve_stage_qp(sq, IpmSettings())
        assert ours.status == "solved"
        assert not ours.v[1:, spec.nu:].any()  # e_i of stages i >= 1: exactly 0
        w = np.concatenate([increments(layout, ours.v).reshape(-1), ours.v[0, spec.nu:]])

        def objective(d: np.ndarray, cq: CondensedQP = cq) -> float:
            return float(0.5 * d @ cq.P @ d + cq.q @ d)

        best = objective(exact.x)
        gap = objective(w) - best
        assert -1e-9 * abs(best) <= gap <= 1e-8 * max(1.0, abs(best)), (gap, best)
        # the same objective, stage-wise (the condensed one up to a constant)
        offset = stage_objective(sq, ours.v, _rollout(sq, ours.v)) - objective(w)
        z_exact = np.zeros_like(ours.v)
        z_exact[:, :spec.nu] = exact.x[:layout.n_du].reshape(layout.horizon, spec.nu)
        z_exact[0, spec.nu:] = exact.x[layout.n_du:]
        again = stage_objective(sq, z_exact, _rollout(sq, z_exact)) - best
        assert abs(offset - again) <= 1e-8 * max(1.0, abs(best))
        slack = exact.x[layout.n_du:]
        np.testing.assert_allclose(ours.v[0, spec.nu:], slack,
                                   atol=1e-6 * max(1.0, np.abs(slack).max()))
        values = cq.A @ w
        assert np.all(values >= cq.l - 1e-8) and np.all(values <= cq.u + 1e-8)
        active += bool(slack.max() > 0.1)
    assert active >= 3


@pytest.mark.parametrize("extra", ["", "  scaling: {dzeta: 100, I1: 2}\n"],
                         ids=["plain", "scaling"])
def test_generated_c_follows_the_twin_with_soft_constraints(tmp_path: Path, extra: str) -> None:
    """The double C against the numpy twin, at points with and without active slacks: the
    same status and iterations, increments and slacks (reported after them in du, as the
    condensed build does) to 1e-9 of their size, and the C's stage QP the twin's."""
    spec = load_spec(soft_vsa(tmp_path, extra=extra))
    model = example("vsa_reaction_wheel")[1]
    layout = make_layout(spec)
    folder = generate(spec, tmp_path / spec.name, backend="ipm").folder
    c = GeneratedController(folder, tmp_path / "build")
    twin = SparseReferenceController(spec, model=model)
    _, u0 = initial_conditions(spec)
    active = 0
    for x, preview in _points(spec, 6, seed=3, push=25.0):
        c.reset(u0)
        twin.reset(u0)
        out = c.step(x, preview)
        ref = twin.step(x, preview)
        assert out.status == C_STATUS[ref.status] == "solved"
        assert int(c.ws.iterations) == ref.iterations
        du = c._ws("du", c.n_var)
        scale = max(1.0, np.abs(ref.du).max())
        np.testing.assert_allclose(du[:layout.n_du], ref.du, atol=1e-9 * scale)
        slack = ref.solution.v[0, spec.nu:]
        np.testing.assert_allclose(out.slack, slack, atol=1e-9 * max(1.0, slack.max()))
        v, z = c.stage_solution()
        assert v.shape == (layout.horizon, layout.stage_inputs)
        np.testing.assert_allclose(z[1:, -layout.n_soft:], np.tile(slack, (layout.horizon, 1)),
                                   atol=1e-9 * max(1.0, slack.max()))
        np.testing.assert_allclose(out.u, ref.u, atol=1e-9 * max(1.0, np.abs(ref.u).max()))
        active += bool(slack.max() > 0.1)
        c.reset(u0)  # the step's linearization is kept: condense again from its u_prev
        ours = c.stage_qp(x, preview, np.asarray(spec.mpc.input_rate_weights))
        for name in ("z0", "A", "B", "b", "Q", "q", "R", "D", "lo", "hi"):
            a, b = getattr(ours, name), getattr(ref.qp, name)
            finite = np.isfinite(b)
            assert np.array_equal(finite, np.isfinite(a)), name
            np.testing.assert_allclose(a[finite], b[finite], rtol=1e-12,
                                       atol=1e-12 * max(1.0, np.abs(b[finite]).max()),
                                       err_msg=name)
    assert active >= 2


def test_validate_checks_every_stage_of_the_soft_sparse_build(tmp_path: Path) -> None:
    report = validate_model(soft_vsa(tmp_path), count=6)
    assert {c.stage for c in report.checks} == {"dynamics", "linearization", "discretization",
                                                 "qp", "solver"}
    assert report.passed, format_report(report)
    assert all(c.points >= 6 for c in report.checks), format_report(report)


def test_validate_judges_the_float32_soft_sparse_build(tmp_path: Path) -> None:
    """float32: the C's stage QP (absent sides at the float INFTY, 1e17, read back as such) and
    its whole solution judged as for the hard builds (tests/test_sparse_formulation.py)."""
    report = validate_model(soft_vsa(tmp_path), count=6, real="float", formulation="sparse")
    assert report.passed, format_report(report)
    solver = [c for c in report.checks if c.stage == "solver"]
    assert all(c.points >= 6 and c.statuses.count("solved") == c.points for c in solver), \
        format_report(report)


def test_impulse_rides_through_on_the_sparse_build(tmp_path: Path) -> None:
    """The impulse of test_soft_constraints.py (the link's rate jumps by 20 rad/s at t = 3 s,
    which makes the hard QP infeasible for good) with the sparse C: every step solved (the
    steps after the impulse take up to 29 iterations warm-started, 45 cold, the twin on the
    QPs of that loop, within the bound of 50), the violation
    bounded and reported by the slack, and the closed loop the condensed soft build's (both
    solve the same QP)."""
    from test_soft_constraints import IMPULSE_STEP, _impulse, _Recorder

    hard_spec, model = example("vsa_reaction_wheel")
    spec = load_spec(soft_vsa(tmp_path))
    condensed = replace(spec, mpc=replace(spec.mpc, formulation="condensed"))
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", hard_spec, None)
    x0, u0 = initial_conditions(spec)
    runs = {}
    for label, s, backend in (("sparse", spec, "ipm"), ("condensed", condensed, "active_set")):
        folder = generate(s, tmp_path / label / s.name, backend=backend).folder
        recorder = _Recorder(GeneratedController(folder, tmp_path / label / "build"))
        result = simulate(s, model, recorder, reference, x0, u0, disturbance=_impulse)
        runs[label] = (result, np.array(recorder.slack))
    (sparse, slack), (dense, dense_slack) = runs["sparse"], runs["condensed"]
    assert sparse.metrics.failures == 0
    assert np.all(slack[:IMPULSE_STEP] <= 1e-9)
    assert slack[IMPULSE_STEP + 1:].max() > 0.05
    speeds = [c.name for c in spec.constraints].index("dth1")
    assert 0.0 < max(sparse.metrics.max_violation[speeds:speeds + 2]) <= 0.5
    # the same closed loop as the condensed build's: measured psi RMSE 0.344923 against
    # 0.344890 rad, soft violations 0.22310 / 0.11943 against 0.22302 / 0.11942 rad/s, slacks
    # within 1.2e-3 (the inputs within 1.7% of their range: the IPM stops at 1e-10 of the
    # QP's scale, and the VSA's QP is flat along the rates of its inputs)
    assert abs(sparse.metrics.rmse[0] - dense.metrics.rmse[0]) <= 1e-3 * dense.metrics.rmse[0]
    np.testing.assert_allclose(sparse.metrics.max_violation[speeds:speeds + 2],
                               dense.metrics.max_violation[speeds:speeds + 2], atol=1e-3)
    assert np.abs(slack - dense_slack).max() <= 0.02 * dense_slack.max()


def test_osqp_on_the_soft_sparse_qp(tmp_path: Path) -> None:
    """Backend osqp on the soft stage-wise QP (the slacks as stage states, e_0 setting them):
    validate's solver stage gives the C step and OSQP's Python solver set up as the generated
    one the C's own QPs, and they agree exactly at every near point, all solved; at the box
    points the only failures are those both share (OSQP's infeasibility detection on QPs HiGHS
    certifies feasible: the method's, not the C's). The C's 4 s closed loop on VSA tracks as
    the ipm build's (psi RMSE within 1 %; measured 3.47016 against 3.46975 deg), and its
    slacks are reported where the condensed build keeps them."""
    path = soft_vsa(tmp_path, extra="")
    path.write_text(path.read_text(encoding="utf-8").replace("\nsolver:\n",
                                                             "\nsolver:\n  backend: osqp\n", 1),
                    encoding="utf-8")
    spec = load_spec(path)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "osqp")
    report = validate_model(path, count=6)
    by_stage = {(c.stage, c.point_class): c for c in report.checks}
    near, box = by_stage[("solver", "near")], by_stage[("solver", "box")]
    assert near.passed and near.max_abs == 0.0, format_report(report)
    assert near.statuses.count("solved") == near.points >= 6, format_report(report)
    assert all("the same algorithm fails there too" in problem for problem in box.problems), \
        format_report(report)
    assert all(c.passed for c in report.checks if c.stage != "solver"), format_report(report)
    _, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 4.0)
    x0, u0 = initial_conditions(spec)
    psi = {}
    for backend in ("osqp", "ipm"):
        chosen = replace(spec, solver=replace(spec.solver, backend=backend))
        c = GeneratedController(generate(chosen, tmp_path / backend / spec.name).folder,
                                tmp_path / backend / "build")
        run = simulate(chosen, model, c, reference, x0, u0)
        assert all(s in ("solved", "warn_not_solved") for s in run.statuses), backend
        psi[backend] = float(run.metrics.rmse[0])
        layout = make_layout(chosen, model)
        slacks = c._ws("du", layout.n_var)[layout.n_du:]
        stages = c._ws("zs" if backend == "osqp" else "z", layout.horizon * layout.stage_size,
                       (layout.horizon, layout.stage_size))
        np.testing.assert_allclose(slacks, stages[0, layout.nx + layout.nu:], rtol=0,
                                   atol=1e-12)
    assert abs(psi["osqp"] - psi["ipm"]) <= 0.01 * psi["ipm"], psi


def test_auto_builds_a_soft_unstable_plant_sparse_and_it_balances(tmp_path: Path) -> None:
    """The double pendulum (condensed Hessian ~1e35 at N = 100: the condensed build fails on
    every step) with its track limits soft: ``auto`` now picks the sparse formulation (it kept
    a soft model condensed before), and the generated C balances through the position steps
    with every step solved, the cart within its limits (the slack reports no violation)."""
    from slmpcgen.formulations.choice import choose

    source = (EXAMPLES / "double_pendulum.yaml").read_text(encoding="utf-8")
    old = "  x: [-1.0, 1.0]"
    assert old in source
    path = tmp_path / "double_pendulum.yaml"
    path.write_text(source.replace(old, "  x: {bounds: [-1.0, 1.0], soft: {linear: 100, "
                                        "quadratic: 1}}", 1), encoding="utf-8")
    spec = load_spec(path)
    assert spec.mpc.auto_formulation
    choice = choose(spec, "double")
    assert choice.kind == "sparse" and choice.condition > 1e30, choice
    folder = generate(spec, tmp_path / spec.name).folder
    c = GeneratedController(folder, tmp_path / "build")
    assert c.n_soft == 1 and hasattr(c.ws, "vs")
    model = example("double_pendulum")[1]
    reference = load_reference(EXAMPLES / "double_pendulum_reference.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    from test_soft_constraints import _Recorder

    recorder = _Recorder(c)
    result = simulate(spec, model, recorder, reference, x0, u0)
    assert result.metrics.failures == 0, result.statuses[:5]
    assert np.max(np.abs(result.x[:, 1:3])) < np.radians(20.0)
    assert result.metrics.rmse[0] < 0.5
    assert result.metrics.max_violation[0] <= 1e-6
    assert np.all(np.array(recorder.slack) <= 1e-6)
