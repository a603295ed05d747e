"""Modes ltv and sqp in the sparse formulation: the stage-wise QP linearized along the plan.

* The numpy reference (:class:`slmpcgen.formulations.sparse.SparseAlongPlan`): cold, its QP is
  the SLMPC stage-wise QP exactly; at given operating points its minimizer is that of the
  condensed LTV QP built at the same points (``predict_ltv``, ``condense_ltv``), solved
  exactly by the active-set twin: the time-varying stages are placed as the condensed
  formulation places them.
* The generated C against it: the stage data after ``<name>_condense`` cold and along a
  seeded plan (every interval's ``Az``, ``Bz``, ``bz``, Hessian, rows, bounds, the gradients,
  the operating points) to 1e-10 relative; at states and plans recorded in the reference's
  closed loop, a C step gives the reference's status, iterations, input and plan (mode ltv on
  the pendulum and VSA, mode sqp with 3 iterations on VSA).
* Closed loops of the C: the unstable double pendulum at N = 100 along the plan solves every
  step and tracks as the SLMPC build; VSA tracks as the condensed LTV build.
* Backend osqp on the stage-wise QP along the plan: the C step against OSQP's Python solver set
  up as the generated one, on the C's own QPs; its closed loop against the ipm build's.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLES, example, random_points
from test_c_ltv import RTOL, _rel

from slmpcgen.backends.ipm import IpmSettings, qp_scale, solve_stage_qp
from slmpcgen.backends.osqp_sparse import StageMirror
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import discretize, linearize, terminal_at
from slmpcgen.formulations.condensed_ltv import (
    LtvReferenceController,
    LtvStepResult,
    OperatingPoints,
    Plan,
    condense_ltv,
    linearize_intervals,
    predict_ltv,
)
from slmpcgen.formulations.condensed_sqp import SqpReferenceController, SqpStepResult
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.sparse import (
    SparseAlongPlan,
    increments,
    plan_points,
    stage_qp,
    stage_qp_along,
)
from slmpcgen.formulations.stages import CondensedQP, StageQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate
from slmpcgen.tools.validate import format_report, validate_model

STAGE_FIELDS = ("z0", "A", "B", "b", "Q", "q", "R", "D", "lo", "hi")


def _sparse(name: str, mode: str, sqp_iterations: int = 1) -> tuple[ModelSpec, NumericModel]:
    base, model = example(name)
    spec = replace(base, mpc=replace(base.mpc, mode=mode, formulation="sparse",
                                     auto_formulation=False, sqp_iterations=sqp_iterations,
                                     sqp_tolerance=1e-8),
                   solver=replace(base.solver, backend="ipm"))
    return spec, model


def _reference_file(name: str) -> Path:
    return EXAMPLES / ("vsa_reference_16s.csv" if name == "vsa_reaction_wheel"
                       else f"{name}_reference.csv")


def _preview(layout: QpLayout, model: NumericModel, x: np.ndarray, u: np.ndarray,
             rng: np.random.Generator) -> np.ndarray:
    n = layout.horizon
    preview = np.tile(model.outputs(x, u), (n, 1)) + rng.normal(size=(n, layout.ny)) * 0.05
    if layout.input_weights is not None:
        preview = np.hstack([preview, np.tile(u, (n, 1))])
    return preview


def seeded_plan(rng: np.random.Generator, layout: QpLayout, x: np.ndarray,
                u: np.ndarray) -> Plan:
    """A sparse plan around ``(x, u)``: inputs with random increments of 2 % of ``1 + |u|``
    (clipped), states off ``x`` by random walks of 1 % of ``1 + |x|`` per step."""
    steps = rng.normal(size=(layout.horizon, layout.nu)) * 0.02 * (1 + np.abs(u))
    states = x + np.cumsum(rng.normal(size=(layout.horizon, layout.nx)), axis=0) \
        * 0.01 * (1 + np.abs(x))
    return Plan(u=np.clip(u + np.cumsum(steps, axis=0), layout.u_lower, layout.u_upper),
                x_next=states[0].copy(), states=states)


#: (example, mode, integrator, RK4 steps): the unstable pendulum and VSA exact, the
#: cart-pole with RK4 (its intervals by the RK4 map and its sensitivities).
BUILDS = (("double_pendulum", "ltv", "exact", 1), ("vsa_reaction_wheel", "ltv", "exact", 1),
          ("cartpole", "sqp", "rk4", 1))


@pytest.fixture(scope="module", params=BUILDS, ids=[f"{n}-{m}-{i}" for n, m, i, _ in BUILDS])
def built(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
          ) -> tuple[str, ModelSpec, NumericModel, GeneratedController]:
    name, mode, integrator, steps = request.param
    spec, model = _sparse(name, mode, 2 if mode == "sqp" else 1)
    spec = replace(spec, mpc=replace(spec.mpc, integrator=integrator, rk4_steps=steps))
    root = tmp_path_factory.mktemp(f"sparse_{mode}_{name}")
    folder = generate(spec, root / spec.name).folder
    return name, spec, model, GeneratedController(folder, root / "build")


def test_cold_qp_is_the_slmpc_stage_qp() -> None:
    """Without a plan every interval is linearized at the measurement and the held input:
    the stage-wise QP of mode slmpc, exactly (the same arithmetic)."""
    spec, model = _sparse("vsa_reaction_wheel", "ltv")
    layout = make_layout(spec, model)
    along = SparseAlongPlan(spec, model, layout)
    rng = np.random.default_rng(3)
    for x, u in random_points("vsa_reaction_wheel", 3, seed=4):
        preview = _preview(layout, model, x, u, rng)
        ours = along.build(x, u, preview, None, True)[3]
        lin = linearize(model, x, u)
        slmpc = stage_qp(layout, lin, discretize(lin, layout.sample_time), x, u, preview)
        assert isinstance(ours, StageQP)
        for f in STAGE_FIELDS:
            np.testing.assert_array_equal(getattr(ours, f), getattr(slmpc, f), err_msg=f)


@pytest.mark.parametrize("name", ["vsa_reaction_wheel", "double_pendulum", "cartpole"])
def test_minimizer_is_the_condensed_ltv_minimizer(name: str) -> None:
    """At the same operating points (a seeded plan's), the stage-wise QP and the condensed LTV
    QP are one problem in two sets of variables: the interior-point twin's increments reach the
    exact active-set optimum of the condensed QP within the IPM's stopping bound (tol * scale)
    and satisfy its rows to 1e-8, as in test_sparse_formulation's SLMPC check (the increments
    themselves only loosely: the valleys of curvature ~R). On the pendulum N is cut to 25,
    where the condensed Hessian (cond ~1e7) can still be solved exactly; that it cannot at
    N = 100 is why the sparse formulation exists."""
    spec, model = _sparse(name, "ltv")
    if name == "double_pendulum":
        spec = replace(spec, mpc=replace(spec.mpc, horizon=25))
    layout = make_layout(spec, model)
    rng = np.random.default_rng(11)
    compared = 0
    for x, u in random_points(name, 6, seed=12):
        preview = _preview(layout, model, x, u, rng)
        plan = seeded_plan(rng, layout, x, u)
        points = plan_points(x, plan, True)
        lins, discs = linearize_intervals(model, layout.sample_time, points)
        terminal = terminal_at(layout, lins[-1], discs[-1], preview,
                               np.concatenate([points.x[-1], points.u[-1]]))
        sparse = stage_qp_along(layout, lins, discs, x, u, preview, terminal)
        condensed = condense_ltv(layout, predict_ltv(layout, lins, discs, x, u), preview, u,
                                 terminal)
        exact = solve_qp_dual(condensed.P, condensed.q, condensed.A,
                              np.maximum(condensed.l, -1e30), np.minimum(condensed.u, 1e30))
        if exact.status is not QpStatus.OK:
            continue  # an infeasible QP at this random point: both say so elsewhere
        settings = IpmSettings()
        ipm = solve_stage_qp(sparse, settings)
        assert ipm.status == "solved", (name, ipm.status)
        du = increments(layout, ipm.v).reshape(-1)  # both QPs in the scaled du_hat

        def objective(d: np.ndarray, qp: CondensedQP = condensed) -> float:
            return float(0.5 * d @ qp.P @ d + qp.q @ d)

        best = objective(exact.x)
        gap = objective(du) - best
        assert -1e-9 * abs(best) <= gap <= settings.tol * qp_scale(sparse) + 1e-12 * abs(best), \
            (name, gap)
        values = condensed.A @ du
        assert np.all(values >= condensed.l - 1e-8) and np.all(values <= condensed.u + 1e-8)
        np.testing.assert_allclose(du, exact.x, atol=1e-2 * max(1.0, np.abs(exact.x).max()))
        compared += 1
    assert compared >= 3, compared


def test_c_stages_match_the_reference(
        built: tuple[str, ModelSpec, NumericModel, GeneratedController]) -> None:
    """Cold and along seeded plans: every interval's stage data, the gradients, bounds and
    the operating points of the C's ``<name>_condense`` equal the reference's to 1e-10."""
    name, spec, model, c = built
    layout = make_layout(spec, model)
    along = SparseAlongPlan(spec, model, layout)
    n = layout.horizon
    rng = np.random.default_rng(17)
    worst = 0.0
    for k, (x, u) in enumerate(random_points(name, 6, seed=18)):
        preview = _preview(layout, model, x, u, rng)
        plan = seeded_plan(rng, layout, x, u) if k % 2 else None
        expected = along.build(x, u, preview, plan, True)[3]
        assert isinstance(expected, StageQP)
        c.reset(u)
        c.set_plan(plan)
        ours = c.stage_qp(x, preview, np.asarray(layout.input_rate_weights))
        checks = {f: (getattr(ours, f), getattr(expected, f)) for f in STAGE_FIELDS}
        points = plan_points(x, plan, True) if plan is not None else OperatingPoints(
            x=np.tile(x, (n, 1)), u=np.tile(u, (n, 1)), warm=False)
        checks["xbar"] = (c._ws("xbar", n * layout.nx, (n, layout.nx)), points.x)
        checks["ubar"] = (c._ws("ubar", n * layout.nu, (n, layout.nu)), points.u)
        for what, (a, b) in checks.items():
            a, b = np.asarray(a), np.asarray(b)
            same_absent = np.array_equal(np.isinf(a), np.isinf(b))
            assert same_absent, (name, k, what)
            err = _rel(np.where(np.isinf(a), 0.0, a), np.where(np.isinf(b), 0.0, b))
            worst = max(worst, err)
            assert err <= RTOL, (name, k, what, err)
    print(f"\n{name}: sparse {spec.mpc.mode} C stages vs reference, worst {worst:.2e}")


class _Recorder:
    """A reference along a plan in a closed loop, keeping what each step saw."""

    def __init__(self, inner: LtvReferenceController) -> None:
        self.inner = inner
        self.seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, Plan | None,
                              LtvStepResult | SqpStepResult]] = []

    @property
    def u_prev(self) -> np.ndarray:
        return self.inner.u_prev

    def reset(self, u_prev: np.ndarray) -> None:
        self.inner.reset(u_prev)

    def step(self, x: np.ndarray, preview: np.ndarray) -> LtvStepResult | SqpStepResult:
        u_prev, plan = self.inner.u_prev.copy(), self.inner.plan
        result = self.inner.step(x, preview)
        self.seen.append((np.array(x), np.array(preview), u_prev, plan, result))
        return result


@pytest.mark.parametrize("name,mode,seconds", [("double_pendulum", "ltv", 3.0),
                                               ("vsa_reaction_wheel", "ltv", 2.0),
                                               ("vsa_reaction_wheel", "sqp", 1.0)])
def test_c_step_follows_the_reference_closed_loop(name: str, mode: str, seconds: float,
                                                  tmp_path: Path) -> None:
    """At every 5th state of the reference's closed loop, with the plan it had there (warm:
    the plans of the loop, not cold starts), a C step returns the reference's status, its
    interior-point iterations, its input to 1e-9 and its plan (inputs and predicted states)
    to 1e-9 of their scale; mode sqp with up to 3 iterations, their count too."""
    spec, model = _sparse(name, mode, 3 if mode == "sqp" else 1)
    reference = load_reference(_reference_file(name), spec, seconds)
    x0, u0 = initial_conditions(spec)
    inner = (SqpReferenceController if mode == "sqp" else LtvReferenceController)(
        spec, model=model, along=SparseAlongPlan)
    recorder = _Recorder(inner)
    result = simulate(spec, model, recorder, reference, x0, u0)
    assert result.metrics.failures == 0
    c = GeneratedController(generate(spec, tmp_path / spec.name).folder, tmp_path / "build")
    warm = 0
    for x, preview, u_prev, plan, step in recorder.seen[::5]:
        c.reset(u_prev)
        c.set_plan(plan)
        warm += plan is not None
        out = c.step(x, preview)
        assert out.status == "solved" and step.status == "solved", (out.status, step.status)
        np.testing.assert_allclose(out.u, step.u, rtol=0, atol=1e-9)
        if mode == "sqp":
            assert isinstance(step, SqpStepResult)
            assert c.sqp_iterations() == step.sqp_iterations
        else:
            assert out.iterations == step.iterations
        ours, theirs = c.plan(), step.plan
        assert ours is not None and theirs is not None and theirs.states is not None
        assert ours.states is not None
        np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=1e-9)
        scale = max(1.0, float(np.max(np.abs(theirs.states))))
        np.testing.assert_allclose(ours.states, theirs.states, rtol=0, atol=1e-9 * scale)
    assert warm >= len(recorder.seen[::5]) - 1  # every step after the first along a plan


def test_unstable_pendulum_along_the_plan_in_c(tmp_path: Path) -> None:
    """The double pendulum at N = 100, mode ltv, the generated C on its whole reference:
    every step solved, balanced through the position steps (both links within 10 degrees of
    upright), and tracking as the SLMPC build (cart RMSE within 10 %: the intervals'
    linearizations change the predicted path, not its goal)."""
    spec, model = _sparse("double_pendulum", "ltv")
    reference = load_reference(_reference_file("double_pendulum"), spec, None)
    x0, u0 = initial_conditions(spec)
    rmse = {}
    for mode in ("ltv", "slmpc"):
        chosen = replace(spec, mpc=replace(spec.mpc, mode=mode))
        folder = generate(chosen, tmp_path / mode / spec.name).folder
        run = simulate(chosen, model, GeneratedController(folder, tmp_path / mode / "build"),
                       reference, x0, u0)
        assert run.metrics.failures == 0, (mode, run.metrics.status_counts)
        assert np.max(np.abs(np.degrees(run.x[:, 1:3]))) < 10.0, mode
        rmse[mode] = run.metrics.rmse[0]
    assert abs(rmse["ltv"] - rmse["slmpc"]) <= 0.1 * rmse["slmpc"], rmse


def test_vsa_along_the_plan_tracks_as_the_condensed_ltv_build(tmp_path: Path) -> None:
    """VSA, 16 s, mode ltv: the sparse C build and the condensed one solve the same QPs (up to
    the operating states: predicted, or re-simulated from the plan's inputs), every step, and
    their psi RMSE agrees to 0.01 deg (measured 1.74873 against 1.74840 deg)."""
    base, model = example("vsa_reaction_wheel")
    reference = load_reference(_reference_file("vsa_reaction_wheel"), base, None)
    x0, u0 = initial_conditions(base)
    psi = {}
    for kind, backend in (("sparse", "ipm"), ("condensed", "active_set")):
        spec = replace(base, mpc=replace(base.mpc, mode="ltv", formulation=kind,  # type: ignore[arg-type]
                                         auto_formulation=False),
                       solver=replace(base.solver, backend=backend))
        folder = generate(spec, tmp_path / kind / spec.name).folder
        run = simulate(spec, model, GeneratedController(folder, tmp_path / kind / "build"),
                       reference, x0, u0)
        assert run.metrics.failures == 0, (kind, run.metrics.status_counts)
        psi[kind] = float(np.degrees(run.metrics.rmse[0]))
    assert abs(psi["sparse"] - psi["condensed"]) <= 0.01, psi


def test_osqp_on_the_sparse_qp_along_the_plan(tmp_path: Path) -> None:
    """Backend osqp on the stage-wise QP along the plan: at states and plans of the reference's
    closed loop (VSA, 1 s), the C step, given the plan, solves the QP its own condense built
    (every interval's stage data, read back) as OSQP's Python solver set up exactly like it
    (the mirror validate uses, given the same QPs in the same order) does: the same status and
    iterations, the same first input to 1e-9, and it keeps the solution's stages as the plan's
    states. Then the C's own closed loop over 4 s solves every step (warn_not_solved allowed:
    OSQP at its max_iter applies its iterate) and tracks as the ipm build (psi RMSE within 5 %)."""
    spec, model = _sparse("vsa_reaction_wheel", "ltv")
    layout = make_layout(spec, model)
    reference = load_reference(_reference_file("vsa_reaction_wheel"), spec, 1.0)
    x0, u0 = initial_conditions(spec)
    recorder = _Recorder(LtvReferenceController(spec, model=model, along=SparseAlongPlan))
    simulate(spec, model, recorder, reference, x0, u0)
    chosen = replace(spec, solver=replace(spec.solver, backend="osqp"))
    folder = generate(chosen, tmp_path / "osqp" / spec.name).folder
    c = GeneratedController(folder, tmp_path / "osqp" / "build")
    mirror = StageMirror(chosen, build_symbolic(chosen), layout)
    for x, preview, u_prev, plan, _ in recorder.seen[1::10]:
        assert plan is not None
        c.reset(u_prev)
        c.set_plan(plan)
        qp = c.stage_qp(x, preview, np.asarray(layout.input_rate_weights))
        c.set_plan(plan)  # condense kept it; the step prepares again from it
        out = c.step(x, preview)
        found = mirror.solve_stage(qp)
        assert out.status == found.status and out.iterations == found.iterations, \
            (out.status, found.said, out.iterations, found.iterations)
        assert found.du is not None
        expected = np.clip(u_prev + found.du[: layout.nu], layout.u_lower, layout.u_upper)
        np.testing.assert_allclose(out.u, expected, rtol=0, atol=1e-9)
        kept = c.plan()
        assert kept is not None and kept.states is not None
        nz = layout.stage_size
        stages = c._ws("zs", layout.horizon * nz, (layout.horizon, nz))
        np.testing.assert_array_equal(kept.states, stages[:, :layout.nx])
    long = load_reference(_reference_file("vsa_reaction_wheel"), spec, 4.0)
    psi = {}
    for backend in ("osqp", "ipm"):
        picked = replace(spec, solver=replace(spec.solver, backend=backend))
        where = tmp_path / f"loop_{backend}"
        run = simulate(picked, model, GeneratedController(
            generate(picked, where / spec.name).folder, where / "build"), long, x0, u0)
        assert all(s in ("solved", "warn_not_solved") for s in run.statuses), backend
        psi[backend] = float(run.metrics.rmse[0])
    assert abs(psi["osqp"] - psi["ipm"]) <= 0.05 * psi["ipm"], psi


@pytest.mark.parametrize("real", ["double", "float"])
def test_validate_checks_the_sparse_build_along_the_plan(real: str, tmp_path: Path) -> None:
    """``slmpcgen validate`` on the double pendulum built in mode ltv: every stage, from the
    cold start a reset leaves (the C's stage data against the reference's, the C step against
    the twin on the C's own QP), passes in double; in float32 the near class passes (the far
    one is the float method's known failure on this model, as in mode slmpc)."""
    source = (EXAMPLES / "double_pendulum.yaml").read_text(encoding="utf-8")
    model = tmp_path / "double_pendulum.yaml"
    model.write_text(source.replace("\n  horizon:", "\n  mode: ltv\n  horizon:", 1),
                     encoding="utf-8")
    assert load_spec(model).mpc.mode == "ltv"
    report = validate_model(model, count=6, real=real)  # type: ignore[arg-type]
    assert {c.stage for c in report.checks} == {"dynamics", "linearization", "discretization",
                                                 "qp", "solver"}
    assert all(c.points >= 6 for c in report.checks), format_report(report)
    if real == "double":
        assert report.passed, format_report(report)
    else:
        assert all(c.passed for c in report.checks
                   if (c.stage, c.point_class) != ("solver", "box")), format_report(report)
