"""``mpc.terminal: lqr`` (issue 14): the LQR cost-to-go as the terminal cost.

The independent references:
* on a linear plant the terminal cost is the exact cost of the steps beyond the horizon, so the
  horizon-N QP with it has the minimizer of a QP 200 steps longer without it (its first N
  increments), with the last references held; the references here cannot be held exactly
  (position and a nonzero speed), which the relative-value form must handle;
* the sparse formulation's terminal term against the condensed one's (the two QPs differ by a
  constant for every increment sequence);
* the generated C against the numpy reference: ``validate`` (every stage, both precisions, the
  condensed and the sparse backends) and, for mode ltv, the C's QP against ``build_ltv_qp``;
* the double inverted pendulum's closed loop: with the LQR terminal cost it balances at
  horizons where the stage cost alone lets it fall.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_c_ltv import RTOL as LTV_RTOL
from test_c_ltv import _rel
from test_cost_terms import MODEL as COST_TERMS_MODEL
from test_cost_terms import REFERENCE

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import Plan, build_ltv_qp
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.sparse import stage_qp
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

#: test_cost_terms.py's plant (two inputs, a speed limit, input weights), with the LQR terminal
#: cost instead of its terminal weights.
MODEL = COST_TERMS_MODEL.replace("  terminal_weights: [50.0, 2.0]\n", "  terminal: lqr\n")
assert "terminal: lqr" in MODEL


def _model(tmp_path: Path, stiffness: float = 0.1, text: str = MODEL
           ) -> tuple[Path, ModelSpec, NumericModel]:
    path = tmp_path / "dint.yaml"
    path.write_text(text.format(stiffness=stiffness))
    (tmp_path / "dint_reference.csv").write_text(REFERENCE)
    spec = load_spec(path)
    return path, spec, NumericModel(build_symbolic(spec))


def _point(spec: ModelSpec, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A state away from rest, a held input, and references that move and that no steady
    state meets (x near 1.5 with a speed reference of 0.1)."""
    rng = np.random.default_rng(seed)
    n, nu = spec.mpc.horizon, spec.nu
    preview = np.column_stack([1.5 + 0.1 * rng.normal(size=n), 0.1 + 0.05 * rng.normal(size=n),
                               0.2 + 0.1 * rng.normal(size=(n, nu))])
    return np.array([0.8, 0.3]) + 0.1 * rng.normal(size=2), np.array([0.4, -0.2]), preview


#: Steps beyond the horizon of the long QP: the LQR closed loop contracts by 0.887 per step,
#: so the truncation is ~0.887^200 ~ 4e-11 (measured: 2.8e-4 at 50 steps, 1.1e-6 at 100,
#: 1.8e-8 at 200, where the long QP's condition, 2e9, limits it).
EXTRA_STEPS = 200


@pytest.mark.parametrize("mode", ["slmpc", "ltv"])
def test_lqr_terminal_cost_is_the_rest_of_an_infinite_horizon(tmp_path: Path, mode: str
                                                              ) -> None:
    """On the linear plant (k = 0), the unconstrained minimizer of the horizon-12 QP with the
    terminal cost is the first 12 increments of the 212-step QP without it, whose references
    after step 12 hold the last row. 1e-6 of increments of size ~2 (measured 1.8e-8); without
    the terminal cost the two differ by more than 0.1."""
    _, spec, numeric = _model(tmp_path, stiffness=0.0)
    n, nu = spec.mpc.horizon, spec.nu
    long = replace(spec, mpc=replace(spec.mpc, terminal=None, horizon=n + EXTRA_STEPS))
    plain = replace(spec, mpc=replace(spec.mpc, terminal=None))
    def minimizer(s: ModelSpec, x: np.ndarray, u_prev: np.ndarray, rows: np.ndarray
                  ) -> np.ndarray:
        if mode == "slmpc":
            controller = ReferenceController(s, model=numeric)
            controller.reset(u_prev)
            qp = controller.build_qp(x, rows)[-1]
        else:
            layout = make_layout(s, numeric)
            qp = build_ltv_qp(layout, numeric, x, u_prev, rows, None)[-1]
        return -np.linalg.solve(qp.P, qp.q)[: n * nu]

    for seed in range(3):
        x, u_prev, preview = _point(spec, seed)
        held = np.vstack([preview, np.tile(preview[-1], (EXTRA_STEPS, 1))])
        infinite = minimizer(long, x, u_prev, held)
        ours = minimizer(spec, x, u_prev, preview)
        np.testing.assert_allclose(ours, infinite, rtol=0, atol=1e-6)
        assert np.max(np.abs(minimizer(plain, x, u_prev, preview) - infinite)) > 0.1


