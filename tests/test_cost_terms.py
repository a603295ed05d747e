"""``mpc.terminal_weights`` and ``mpc.input_weights`` (issue 14): the cost users write.

The independent references:
* the QP's cost is the objective written out: for random increments, the predicted outputs and
  inputs of the numpy prediction give the cost by direct summation (stage, terminal and input
  terms), and it must equal ``1/2 du'P du + q'du`` plus a constant (the quadratic identity), in
  both modes;
* the generated C against that numpy reference: ``validate`` at seeded points, both backends,
  both precisions, and closed loops of the LTV mode;
* the NMPC baseline (CasADi + IPOPT, its own transcription of the same cost) on a linear plant,
  where the NLP is the QP: the same first input.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.errors import ReferenceFileError
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import LtvReferenceController, build_ltv_qp
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

MODEL = """\
name: dint
parameters:
  m: 2.0
  c: 0.1
  k: {stiffness}
states: [x, v]
inputs: [f, g]
dynamics:
  x: v
  v: (f + 0.5*g - c*v)/m + k*sin(x)
outputs:
  x: x
  v: v
constraints:
  v: [-1, 1]
input_bounds:
  f: [-5, 5]
mpc:
  sample_time: 0.1
  horizon: 12
  output_weights: [10.0, 0.1]
  input_rate_weights: [0.01, 0.02]
  terminal_weights: [50.0, 2.0]
  input_weights: [0.5, 0.2]
simulation:
  initial_state: [0.5, 0]
  initial_input: [0, 0]
