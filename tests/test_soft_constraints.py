"""Soft state constraints: one exact-penalty slack per soft constraint
(slmpcgen.formulations.layout).

* the soft QP is the hard one plus the slacks' columns and rows (checked entry by entry), and
  where the hard QP is feasible the exact penalty changes nothing: the same increments, zero
  slack (a second solve of the hard QP is the reference);
* the generated C builds the same soft QP as the numpy reference, and its solvers solve it
  (validate's stage checks, both backends);
* an impulse on the VSA link (its rate jumps by 20 rad/s at t = 3 s) makes the hard-constrained
  QP infeasible for good and the closed loop diverges; with the actuator-speed constraints soft
  the controller solves every step, the violation on the plant stays bounded (measured 0.22
  rad/s over a 5 rad/s limit), the slack reports it, and tracking recovers to the undisturbed
  error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLES, example

from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController, soften
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import Backend, ModelSpec, load_spec
from slmpcgen.native.loader import GeneratedController, StepOutput
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate
from slmpcgen.tools.validate import Subject, run_all

VSA = EXAMPLES / "vsa_reaction_wheel.yaml"
SOFT = {"linear": 1000, "quadratic": 10}
#: The impulse: the link's rate jumps by DV (and the wheel's by -DV: an impulse p on the link
#: moves [dpsi, dzeta] by M^-1 [p, 0], which for this mass matrix is p / (M11 - J_w) [1, -1]).
DV = 20.0
IMPULSE_STEP = 300


def soft_vsa(folder: Path) -> ModelSpec:
    """The VSA example with its actuator-speed constraints soft."""
    text = VSA.read_text()
    soft = f"soft: {{linear: {SOFT['linear']}, quadratic: {SOFT['quadratic']}}}"
    for name in ("dth1", "dth2"):
        old = f"  {name}: [-5, 5]"
        assert old in text
        text = text.replace(old, f"  {name}: {{bounds: [-5, 5], {soft}}}", 1)
    path = folder / "vsa_reaction_wheel.yaml"
    path.write_text(text)
    return load_spec(path)


def test_soft_constraints_are_read(tmp_path: Path) -> None:
    spec = soft_vsa(tmp_path)
    soft = {c.name: c.soft for c in spec.constraints}
    assert soft["dzeta"] is None and soft["delta1"] is None
    assert soft["dth1"] is not None and soft["dth1"].linear == 1000.0
    assert soft["dth2"] is not None and soft["dth2"].quadratic == 10.0
    layout = make_layout(spec)
    assert layout.soft == (1, 2) and layout.n_var == 60 + 2
    assert layout.n_con == 100 + 60 + 2 * 20 + 2


def test_soft_qp_is_the_hard_qp_plus_slacks(tmp_path: Path) -> None:
    spec = soft_vsa(tmp_path)
    hard_spec, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    rng = np.random.default_rng(4)
    x0, u0 = initial_conditions(spec)
    for _ in range(5):
        x = x0 + rng.normal(size=spec.nx) * 0.05
        preview = rng.normal(size=(spec.mpc.horizon, spec.ny)) * 0.1
        hard = ReferenceController(hard_spec, model=model)
        hard.reset(u0)
        ours = ReferenceController(spec, model=model)
        ours.reset(u0)
        *_, h = hard.build_qp(x, preview)
        *_, s = ours.build_qp(x, preview)
        nd, ns, ng, n = layout.n_du, layout.n_soft, layout.ng, layout.horizon
        # exact: the soft QP copies the hard QP's blocks and appends constants (no arithmetic
        # on them), in one process
        np.testing.assert_array_equal(s.P[:nd, :nd], h.P)
        np.testing.assert_array_equal(s.P[nd:, nd:], np.diag([10.0, 10.0]))
        assert not s.P[:nd, nd:].any()
        np.testing.assert_array_equal(s.q, np.concatenate([h.q, [1000.0, 1000.0]]))
        # group 1 and 2: the hard rows; a soft g row keeps its lower side with +s_k
        np.testing.assert_array_equal(s.A[: layout.soft_rows, :nd], h.A)
        np.testing.assert_array_equal(s.l[: layout.soft_rows], h.l)
        for k, c in enumerate(layout.soft):
            for i in range(n):
                g_row, upper = i * ng + c, layout.soft_rows + i * ns + k
                assert s.A[g_row, nd + k] == 1.0 and s.u[g_row] == np.inf
                np.testing.assert_array_equal(s.A[upper, :nd], h.A[g_row])
                assert s.A[upper, nd + k] == -1.0
                assert (s.l[upper], s.u[upper]) == (-np.inf, h.u[g_row])
            slack = layout.slack_rows + k
            assert s.A[slack, nd + k] == 1.0 and not s.A[slack, :nd].any()
            assert (s.l[slack], s.u[slack]) == (0.0, np.inf)
        again = soften(layout, h)
        for name in ("P", "q", "A", "l", "u"):
            np.testing.assert_array_equal(getattr(again, name), getattr(s, name))


def test_exact_penalty_changes_nothing_where_the_hard_qp_is_feasible(tmp_path: Path) -> None:
    spec = soft_vsa(tmp_path)
    hard_spec, model = example("vsa_reaction_wheel")
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(5)
    seen_active = 0
    for _ in range(8):
        x = x0 + rng.normal(size=spec.nx) * 0.05
        preview = np.tile([x0[0] + rng.normal() * 0.3, 0.0], (spec.mpc.horizon, 1))
        qps = []
        for s in (hard_spec, spec):
            c = ReferenceController(s, model=model)
            c.reset(u0)
            qps.append(c.build_qp(x, preview)[-1])
        hard = solve_qp_dual(qps[0].P, qps[0].q, qps[0].A, qps[0].l, qps[0].u)
        soft = solve_qp_dual(qps[1].P, qps[1].q, qps[1].A, qps[1].l, qps[1].u)
        assert hard.status == QpStatus.OK and soft.status == QpStatus.OK
        nd = make_layout(spec).n_du
        np.testing.assert_allclose(soft.x[:nd], hard.x, rtol=0, atol=1e-9)
        assert np.all(np.abs(soft.x[nd:]) <= 1e-10)
        # the exactness is only tested where the hard solution sits on a soft constraint: count
        # the soft constraints' rows at a bound (measured: 9-38 of 40 at these samples)
        layout = make_layout(spec)
        ax = qps[0].A @ hard.x
        rows = [i * layout.ng + c for i in range(layout.horizon) for c in layout.soft]
        at_bound = [r for r in rows if min(abs(ax[r] - qps[0].l[r]), abs(ax[r] - qps[0].u[r]))
                    <= 1e-9 * max(1.0, abs(qps[0].u[r]))]
        seen_active += bool(at_bound)
    assert seen_active == 8


@pytest.mark.parametrize("backend", ["active_set", "osqp"])
def test_generated_soft_qp_matches_the_reference(tmp_path: Path, backend: Backend) -> None:
    spec = soft_vsa(tmp_path)
    folder = generate(spec, tmp_path / spec.name, backend=backend).folder
    subject = Subject(spec, GeneratedController(folder, tmp_path / "build"))
    for check in run_all(subject, count=6, seed=2):
        assert check.passed, (check.stage, check.point_class, check.max_rel, check.where,
                              check.problems)


class _Recorder:
    """The generated controller, remembering the slacks each step reported."""

    def __init__(self, controller: GeneratedController) -> None:
        self.c = controller
        self.slack: list[np.ndarray] = []

    def reset(self, u_prev: np.ndarray) -> None:
        self.c.reset(u_prev)

    def step(self, x: np.ndarray, preview: np.ndarray) -> StepOutput:
        out = self.c.step(x, preview)
        self.slack.append(out.slack)
        return out


def _impulse(k: int, x: np.ndarray) -> np.ndarray:
    if k == IMPULSE_STEP:
        x[1] += DV
        x[2] -= DV
    return x


def test_impulse_breaks_hard_constraints_and_soft_ones_ride_through(tmp_path: Path) -> None:
    hard_spec, model = example("vsa_reaction_wheel")
    soft_spec = soft_vsa(tmp_path)
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", hard_spec, None)
    x0, u0 = initial_conditions(hard_spec)
    runs = {}
    for label, spec, disturbance in (("hard", hard_spec, _impulse), ("soft", soft_spec, _impulse),
                                     ("calm", soft_spec, None)):
        folder = generate(spec, tmp_path / label / spec.name).folder
        controller = _Recorder(GeneratedController(folder, tmp_path / label / "build"))
        result = simulate(spec, model, controller, reference, x0, u0, disturbance=disturbance)
        runs[label] = (result, np.array(controller.slack))
    hard, _ = runs["hard"]
    soft, slack = runs["soft"]
    calm, calm_slack = runs["calm"]

    # hard: the QP is infeasible from the impulse on, the controller holds its input, the
    # link falls and the wheel runs far beyond its limit
    assert hard.metrics.failures > 1000
    assert set(hard.statuses[:IMPULSE_STEP + 1]) == {"solved"}
    assert hard.metrics.max_violation[0] > 100.0  # dzeta, rad/s beyond 260

    # soft: every step solved, a bounded violation of the soft constraints only, reported
    assert soft.metrics.failures == 0
    speeds = [c.name for c in soft_spec.constraints].index("dth1")
    violation = soft.metrics.max_violation
    assert 0.0 < max(violation[speeds:speeds + 2]) <= 0.5, violation
    # the hard ones hold up to the linearization's error (5e-3, as in the undisturbed loop)
    assert violation[0] <= 5e-3 and max(violation[3:]) <= 5e-3
    assert np.all(slack[:IMPULSE_STEP] <= 1e-9)  # no slack before the impulse
    assert slack[IMPULSE_STEP + 1:].max() > 0.05  # the violation is predicted and reported

    # recovery: over the last 3 s the tracking error is that of the undisturbed run
    def late_rmse(r: object) -> float:
        y, ref = r.y[-300:, 0], r.r[-300:, 0]  # type: ignore[attr-defined]
        return float(np.sqrt(np.mean((y - ref) ** 2)))

    assert abs(late_rmse(soft) - late_rmse(calm)) <= 0.05 * late_rmse(calm)
    # undisturbed, the exact penalty is not felt: the soft controller tracks as the hard one
    assert calm.metrics.failures == 0 and np.all(calm_slack <= 1e-9)
    print(f"\nimpulse {DV} rad/s at t = {IMPULSE_STEP / 100:g} s: hard {hard.metrics.failures} "
          f"failed steps, soft 0; soft max violation {max(violation):.3f} rad/s, max slack "
          f"{slack.max():.3f}; late psi RMSE soft {np.degrees(late_rmse(soft)):.4f} deg, "
          f"undisturbed {np.degrees(late_rmse(calm)):.4f} deg")


@pytest.mark.parametrize("backend", ["active_set", "osqp"])
def test_soft_constraints_in_ltv_mode(tmp_path: Path, backend: Backend) -> None:
    """Mode ltv shares the slack rows (condensed_tail.c.j2): its soft QP equals the numpy LTV
    reference's (slmpcgen.formulations.condensed_ltv with reference.soften) to 1e-10 with a warm
    plan."""
    from slmpcgen.formulations.condensed_ltv import Plan, build_ltv_qp

    spec = soft_vsa(tmp_path)
    _, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    folder = generate(spec, tmp_path / spec.name, mode="ltv", backend=backend).folder
    c = GeneratedController(folder, tmp_path / "build")
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(8)
    for _ in range(3):
        x = x0 + rng.normal(size=spec.nx) * 0.05
        preview = rng.normal(size=(spec.mpc.horizon, spec.ny)) * 0.1
        plan = Plan(u=np.clip(u0 + np.cumsum(rng.normal(size=(spec.mpc.horizon, spec.nu))
                                             * 0.02, axis=0),
                              np.asarray(layout.u_lower), np.asarray(layout.u_upper)),
                    x_next=x + 0.01 * (1 + np.abs(x)) * rng.normal(size=spec.nx))
        *_, expected = build_ltv_qp(layout, model, x, u0, preview, plan)
        c.reset(u0)
        c.set_plan(plan)
        ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
        for name in ("P", "q", "A", "l", "u"):
            a = getattr(ours, name)
            b = np.clip(getattr(expected, name), -1e30, 1e30)
            scale = np.abs(b[np.abs(b) < 1e30]).max()
            assert np.abs(a - b).max() <= 1e-10 * scale, name
