"""Mode sqp (issue 15): Gauss-Newton SQP iterations of the LTV QP at each measurement.

The independent references:
* the numpy SQP reference (slmpcgen/formulations/condensed_sqp.py) with one iteration is the
  LTV reference, input for input;
* the generated C against it, every iteration: at the states, plans and iterates of a
  reference closed loop, the C's QP of iteration j (linearized along the plan iteration j - 1
  returned, unshifted) equals the reference's to 1e-10, and a C step from a recorded state and
  plan gives the reference's input and iteration count;
* converged, the SQP solves the horizon NLP: its first input equals the NMPC baseline's (CasADi
  + IPOPT on the same cost and constraints) to the two integrators' difference with the
  exponential Euler step, and to IPOPT's tolerance with the NMPC's own RK4
  (mpc.integrator: rk4, 20 steps);
* the closed loop on the paper's 16 s VSA reference: K = 2 tracks within 0.005 deg of the NMPC
  (psi RMSE <= 1.700 deg) and better than LTV (1.7484 deg).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example
from test_c_ltv import RTOL as LTV_RTOL
from test_c_ltv import _q_terms, _Recorder, _rel

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed_ltv import LtvReferenceController
from slmpcgen.formulations.condensed_sqp import SqpReferenceController, SqpStepResult
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

#: OSQP where its answer is the QP's to ~1e-9, so that C (exact active set) and reference agree.
TIGHT = SolverSettings(max_iter=200_000, eps_abs=1e-11, eps_rel=1e-11)


def _sqp(spec: ModelSpec, iterations: int, tolerance: float = 1e-8) -> ModelSpec:
    return replace(spec, mpc=replace(spec.mpc, mode="sqp", sqp_iterations=iterations,
                                     sqp_tolerance=tolerance))


#: The recorded closed loop: its spec, its model and the recorder.
Recorded = tuple[ModelSpec, NumericModel, _Recorder[SqpStepResult]]


@pytest.fixture(scope="module")
def recorded() -> Recorded:
    """1.5 s of the VSA reference closed loop in mode sqp, K = 3, through the first step of
    the reference with the constraints active."""
    base, model = example("vsa_reaction_wheel")
    spec = _sqp(base, 3)
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 1.5)
    x0, u0 = initial_conditions(spec)
    recorder = _Recorder[SqpStepResult](SqpReferenceController(spec, model=model,
                                                               solver=TIGHT))
    simulate(spec, model, recorder, reference, x0, u0)
    return spec, model, recorder


def test_one_iteration_is_the_ltv_mode() -> None:
    base, model = example("vsa_reaction_wheel")
    spec = _sqp(base, 1)
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 0.6)
    x0, u0 = initial_conditions(spec)
    sqp = simulate(spec, model, SqpReferenceController(spec, model=model), reference, x0, u0)
    ltv = simulate(spec, model, LtvReferenceController(spec, model=model), reference, x0, u0)
    np.testing.assert_array_equal(sqp.u, ltv.u)


def test_every_iteration_qp_of_the_c_is_the_reference(
        recorded: Recorded, tmp_path: Path) -> None:
    """At every 5th recorded step, each iteration's QP (iteration 0 from the previous step's
    plan shifted, later ones along the previous iterate as it is): P, q, A, l, u of the C
    within 1e-10 of each array's scale."""
    spec, _, recorder = recorded
    layout = make_layout(spec)
    c = GeneratedController(generate(spec, tmp_path / spec.name).folder, tmp_path / "build")
    assert c.formulation.iterates
    compared = later = 0
    for x, preview, u_prev, plan, result in recorder.seen[::5]:
        for j, it in enumerate(result.iterates):
            c.reset(u_prev)
            if j == 0:
                c.set_plan(plan)
            else:
                c.set_plan(result.iterates[j - 1].plan, shift=False)
                later += 1
            ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
            np.testing.assert_allclose(c._ws("ubar", layout.n_du), it.points.u.reshape(-1),
                                       rtol=0, atol=1e-12)
            for name in ("P", "q", "A", "l", "u"):  # q judged against its terms Y'Q yf, Y'Q r
                terms = _q_terms(layout, it.prediction, preview) if name == "q" else ()
                err = _rel(getattr(ours, name), getattr(it.qp, name), *terms)
                assert err <= LTV_RTOL, (name, j, err)
            compared += 1
    assert later >= 10 and compared >= 30


