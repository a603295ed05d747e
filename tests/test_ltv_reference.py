"""The LTV reference (slmpcgen/formulations/condensed_ltv.py) against independent references: the
SLMPC reference
(equal operating points), the dense condensation, an explicit simulation of the time-varying
model, scipy's ZOH discretization and a fine RK45 integration, and closed loops on the
nonlinear plant compared with SLMPC's."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from conftest import CONDENSED_EXAMPLES, EXAMPLES, example, random_points, reference_closed_loop
from scipy.integrate import solve_ivp
from test_examples_closed_loop import CASES

from slmpcgen.formulations.condensed import (
    ReferenceController,
    condense,
    discretize,
    linearize,
    predict,
)
from slmpcgen.formulations.condensed_ltv import (
    LtvPrediction,
    LtvReferenceController,
    LtvStepResult,
    OperatingPoints,
    condense_ltv,
    linearize_intervals,
    predict_ltv,
    rollout_intervals,
    shift_inputs,
)
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.simulate import SimulationResult, initial_conditions, load_reference, simulate

# Equal operating points: the same arithmetic as SLMPC up to the order of the sums (blockwise
# here, BLAS there), so only rounding separates the two (measured <= 3e-15 relative).
QP_TOL = 1.0e-12
# Prediction and discretization against explicit simulation / scipy / RK45 at 1e-13: exact up
# to rounding and the integrator's tolerance, as in tests/test_discretize.py.
TOL = 1.0e-10


def relative(got: np.ndarray, expected: np.ndarray) -> float:
    """Norm of the difference relative to the expected array's (a zero array must match exactly)."""
    return float(np.linalg.norm(got - expected) / max(np.linalg.norm(expected), 1e-300))


def assert_same_qp(got: CondensedQP, expected: CondensedQP, tol: float) -> None:
    for name in ("P", "q", "A"):
        a, b = getattr(got, name), getattr(expected, name)
        assert a.shape == b.shape, name
        assert relative(a, b) <= tol, (name, relative(a, b))
    for name in ("l", "u"):
        a, b = getattr(got, name), getattr(expected, name)
        finite = np.isfinite(b)
        np.testing.assert_array_equal(a[~finite], b[~finite])
        assert np.all(np.isfinite(a[finite])), name
        assert relative(a[finite], b[finite]) <= tol, (name, relative(a[finite], b[finite]))


# The examples' outputs and constraints are all affine in the state with constant Jacobians, so
# they cannot tell which interval's linearization a row uses; this model's rows are nonlinear
# in the state and depend on the input (a feed-through output and an input-state product).
NONLINEAR_ROWS = """\
name: nonlinear_rows
states: [th, w]
inputs: [tau]
definitions: {power: tau*w}
dynamics: {th: w, w: -4*sin(th) - 0.2*w + tau + 0.1*tau**2}
outputs: {tip: sin(th) + 0.05*tau**2}
constraints: {power: [-1.5, 1.5], tip: [-0.95, 0.95]}
input_bounds: {tau: [-2, 2]}
mpc: {sample_time: 0.05, horizon: 8, output_weights: [10], input_rate_weights: [0.1]}
simulation: {initial_state: [0.3, 0], initial_input: [0]}
"""
MODEL_NAMES = [*CONDENSED_EXAMPLES, "nonlinear_rows"]
Case = tuple[str, ModelSpec, NumericModel]