def test_the_design(tmp_path: Path) -> None:
    """Pi solves the Riccati equation of the augmented linearization at the initial state, the
    gain stabilizes it, and H = Pi - Q_z is what the QP adds on z_N (positive semidefinite: the
    steps after N cost at least nothing)."""
    from slmpcgen.formulations.condensed import discretize, linearize
    from slmpcgen.formulations.terminal import augmented, stage_hessian

    _, spec, numeric = _model(tmp_path)
    cost = make_layout(spec, numeric).terminal_cost
    assert cost is not None
    x0, u0 = initial_conditions(spec)
    lin = linearize(numeric, x0, u0)
    a, b, _ = augmented(discretize(lin, spec.mpc.sample_time))
    qz = stage_hessian(lin, np.asarray(spec.mpc.output_weights), spec.mpc.input_weights)
    r = np.diag(spec.mpc.input_rate_weights)
    pi = cost.riccati
    gain = np.linalg.solve(r + b.T @ pi @ b, b.T @ pi @ a)
    np.testing.assert_allclose(a.T @ pi @ a - a.T @ pi @ b @ gain + qz, pi, rtol=0,
                               atol=1e-9 * np.abs(pi).max())
    np.testing.assert_allclose(cost.gain, gain, rtol=1e-9, atol=1e-12)
    assert cost.radius == pytest.approx(np.abs(np.linalg.eigvals(a - b @ gain)).max())
    assert cost.radius < 1
    np.testing.assert_allclose(cost.hessian, pi - qz, rtol=0, atol=1e-12 * np.abs(pi).max())
    assert np.linalg.eigvalsh(cost.hessian).min() > -1e-9 * np.abs(pi).max()


def test_sparse_terminal_term_is_the_condensed_one(tmp_path: Path) -> None:
    """For random increments the sparse objective (states rolled out by its own dynamics) and
    the condensed objective differ by one constant (1e-9 of their scale): the terminal term
    is the same in both formulations."""
    _, spec, numeric = _model(tmp_path)
    rng = np.random.default_rng(5)
    n, nu = spec.mpc.horizon, spec.nu
    x, u_prev, preview = _point(spec, 11)
    condensed = ReferenceController(spec, model=numeric)
    condensed.reset(u_prev)
    lin, disc, _, qp = condensed.build_qp(x, preview)
    layout = make_layout(spec, numeric)
    stages = stage_qp(layout, lin, disc, x, u_prev, preview)
    gaps, scale = [], 0.0
    for _ in range(5):
        du = rng.normal(size=(n, nu))
        z = stages.z0
        sparse: float = 0.0
        for i in range(n):
            sparse += 0.5 * du[i] @ stages.R[i] @ du[i]
            z = stages.A[i] @ z + stages.B[i] @ du[i] + stages.b[i]
            sparse += 0.5 * z @ stages.Q[i + 1] @ z + stages.q[i + 1] @ z
        dense = 0.5 * du.reshape(-1) @ qp.P @ du.reshape(-1) + qp.q @ du.reshape(-1)
        gaps.append(sparse - dense)
        scale = max(scale, abs(float(sparse)), abs(float(dense)))
    assert max(gaps) - min(gaps) <= 1e-9 * scale
    assert np.abs(stages.Q[n] - stages.Q[n - 1]).max() > 1.0  # the term is there


@pytest.mark.parametrize(("backend", "precision"), [
    ("active_set", "double"), ("active_set", "float32"), ("osqp", "double"),
    ("ipm", "double")])