def test_c_step_is_the_reference_step(recorded: Recorded,
                                      tmp_path: Path) -> None:
    """From the recorded state, previous input and plan, one C step (exact active set) gives
    the reference's input to 1e-6 of the bound and the same SQP iteration count."""
    spec, _, recorder = recorded
    c = GeneratedController(generate(spec, tmp_path / spec.name).folder, tmp_path / "build")
    counts = []
    for x, preview, u_prev, plan, result in recorder.seen[::7]:
        c.reset(u_prev)
        c.set_plan(plan)
        out = c.step(x, preview)
        assert out.status == "solved"
        np.testing.assert_allclose(out.u, result.u, rtol=0, atol=1e-6 * 3.1)
        assert c.sqp_iterations() == result.sqp_iterations
        counts.append(result.sqp_iterations)
    assert max(counts) == 3 and min(counts) < 3  # the bound binds, and the early stop acts


def test_converged_sqp_is_the_nmpc(recorded: Recorded) -> None:
    """At recorded states, the SQP run to convergence (30 iterations, change 1e-12) and IPOPT on
    the NMPC's NLP give the same first input: within 2e-3 of the current bound (3.1 A), the two
    integrators' difference over 10 ms steps (RK4 against the exponential Euler step; measured
    at most 2.5e-3 A); where one SQP iteration (LTV) is not already converged it is further
    away (measured 6.7e-3 and 1.5e-2 A)."""
    pytest.importorskip("casadi")
    from slmpcgen.tools.nmpc import NmpcController

    spec, model, recorder = recorded
    converged = _sqp(spec, 30, 1e-12)
    nmpc = NmpcController(converged)
    for x, preview, u_prev, _plan, _result in recorder.seen[20::40]:
        sqp = SqpReferenceController(converged, model=model, solver=TIGHT)
        sqp.reset(u_prev)
        ours = sqp.step(x, preview)
        assert ours.changes[-1] <= 1e-9, ours.changes
        one = SqpReferenceController(_sqp(spec, 1), model=model, solver=TIGHT)
        one.reset(u_prev)
        first = one.step(x, preview).u
        nmpc.reset(u_prev)
        theirs = nmpc.solve(x, preview)
        assert theirs.status == "solved"
        gap = np.abs(ours.u - theirs.u).max()
        print(f"\n|u_SQP - u_NMPC| = {gap:.2e}, |u_LTV - u_NMPC| = "
              f"{np.abs(first - theirs.u).max():.2e} A ({ours.sqp_iterations} iterations)")
        assert gap <= 2e-3 * 3.1
        if ours.sqp_iterations > 1:
            assert gap < np.abs(first - theirs.u).max()


def test_converged_sqp_with_the_nmpcs_integrator_is_the_nmpc(
        recorded: Recorded) -> None:
    """With mpc.integrator: rk4 and the NMPC's own RK4 (RK4_SUBSTEPS = 20 steps per sample),
    the converged SQP and IPOPT solve the same NLP: the same first input to 1e-6 of the bound
    (IPOPT's tolerance; measured at most 3e-9 A, against 2.5e-3 A with the exponential Euler
    step and 2.4e-6 A with one RK4 step per sample)."""
    pytest.importorskip("casadi")
    from slmpcgen.tools.casadi_model import RK4_SUBSTEPS
    from slmpcgen.tools.nmpc import NmpcController

    spec, model, recorder = recorded
    converged = _sqp(spec, 30, 1e-12)
    same = replace(converged, mpc=replace(converged.mpc, integrator="rk4",
                                          rk4_steps=RK4_SUBSTEPS))
    nmpc = NmpcController(converged)
    iterated = 0
    for x, preview, u_prev, _plan, _result in recorder.seen[20::40]:
        sqp = SqpReferenceController(same, model=model, solver=TIGHT)
        sqp.reset(u_prev)
        ours = sqp.step(x, preview)
        nmpc.reset(u_prev)
        theirs = nmpc.solve(x, preview)
        assert theirs.status == "solved"
        assert np.abs(ours.u - theirs.u).max() <= 1e-6 * 3.1
        iterated += ours.sqp_iterations > 1
    assert iterated >= 2  # points where one iteration is not the answer