@pytest.fixture(scope="module", params=MODEL_NAMES)
def case(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Case:
    name = str(request.param)
    if name != "nonlinear_rows":
        return (name, *example(name))
    path = tmp_path_factory.mktemp("ltv") / "nonlinear_rows.yaml"
    path.write_text(NONLINEAR_ROWS)
    spec = load_spec(path)
    return name, spec, NumericModel(build_symbolic(spec))


def seeded_points(case: Case, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """conftest.random_points for the examples; the same recipe for the extra model."""
    name, spec, _ = case
    if name != "nonlinear_rows":
        return random_points(name, count, seed)
    x0, _ = initial_conditions(spec)
    rng = np.random.default_rng(seed)
    return [(x0 + 0.3 * rng.normal(size=spec.nx), rng.uniform(-2.0, 2.0, size=spec.nu))
            for _ in range(count)]


def distinct_points(case: Case, seed: int) -> tuple[np.ndarray, np.ndarray, OperatingPoints]:
    """A measured state, the previous input and N independent random operating points (the
    worst case for the bookkeeping: every interval has a visibly different model)."""
    n = case[1].mpc.horizon
    pts = seeded_points(case, n + 1, seed)
    x, u_prev = pts[0]
    xs = np.array([x] + [p[0] for p in pts[2:]])
    us = np.array([p[1] for p in pts[1:]])
    return x, u_prev, OperatingPoints(x=xs, u=us, warm=True)


def time_varying_model(case: Case, seed: int) -> tuple[QpLayout, np.ndarray, np.ndarray, tuple,
                                                       tuple, LtvPrediction]:
    _, spec, model = case
    layout = make_layout(spec)
    x, u_prev, points = distinct_points(case, seed)
    lins, discs = linearize_intervals(model, spec.mpc.sample_time, points)
    return layout, x, u_prev, lins, discs, predict_ltv(layout, lins, discs, x, u_prev)


# 1. Equal operating points: the LTV QP is the SLMPC QP ---------------------------------------


def test_equal_operating_points_give_the_slmpc_qp(case: Case) -> None:
    example_name, spec, model = case
    layout = make_layout(spec)
    n, ts = layout.horizon, spec.mpc.sample_time
    rng = np.random.default_rng(21)
    for x, u_prev in seeded_points(case, 3, seed=22):
        points = OperatingPoints(x=np.tile(x, (n, 1)), u=np.tile(u_prev, (n, 1)), warm=True)
        lins, discs = linearize_intervals(model, ts, points)
        pred = predict_ltv(layout, lins, discs, x, u_prev)
        preview = np.tile(model.outputs(x, u_prev), (n, 1)) + 0.1 * rng.normal(
            size=(n, layout.ny))
        lin = linearize(model, x, u_prev)
        ref_pred = predict(layout, lin, discretize(lin, ts), x, u_prev)
        dense = pred.dense()
        for field in ("Sx", "x_free", "Sy", "y_free", "Sg", "g_free"):
            a, b = getattr(dense, field), getattr(ref_pred, field)
            assert a.shape == b.shape, field
            if b.size:
                assert relative(a, b) <= QP_TOL, (example_name, field, relative(a, b))
        assert_same_qp(condense_ltv(layout, pred, preview, u_prev),
                       condense(layout, ref_pred, preview, u_prev), QP_TOL)


def test_block_condensation_equals_the_dense_one_at_distinct_points(case: Case) -> None:
    """The blockwise sums over the non-zero blocks (what C follows) against
    slmpcgen.formulations.condensed.condense's dense products on the same time-varying
    prediction."""
    rng = np.random.default_rng(23)
    for seed in (24, 25):
        layout, _, u_prev, _, _, pred = time_varying_model(case, seed)
        preview = rng.normal(size=(layout.horizon, layout.ny))
        qp = condense_ltv(layout, pred, preview, u_prev)
        assert_same_qp(qp, condense(layout, pred.dense(), preview, u_prev), QP_TOL)
        # and the sparsity the generated solvers are built from covers every entry
        assert not np.any(qp.A[~layout.a_pattern()])


def test_cost_equals_the_definition_at_distinct_points(case: Case) -> None:
    """1/2 du'P du + q'du + const equals 1/2 (e'Qe + du'R du), e from the explicit simulation."""
    rng = np.random.default_rng(26)
    layout, x, u_prev, lins, discs, pred = time_varying_model(case, 27)
    n = layout.horizon
    preview = rng.normal(size=(n, layout.ny))
    qp = condense_ltv(layout, pred, preview, u_prev)
    qd = np.tile(layout.output_weights, n)
    rd = np.tile(layout.input_rate_weights, n)
    e0 = simulate_time_varying(lins, discs, x, u_prev, np.zeros(layout.n_var))[1].ravel() \
        - preview.ravel()
    for _ in range(3):
        du = 0.05 * rng.normal(size=layout.n_var)
        e = simulate_time_varying(lins, discs, x, u_prev, du)[1].ravel() - preview.ravel()
        direct = 0.5 * (e @ (qd * e) + du @ (rd * du))
        via_qp = 0.5 * du @ qp.P @ du + qp.q @ du + 0.5 * e0 @ (qd * e0)
        assert abs(direct - via_qp) <= 1e-9 * max(1.0, abs(direct))


# 2. The time-varying prediction against an explicit simulation -------------------------------


def simulate_time_varying(lins: tuple, discs: tuple, x: np.ndarray, u_prev: np.ndarray,
                          du: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, outputs and constraint functions at k+1..k+N, step by step: interval i is
    x_{i+1} = A_i x_i + B_i u_i + K_i, and the rows at k+i use interval i-1's affine maps
    with the input u_{k+i-1} that acted over it."""
    n = len(discs)
    u_seq = u_prev + np.cumsum(du.reshape(n, len(u_prev)), axis=0)
    state, xs, ys, gs = x, [], [], []
    for i in range(n):
        d, lin = discs[i], lins[i]
        state = d.A_d @ state + d.B_d @ u_seq[i] + d.K_d
        xs.append(state)
        ys.append(lin.C_c @ state + lin.D_c @ u_seq[i] + lin.y_c)
        gs.append(lin.G_c @ state + lin.H_c @ u_seq[i] + lin.g_c)
    return np.array(xs), np.array(ys), np.array(gs).reshape(n, -1)


def test_prediction_reproduces_the_time_varying_simulation(case: Case) -> None:
    rng = np.random.default_rng(28)
    for seed in (29, 30):
        layout, x, u_prev, lins, discs, pred = time_varying_model(case, seed)
        dense = pred.dense()
        for _ in range(3):
            du = 0.05 * rng.normal(size=layout.n_var)
            xs, ys, gs = simulate_time_varying(lins, discs, x, u_prev, du)
            for S, free, direct in ((dense.Sx, dense.x_free, xs), (dense.Sy, dense.y_free, ys),
                                    (dense.Sg, dense.g_free, gs)):
                expected = direct.ravel()
                got = S @ du + free
                assert np.linalg.norm(got - expected) <= TOL * max(1.0, np.linalg.norm(expected))


def test_sensitivity_blocks_are_block_lower_triangular(case: Case) -> None:
    """x_{k+i} and the rows at k+i depend on du_0..du_{i-1} only: blocks l >= i are zero."""
    layout, *_, pred = time_varying_model(case, 31)
    n = layout.horizon
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)  # [i-1, l] with l >= i
    for blocks in (pred.gamma, pred.y_blocks, pred.g_blocks):
        assert not np.any(blocks[upper])
    assert np.all(np.abs(pred.gamma[~upper]).sum(axis=(1, 2)) > 0)


def test_the_prediction_passes_through_the_rolled_out_points(case: Case) -> None:
    """At the increments that reproduce the operating inputs, the prediction returns the
    operating states (1e-10: N steps of the same affine maps, rounding only)."""
    _, spec, model = case
    layout = make_layout(spec)
    rng = np.random.default_rng(32)
    for x, u_prev in seeded_points(case, 2, seed=33):
        inputs = u_prev + np.cumsum(0.05 * rng.normal(size=(layout.horizon, spec.nu)), axis=0)
        points, lins, discs = rollout_intervals(model, spec.mpc.sample_time, x, inputs, True)
        pred = predict_ltv(layout, lins, discs, x, u_prev)
        du = np.diff(np.vstack([u_prev[None, :], inputs]), axis=0).ravel()
        states = (pred.dense().Sx @ du + pred.dense().x_free).reshape(layout.horizon, spec.nx)
        scale = max(1.0, float(np.linalg.norm(points.x)))
        assert np.linalg.norm(states[:-1] - points.x[1:]) <= TOL * scale
        # each interval is linearized at its point
        for i, lin in enumerate(lins):
            np.testing.assert_array_equal(lin.x_op, points.x[i])
            np.testing.assert_array_equal(lin.u_op, inputs[i])


# 3. Each interval's discretization against scipy and RK45 -------------------------------------


def warm_step(case: Case) -> tuple[NumericModel, float, LtvStepResult]:
    """The second step of the controller at the model's initial state, towards a shifted
    reference: operating points that differ from interval to interval, from a real plan."""
    _, spec, model = case
    x0, u0 = initial_conditions(spec)
    controller = LtvReferenceController(spec, model=model)
    controller.reset(u0)
    target = np.tile(model.outputs(x0, u0), (spec.mpc.horizon, 1)) + 0.05
    first = controller.step(x0, target)
    second = controller.step(x0, target)
    assert not first.points.warm and second.points.warm
    return model, spec.mpc.sample_time, second


def test_each_interval_matches_cont2discrete_and_rk45(case: Case) -> None:
    model, ts, result = warm_step(case)
    points = result.points
    assert np.linalg.norm(np.diff(points.x, axis=0)) > 0  # the models are really different
    for i, (lin, disc) in enumerate(zip(result.linearizations, result.discretizations)):
        ref = linearize(model, points.x[i], points.u[i])
        for name in ("A_c", "B_c", "K_c", "C_c", "D_c", "y_c", "G_c", "H_c", "g_c"):
            np.testing.assert_array_equal(getattr(lin, name), getattr(ref, name))
        nx, nu = lin.B_c.shape
        # K_c is a constant input held over the sample: append it as an input column
        b_aug = np.column_stack([lin.B_c, lin.K_c])
        a_d, b_d, *_ = scipy.signal.cont2discrete(
            (lin.A_c, b_aug, np.eye(nx), np.zeros((nx, nu + 1))), ts, method="zoh")
        assert relative(disc.A_d, a_d) <= TOL
        assert np.linalg.norm(disc.B_d - b_d[:, :nu]) <= TOL * max(1.0, np.linalg.norm(b_d))
        assert np.linalg.norm(disc.K_d - b_d[:, nu]) <= TOL * max(1.0, np.linalg.norm(b_d))
        u = points.u[i]
        sol = solve_ivp(lambda _t, s, lin=lin, u=u: lin.A_c @ s + lin.B_c @ u + lin.K_c,
                        (0.0, ts), points.x[i], method="RK45", rtol=1e-13, atol=1e-13)
        exact = sol.y[:, -1]
        step = disc.A_d @ points.x[i] + disc.B_d @ u + disc.K_d
        assert np.linalg.norm(step - exact) <= TOL * max(1.0, np.linalg.norm(exact))


# Operating points: cold start, shift, reset ----------------------------------------------------


def test_operating_points_cold_start_shift_and_reset() -> None:
    spec, model = example("vsa_reaction_wheel")
    x0, u0 = initial_conditions(spec)
    n = spec.mpc.horizon
    controller = LtvReferenceController(spec, model=model)
    controller.reset(u0)
    x = x0 + 0.01
    preview = np.tile(model.outputs(x0, u0), (n, 1)) + 0.1
    cold = controller.step(x, preview)
    # cold: every interval at the measurement and the held input, SLMPC's model and QP
    assert not cold.points.warm
    np.testing.assert_array_equal(cold.points.u, np.tile(u0, (n, 1)))
    np.testing.assert_array_equal(cold.points.x, np.tile(x, (n, 1)))
    ref = linearize(model, x, u0)
    for lin in cold.linearizations:
        np.testing.assert_array_equal(lin.A_c, ref.A_c)
    slmpc = ReferenceController(spec, model=model)
    slmpc.reset(u0)
    qp = slmpc.build_qp(x, preview)[-1]
    for name in ("P", "q", "l", "u"):
        theirs = getattr(qp, name)
        np.testing.assert_allclose(getattr(cold.qp, name), theirs, rtol=0,
                                   atol=1e-10 * max(1.0, float(np.abs(theirs[np.isfinite(
                                       theirs)]).max())))
    assert cold.plan is not None
    np.testing.assert_allclose(cold.plan.u, np.clip(
        u0 + np.cumsum(cold.du.reshape(n, spec.nu), axis=0), controller.u_lower,
        controller.u_upper), rtol=0, atol=0)
    np.testing.assert_array_equal(cold.plan.u[0], cold.u)
    # warm: the plan's inputs shifted by one, the last repeated; states rolled out from x
    x_next = x + 0.001
    warm = controller.step(x_next, preview)
    assert warm.points.warm
    np.testing.assert_array_equal(warm.points.u[:-1], cold.plan.u[1:])
    np.testing.assert_array_equal(warm.points.u[-1], cold.plan.u[-1])
    np.testing.assert_array_equal(warm.points.u, shift_inputs(cold.plan))
    # the first operating state is the one the plan predicted (interval 0 of the cold step
    # from x under the applied input), not the new measurement; the free response starts at it
    d0 = cold.discretizations[0]
    np.testing.assert_allclose(cold.plan.x_next, d0.A_d @ x + d0.B_d @ cold.u + d0.K_d,
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(warm.points.x[0], cold.plan.x_next)
    assert np.abs(warm.points.x[0] - x_next).max() > 1e-3  # the test can tell them apart
    d0 = warm.discretizations[0]
    np.testing.assert_allclose(warm.prediction.x_free[0],
                               d0.A_d @ x_next + d0.B_d @ cold.u + d0.K_d,
                               rtol=0, atol=1e-10)
    for i in range(n - 1):
        d = warm.discretizations[i]
        np.testing.assert_allclose(warm.points.x[i + 1], d.A_d @ warm.points.x[i]
                                   + d.B_d @ warm.points.u[i] + d.K_d, rtol=0, atol=1e-12)
    # reset forgets the plan
    controller.reset(u0)
    again = controller.step(x, preview)
    assert not again.points.warm
    # exact: the same computation on the same data in one process (determinism, not a CPU's bits)
    np.testing.assert_array_equal(again.qp.P, cold.qp.P)
    np.testing.assert_array_equal(again.du, cold.du)


# 4-5. Closed loops on the nonlinear plant -------------------------------------------------------


class RecordingLtv(LtvReferenceController):
    """The LTV controller, keeping every step's result for inspection."""

    def __init__(self, spec: ModelSpec, model: NumericModel) -> None:
        super().__init__(spec, model=model)
        self.results: list[LtvStepResult] = []

    def step(self, x: np.ndarray, preview: np.ndarray) -> LtvStepResult:
        result = super().step(x, preview)
        self.results.append(result)
        return result


def run_ltv(name: str, reference_csv: str) -> tuple[SimulationResult, RecordingLtv]:
    spec, model = example(name)
    reference = load_reference(EXAMPLES / reference_csv, spec, None)
    x0, u0 = initial_conditions(spec)
    controller = RecordingLtv(spec, model=model)
    return simulate(spec, model, controller, reference, x0, u0), controller


@pytest.fixture(scope="module")
def vsa_ltv() -> tuple[SimulationResult, RecordingLtv]:
    return run_ltv("vsa_reaction_wheel", "vsa_reference_16s.csv")


def test_vsa_ltv_tracks_at_least_as_well_as_slmpc(
        vsa_ltv: tuple[SimulationResult, RecordingLtv]) -> None:
    ours = vsa_ltv[0].metrics
    slmpc = reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv").metrics
    # measured: LTV 1.7485 deg, SLMPC 1.7509 deg. The gap is the same with OSQP at eps 1e-7
    # (1.7485 vs 1.7511 deg), so it is the model's, not the solver tolerance's; the choices of
    # operating points tried moved the LTV value by at most 1e-3 deg (ltv.py's docstring)
    assert ours.rmse[0] <= slmpc.rmse[0], (np.degrees(ours.rmse[0]), np.degrees(slmpc.rmse[0]))
    # Every QP usable, and OSQP (eps 1e-5, max_iter 4000, warm-started) solved all but at
    # most three: on this run its warm start needs more than 4000 iterations on two QPs
    # (measured at step 606 before the cold start became SLMPC's: 2975 iterations from cold,
    # the solution 3e-4 A from the iterate it stopped at), where the first operating state,
    # the plan's predicted one, differs from the measurement by at most 6e-7. Before the RTI
    # split (operating states from the measurement) all 1601 ended "solved": a property of
    # ADMM's warm start on these QPs, not of the QPs; the generated C's exact active set
    # solves every step (tests/test_c_ltv.py).
    counts = dict(ours.status_counts)
    assert counts.get("solved", 0) >= 1598 and set(counts) <= {"solved", "solved inaccurate"}
    # exact on any CPU: the controller clips its input to the bounds before it is applied
    assert max(ours.max_input_violation) == 0.0
    # the same bound as the SLMPC test (tests/test_closed_loop.py): the plant is nonlinear.
    # Measured: as SLMPC (dth1, dth2 1.6e-3 rad/s), plus 6e-6 / 1.4e-5 m on delta1 / delta2
    # where the QP rows themselves are violated by OSQP's tolerance (5e-8 m at eps 1e-7)
    for name, violation in zip(ours.constraint_names, ours.max_violation):
        assert violation <= 5e-3, (name, violation)


def test_vsa_ltv_predicts_the_plant_better_than_slmpc(
        vsa_ltv: tuple[SimulationResult, RecordingLtv]) -> None:
    """The point of the mode: at sampled steps of the closed loop, the QP's predicted outputs
    for its own solution against a DOP853 simulation of the nonlinear plant under those inputs,
    and SLMPC's single model predicting the same inputs from the same state."""
    result, controller = vsa_ltv
    spec, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    n, nu, ts = layout.horizon, layout.nu, spec.mpc.sample_time
    _, u0 = initial_conditions(spec)
    acting = np.vstack([u0[None, :], result.u[:-1]])  # u_prev of each step
    ltv_err, slmpc_err = [], []
    for k in range(50, 1600, 100):
        step = controller.results[k]
        du, u_prev, x = step.du, acting[k], result.x[k]
        inputs = u_prev + np.cumsum(du.reshape(n, nu), axis=0)
        state, plant = x, []
        for u in inputs:
            state = solve_ivp(lambda _t, s, u=u: model.dynamics(s, u), (0.0, ts), state,
                              method="DOP853", rtol=1e-10, atol=1e-10).y[:, -1]
            plant.append(model.outputs(state, u))
        dense = step.prediction.dense()
        lin = linearize(model, x, u_prev)
        slmpc = predict(layout, lin, discretize(lin, ts), x, u_prev)
        ltv_err.append(np.abs(dense.Sy @ du + dense.y_free - np.ravel(plant)).max())
        slmpc_err.append(np.abs(slmpc.Sy @ du + slmpc.y_free - np.ravel(plant)).max())
    # measured (largest output error over the horizon, rad and rad/s): medians 6.3e-7 (LTV)
    # and 1.4e-4 (SLMPC), sums 1.5e-4 and 1.2e-2; both ~1e-14 at the first sampled step, at
    # the initial equilibrium
    assert np.median(ltv_err) <= 0.1 * np.median(slmpc_err), (ltv_err, slmpc_err)
    assert sum(ltv_err) <= 0.1 * sum(slmpc_err), (ltv_err, slmpc_err)


@pytest.mark.parametrize("name", sorted(CASES))
def test_other_examples_run_without_failures(name: str) -> None:
    reference_csv, samples, rmse_limits, violation_limits = CASES[name]
    result, _ = run_ltv(name, reference_csv)
    ours = result.metrics
    slmpc = reference_closed_loop(name, reference_csv).metrics
    assert dict(ours.status_counts) == {"solved": samples}
    # exact on any CPU: the controller clips its input to the bounds before it is applied
    assert max(ours.max_input_violation) == 0.0
    # the SLMPC limits (about 25% above SLMPC's own values), and within 5% of SLMPC's RMSE.
    # Measured LTV / SLMPC: cartpole p 2.673e-3 / 2.783e-3 m, theta 5.994e-2 / 6.002e-2 rad;
    # sea_arm q1 6.937e-4 / 6.840e-4 rad, q2 3.453e-3 / 3.490e-3 rad. Constraint violations
    # as SLMPC's except sea_arm phi1, 1.2e-5 rad: the QP row's own violation, OSQP tolerance
    for output, rmse, theirs in zip(ours.output_names, ours.rmse, slmpc.rmse):
        assert rmse <= rmse_limits[output], (name, output, rmse)
        assert rmse <= 1.05 * theirs, (name, output, rmse, theirs)
    for constraint, violation in zip(ours.constraint_names, ours.max_violation):
        assert violation <= violation_limits[constraint], (name, constraint, violation)
