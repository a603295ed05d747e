"""Closed loops of the reference controller on the examples, judged on the nonlinear plant."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EXAMPLES, example, reference_closed_loop

from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.tools.simulate import SimulationResult, initial_conditions, load_reference, simulate


def run(name: str, reference_csv: str) -> SimulationResult:
    spec, model = example(name)
    reference = load_reference(EXAMPLES / reference_csv, spec, None)
    x0, u0 = initial_conditions(spec)
    return simulate(spec, model, ReferenceController(spec, model=model), reference, x0, u0)


@pytest.fixture(scope="module")
def vsa() -> SimulationResult:
    return reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv")


def test_vsa_initial_state_is_the_equilibrium_at_the_first_reference() -> None:
    spec, model = example("vsa_reaction_wheel")
    x0, u0 = initial_conditions(spec)
    assert np.abs(model.dynamics(x0, u0)).max() < 1e-9
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    np.testing.assert_allclose(model.outputs(x0, u0), reference.values[0], atol=1e-15)


def test_vsa_tracks_the_16s_reference(vsa: SimulationResult) -> None:
    m = vsa.metrics
    assert len(vsa.t) == 1601
    psi_rmse_deg = np.degrees(m.rmse[0])
    # a careful implementation reaches about 1.75 deg on this stand-in trajectory
    assert psi_rmse_deg <= 1.80, psi_rmse_deg
    assert dict(m.status_counts) == {"solved": 1601}


def test_vsa_respects_bounds_and_constraints_on_the_plant(vsa: SimulationResult) -> None:
    m = vsa.metrics
    # exact on any CPU: the controller clips its input to the bounds before it is applied
    assert max(m.max_input_violation) == 0.0
    # The QP holds the constraints on the linearized prediction up to the solver tolerance;
    # the plant is nonlinear, so a small violation remains: at most 5e-3 of the units.
    for name, violation in zip(m.constraint_names, m.max_violation):
        assert violation <= 5e-3, (name, violation)


def test_preview_is_clipped_at_the_end() -> None:
    spec, _ = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    last = len(reference.t) - 1
    preview = reference.preview(last - 3, spec.mpc.horizon)
    # exact: the preview copies reference rows (no arithmetic)
    np.testing.assert_array_equal(preview[:3], reference.values[last - 2:])
    np.testing.assert_array_equal(preview[3:], np.tile(reference.values[last], (17, 1)))


def test_a_qp_osqp_would_refuse_is_never_given_to_it(capfd: pytest.CaptureFixture[str]) -> None:
    """OSQP's update refuses l > u (or a NaN bound) with a C error message and keeps the
    previous QP, whose solution a following solve returns as "solved". The reference checks
    first: such a QP is "problem data invalid", zeros (the previous input held, as the C's
    ERR_SOLVER), nothing printed, and the next valid QP is solved as if nothing happened."""
    spec, model = example("cartpole")
    controller = ReferenceController(spec, model=model)
    x0, u0 = initial_conditions(spec)
    controller.reset(u0)
    preview = np.tile(model.outputs(x0, u0) + 0.1, (spec.mpc.horizon, 1))  # off the start
    *_, qp = controller.build_qp(x0, preview)
    first, status, _ = controller.solve_qp(qp)
    assert status == "solved" and np.any(first != 0)
    for crossed in (qp.l.copy(), np.full_like(qp.l, np.nan)):
        crossed[0] = qp.u[0] + 1.0 if not np.isnan(crossed[0]) else crossed[0]
        bad = type(qp)(P=qp.P, q=-qp.q, A=qp.A, l=crossed, u=qp.u)
        du, status, iterations = controller.solve_qp(bad)
        assert (status, iterations) == ("problem data invalid", 0)
        assert not np.any(du)
    again, status, _ = controller.solve_qp(qp)
    assert status == "solved"
    # warm-started from the same QP's solution, OSQP stops at eps 1e-5 at another iterate:
    # measured 5e-5 apart with max |du| = 10, so 1e-4 of the largest entry
    np.testing.assert_allclose(again, first, rtol=0, atol=1e-4 * float(np.max(np.abs(first))))
    out, err = capfd.readouterr()
    assert "ERROR" not in out + err, out + err