"""
REFERENCE = "t,x,v,f_ref,g_ref\n0,0.5,0,0,0\n0.5,1.5,0,0.2,-0.1\n4,1.5,0,0.2,-0.1\n"


def _model(tmp_path: Path, stiffness: float = 0.1) -> tuple[Path, ModelSpec, NumericModel]:
    path = tmp_path / "dint.yaml"
    path.write_text(MODEL.format(stiffness=stiffness))
    (tmp_path / "dint_reference.csv").write_text(REFERENCE)
    spec = load_spec(path)
    return path, spec, NumericModel(build_symbolic(spec))


def _written_cost(spec: ModelSpec, y: np.ndarray, u: np.ndarray, du: np.ndarray,
                  preview: np.ndarray) -> float:
    """The objective as the model file states it, summed term by term."""
    q = np.array(spec.mpc.output_weights)
    qt = np.array(spec.mpc.terminal_weights)
    r = np.array(spec.mpc.input_rate_weights)
    w = np.array(spec.mpc.input_weights)
    e = y - preview[:, :spec.ny]
    eu = u - preview[:, spec.ny:]
    return 0.5 * float(np.sum(q * e**2) + np.sum(qt * e[-1] ** 2) + np.sum(r * du**2)
                       + np.sum(w * eu**2))


@pytest.mark.parametrize("mode", ["slmpc", "ltv"])
def test_qp_is_the_written_cost(tmp_path: Path, mode: str) -> None:
    """J(du) - J(0) = 1/2 du'P du + q'du for random du (five draws, at a point away from rest
    with references that move): every term of the cost is in P and q, with its weight."""
    _, spec, numeric = _model(tmp_path)
    rng = np.random.default_rng(7)
    n, nu = spec.mpc.horizon, spec.nu
    x, u_prev = np.array([0.8, 0.3]), np.array([0.4, -0.2])
    preview = np.column_stack([1.5 + 0.1 * rng.normal(size=n), 0.1 * rng.normal(size=n),
                               0.2 + 0.1 * rng.normal(size=(n, nu))])
    if mode == "slmpc":
        controller = ReferenceController(spec, model=numeric)
        controller.reset(u_prev)
        _, _, pred, qp = controller.build_qp(x, preview)

        def outputs(du: np.ndarray) -> np.ndarray:
            return (pred.y_free + pred.Sy @ du.reshape(-1)).reshape(n, spec.ny)
    else:
        layout = LtvReferenceController(spec, model=numeric).layout
        *_, ltv, qp = build_ltv_qp(layout, numeric, x, u_prev, preview, None)

        def outputs(du: np.ndarray) -> np.ndarray:
            return ltv.y_free + np.einsum("ilop,lp->io", ltv.y_blocks, du)

    def cost(du: np.ndarray) -> float:
        return _written_cost(spec, outputs(du), u_prev + np.cumsum(du, axis=0), du, preview)

    base = cost(np.zeros((n, nu)))
    for _ in range(5):
        du = rng.normal(size=(n, nu))
        model = 0.5 * du.reshape(-1) @ qp.P @ du.reshape(-1) + qp.q @ du.reshape(-1)
        assert cost(du) - base == pytest.approx(model, rel=1e-11, abs=1e-11)


@pytest.mark.parametrize(("backend", "precision"), [
    ("active_set", "double"), ("active_set", "float32"), ("osqp", "double"),
    ("osqp", "float32")])
def test_generated_c_validates_with_both_terms(tmp_path: Path, backend: str,
                                               precision: str) -> None:
    path, _, _ = _model(tmp_path)
    folder = tmp_path / "gen"
    built = CliRunner().invoke(main, ["build", str(path), "-o", str(folder), "--backend",
                                      backend, "--precision", precision])
    assert built.exit_code == 0, built.output
    header = (folder / "dint.h").read_text()
    assert "#define DINT_NR 4 " in header
    assert " *     r[j * DINT_NR + 3] = g (input reference)\n" in header
    checked = CliRunner().invoke(main, ["validate", str(path), "--points", "4", "--generated",
                                        str(folder)])
    assert checked.exit_code == 0, checked.output
    assert "all 10 checks passed" in checked.output


@pytest.mark.parametrize("mode", ["slmpc", "ltv"])
def test_closed_loop_c_is_the_numpy_reference(tmp_path: Path, mode: str) -> None:
    """41 steps of the generated C (exact active set) against the numpy reference (OSQP at
    eps 1e-5): inputs within 1e-4 (measured 1.1e-5 on a one-input variant)."""
    _, spec, numeric = _model(tmp_path)
    reference = load_reference(tmp_path / "dint_reference.csv", spec, 4.0)
    x0, u0 = initial_conditions(spec)
    generate(spec, tmp_path / mode / "dint", mode=mode)  # type: ignore[arg-type]
    c = simulate(spec, numeric, GeneratedController(tmp_path / mode / "dint",
                                                    tmp_path / mode / "build"),
                 reference, x0, u0)
    ours = ReferenceController(spec, model=numeric) if mode == "slmpc" else \
        LtvReferenceController(spec, model=numeric)
    ref = simulate(spec, numeric, ours, reference, x0, u0)
    assert c.metrics.failures == 0 and ref.metrics.failures == 0
    np.testing.assert_allclose(c.u, ref.u, rtol=0, atol=1e-4)


def test_input_weights_need_input_reference_columns(tmp_path: Path) -> None:
    _, spec, _ = _model(tmp_path)
    missing = tmp_path / "ref.csv"
    missing.write_text("t,x,v,f_ref\n0,0,0,0\n1,0,0,0\n")
    with pytest.raises(ReferenceFileError, match=re.escape(
            "no column 'g_ref' for the reference of input 'g' (mpc.input_weights is set")):
        load_reference(missing, spec, None)


def test_nmpc_baseline_has_the_same_cost(tmp_path: Path) -> None:
    """On the linear plant (k = 0) the NMPC's NLP is the QP (no constraint active at this
    point): IPOPT's first increment equals the QP's unconstrained minimizer -P^-1 q to the
    NLP's integration and IPOPT tolerances (1e-5)."""
    pytest.importorskip("casadi")
    from slmpcgen.tools.nmpc import NmpcController

    _, spec, numeric = _model(tmp_path, stiffness=0.0)
    x, u_prev = np.array([0.8, 0.1]), np.array([0.4, -0.2])
    rng = np.random.default_rng(3)
    n = spec.mpc.horizon
    preview = np.column_stack([0.9 + 0.02 * rng.normal(size=n), 0.05 * rng.normal(size=n),
                               0.3 + 0.1 * rng.normal(size=(n, spec.nu))])
    controller = ReferenceController(spec, model=numeric)
    controller.reset(u_prev)
    _, _, _, qp = controller.build_qp(x, preview)
    du = -np.linalg.solve(qp.P, qp.q)
    assert np.all(np.abs(qp.A @ du) < np.maximum(np.abs(qp.l), np.abs(qp.u)))  # inactive
    nmpc = NmpcController(spec)
    nmpc.reset(u_prev)
    step = nmpc.solve(x, preview)
    np.testing.assert_allclose(step.du[0], du[:spec.nu], rtol=0, atol=1e-5)


def test_bench_replays_references_with_input_columns(tmp_path: Path) -> None:
    """bench records and replays rows of r with the input references (NR columns): the C
    agrees with the reference it replays."""
    path, _, _ = _model(tmp_path)
    result = CliRunner().invoke(main, ["bench", str(path), "--steps", "20", "--repeat", "1"])
    assert result.exit_code == 0, result.output
    assert "C status: solved 20" in result.output
    assert re.search(r"max \|u_C - u_ref\| / max\(1, \|u_ref\|\) = \S+ \(tolerance 1: pass\)",
                     result.output)