def test_generated_c_validates_with_the_terminal_cost(tmp_path: Path, backend: str,
                                                      precision: str) -> None:
    """Every stage of the C against numpy at seeded points (the nonlinear plant, so the step's
    linearization is not the design point's), the condensed and the sparse formulations."""
    path, _, _ = _model(tmp_path)
    folder = tmp_path / "gen"
    built = CliRunner().invoke(main, ["build", str(path), "-o", str(folder), "--backend",
                                      backend, "--precision", precision])
    assert built.exit_code == 0, built.output
    assert any("dint_terminal_gradient(ws, x" in f.read_text() for f in folder.glob("*.c"))
    checked = CliRunner().invoke(main, ["validate", str(path), "--points", "6", "--generated",
                                        str(folder)])
    assert checked.exit_code == 0, checked.output
    assert "all 10 checks passed" in checked.output


def test_generated_ltv_qp_has_the_terminal_term(tmp_path: Path) -> None:
    """Mode ltv: the C's QP (the term about the plan's last operating point) equals
    build_ltv_qp's, cold and with a plan, to 1e-10 of each array's scale."""
    _, spec, numeric = _model(tmp_path)
    layout = make_layout(spec, numeric)
    folder = generate(spec, tmp_path / "ltv" / "dint", mode="ltv").folder
    c = GeneratedController(folder, tmp_path / "build")
    rng = np.random.default_rng(3)
    n, nu = spec.mpc.horizon, spec.nu
    for k in range(4):
        x, u, preview = _point(spec, 20 + k)
        plan = None
        if k % 2:
            plan = Plan(u=np.clip(u + np.cumsum(0.05 * rng.normal(size=(n, nu)), axis=0),
                                  np.asarray(layout.u_lower), np.asarray(layout.u_upper)),
                        x_next=x + 0.01 * (1 + np.abs(x)) * rng.normal(size=x.size))
        qp = build_ltv_qp(layout, numeric, x, u, preview, plan)[-1]
        c.reset(u)
        c.set_plan(plan)
        ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
        for field in ("P", "q"):
            assert _rel(getattr(ours, field), getattr(qp, field)) <= LTV_RTOL, field
        without = build_ltv_qp(make_layout(replace(spec, mpc=replace(spec.mpc, terminal=None))),
                               numeric, x, u, preview, plan)[-1]
        assert np.abs(without.q - qp.q).max() > 1e-3 * np.abs(qp.q).max()


def _pendulum(tmp_path: Path, horizon: int, terminal: bool) -> tuple[ModelSpec, NumericModel]:
    text = (EXAMPLES / "double_pendulum.yaml").read_text()
    text = text.replace("  horizon: 100 ", f"  horizon: {horizon} ")
    if terminal:
        text = text.replace("  input_rate_weights: [0.1]\n",
                            "  input_rate_weights: [0.1]\n  terminal: lqr\n")
    path = tmp_path / f"double_pendulum_{horizon}_{int(terminal)}" / "double_pendulum.yaml"
    path.parent.mkdir()
    path.write_text(text)
    spec = load_spec(path)
    assert spec.mpc.horizon == horizon and (spec.mpc.terminal is not None) == terminal
    return spec, NumericModel(build_symbolic(spec))