def test_sqp_tracks_like_the_nmpc(tmp_path: Path) -> None:
    """The generated C, K = 2, on the 16 s reference: every step solved, psi RMSE <= 1.700 deg
    (the NMPC baseline: 1.6951; LTV 1.7484; measured 1.6980)."""
    base, model = example("vsa_reaction_wheel")
    spec = _sqp(base, 2)
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    c = GeneratedController(generate(spec, tmp_path / spec.name).folder, tmp_path / "build")
    loop = simulate(spec, model, c, reference, x0, u0)
    rmse = float(np.degrees(loop.metrics.rmse[0]))
    print(f"\nVSA psi RMSE, SQP K = 2 (C): {rmse:.4f} deg")
    assert loop.metrics.failures == 0
    assert rmse <= 1.700


def test_sqp_keys_and_their_mode(tmp_path: Path) -> None:
    text = (EXAMPLES / "cartpole.yaml").read_text()
    cases = {
        "  sqp_iterations: 3\n": "mpc.sqp_iterations: only with mode sqp (the mode is 'slmpc')",
        "  mode: sqp\n  sqp_iterations: 0\n": "mpc.sqp_iterations: expected an integer in "
                                              "[1, 50], got 0",
        "  mode: sqp\n  sqp_tolerance: -1\n": "mpc.sqp_tolerance: expected a positive number",
    }  # mode sqp in the sparse formulation (and osqp's refusal of it): tests/test_sparse_ltv.py
    for i, (extra, reason) in enumerate(cases.items()):
        path = tmp_path / f"m{i}" / "cartpole.yaml"
        path.parent.mkdir()
        path.write_text(text.replace("\nmpc:\n", "\nmpc:\n" + extra, 1))
        result = CliRunner().invoke(main, ["check", str(path)])
        assert result.exit_code != 0 and reason in result.output, result.output
    good = tmp_path / "good" / "cartpole.yaml"
    good.parent.mkdir()
    good.write_text(text.replace("\nmpc:\n", "\nmpc:\n  mode: sqp\n  sqp_iterations: 4\n", 1))
    built = CliRunner().invoke(main, ["build", str(good), "-o", str(tmp_path / "out")])
    assert built.exit_code == 0, built.output
    assert "#define CARTPOLE_SQP_ITERATIONS 4 " in (tmp_path / "out" / "cartpole.h").read_text()


def test_validate_checks_along_plan_builds(tmp_path: Path) -> None:
    """validate compares an ltv or sqp build with the LTV reference from the cold start a reset
    leaves: every stage passes for ltv; for sqp with K > 1 the solver stage (one QP) is skipped
    with the reason, so the report says NOT VALIDATED and exits 1."""
    from test_cost_terms import MODEL as COST_TERMS_MODEL
    from test_cost_terms import REFERENCE as COST_TERMS_REFERENCE

    for mode, extra, last in (
            ("ltv", "  mode: ltv\n", "all 10 checks passed"),
            ("sqp", "  mode: sqp\n  sqp_iterations: 3\n",
             "NOT VALIDATED: 2 of 10 checks skipped")):
        folder = tmp_path / mode
        folder.mkdir()
        path = folder / "dint.yaml"
        path.write_text(COST_TERMS_MODEL.format(stiffness=0.1).replace(
            "  input_weights:", extra + "  input_weights:"))
        (folder / "dint_reference.csv").write_text(COST_TERMS_REFERENCE)
        built = CliRunner().invoke(main, ["build", str(path), "-o", str(folder / "gen")])
        assert built.exit_code == 0, built.output
        checked = CliRunner().invoke(main, ["validate", str(path), "--points", "4",
                                            "--generated", str(folder / "gen")])
        assert last in checked.output, checked.output
        assert checked.exit_code == (0 if mode == "ltv" else 1)
        assert "qp              near        4" in checked.output and " FAIL " not in \
            checked.output