@pytest.mark.parametrize("horizon", [15, 25])
def test_the_double_pendulum_balances_with_a_short_horizon(tmp_path: Path, horizon: int
                                                           ) -> None:
    """The generated C (auto formulation: sparse, the ipm backend) on the 10 s two-step task,
    the stage weights unchanged: with the LQR terminal cost it balances and tracks at N = 15
    and N = 25 (every step solved, the cart within its track, the links within 10 deg, x RMSE
    below 0.15 m at 15 and 0.03 m at 25; numpy reference measured 0.106 and 0.0205 m). Without
    it the pendulum falls at N = 15 and tracks worse at N = 25 (0.048 m)."""
    reference_csv = EXAMPLES / "double_pendulum_reference.csv"
    results = {}
    for terminal in (True, False):
        spec, numeric = _pendulum(tmp_path, horizon, terminal)
        reference = load_reference(reference_csv, spec, None)
        x0, u0 = initial_conditions(spec)
        root = tmp_path / f"c_{horizon}_{int(terminal)}"
        folder = generate(spec, root / "double_pendulum").folder
        loop = simulate(spec, numeric, GeneratedController(folder, root / "build"), reference,
                        x0, u0)
        rmse = float(np.sqrt(np.mean((loop.x[:, 0] - loop.r[:, 0]) ** 2)))
        results[terminal] = (loop, rmse)
    loop, rmse = results[True]
    assert loop.metrics.failures == 0
    assert np.abs(loop.x[:, 0]).max() <= 1.0 + 1e-6
    assert np.degrees(np.abs(loop.x[:, 1:3])).max() < 10.0
    assert rmse < (0.15 if horizon == 15 else 0.03)
    fallen, fallen_rmse = results[False]
    if horizon == 15:
        assert np.degrees(np.abs(fallen.x[:, 1:3])).max() > 90.0 or fallen_rmse > 1.0
    else:
        assert fallen_rmse > 1.5 * rmse


def test_refusals(tmp_path: Path) -> None:
    """An unknown terminal cost, one with runtime weights, and a model whose linearization has
    an unstable mode the input cannot move: one line naming mpc.terminal, no traceback."""
    cases = {
        "unknown": MODEL.replace("terminal: lqr", "terminal: lqr_in_c"),
        "runtime": MODEL + "codegen:\n  runtime: [weights]\n",
        "unstabilizable": MODEL.replace("  x: v\n  v:", "  x: x\n  v:").replace(
            "(f + 0.5*g - c*v)/m + k*sin(x)", "(f + 0.5*g - c*v)/m"),
    }
    reasons = {"unknown": "unknown terminal cost 'lqr_in_c'",
               "runtime": "cannot follow weights set at run time",
               "unstabilizable": "no stabilizing solution"}
    for name, text in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        path = folder / "dint.yaml"
        path.write_text(text.format(stiffness=0.0))
        result = CliRunner().invoke(main, ["check", str(path)])
        assert result.exit_code != 0, (name, result.output)
        assert "mpc.terminal" in result.output and reasons[name] in result.output, result.output
        assert "Traceback" not in result.output


def test_nmpc_baseline_has_the_terminal_cost(tmp_path: Path) -> None:
    """compare stays fair: on the linear plant (k = 0) the NMPC's NLP with the terminal term is
    the QP, so IPOPT's first increment is the QP's unconstrained minimizer (no row active at
    this point) to the NLP's integration and IPOPT tolerances (1e-5); without the term in the
    NLP it would differ by more than 0.01."""
    pytest.importorskip("casadi")
    from slmpcgen.tools.nmpc import NmpcController

    _, spec, numeric = _model(tmp_path, stiffness=0.0)
    x, u_prev = np.array([0.8, 0.1]), np.array([0.4, -0.2])
    n = spec.mpc.horizon
    rng = np.random.default_rng(3)
    preview = np.column_stack([0.9 + 0.02 * rng.normal(size=n), 0.05 * rng.normal(size=n),
                               0.3 + 0.1 * rng.normal(size=(n, spec.nu))])
    du = {}
    for name, s in (("with", spec), ("without", replace(spec, mpc=replace(spec.mpc,
                                                                            terminal=None)))):
        controller = ReferenceController(s, model=numeric)
        controller.reset(u_prev)
        qp = controller.build_qp(x, preview)[-1]
        du[name] = -np.linalg.solve(qp.P, qp.q)
        assert np.all(np.abs(qp.A @ du[name]) < np.maximum(np.abs(qp.l), np.abs(qp.u)))
    nmpc = NmpcController(spec)
    nmpc.reset(u_prev)
    step = nmpc.solve(x, preview)
    np.testing.assert_allclose(step.du[0], du["with"][:spec.nu], rtol=0, atol=1e-5)
    assert np.abs(du["with"][:spec.nu] - du["without"][:spec.nu]).max() > 0.01
