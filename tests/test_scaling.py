"""``mpc.scaling`` (issue 14): the QP in scaled variables, the controller in physical units.

The independent references:
* the scaled QP is the unscaled one under the change of variables, entry by entry
  (``S P S``, ``S q``, the columns of ``A`` times ``S``, the input rows divided by their scale);
* its minimizer is the same point in physical units: the numpy references of every formulation
  and the exact C solvers give the same inputs with and without the key;
* validate: every stage of the scaled C against the scaled numpy reference;
* what it is for: a model whose inputs differ by four orders of magnitude (a feed in l/h and a
  heating power in kW, the rate weights 2e-5 and 5e-10 a user would write in physical units)
  has cond(P) 2.4e8 unscaled and 5.5e4 scaled, and its float32 controller follows the double
  one closer with the scaling.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_c_ltv import RTOL as LTV_RTOL
from test_c_ltv import _rel

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import LtvReferenceController, Plan, build_ltv_qp
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.sparse import SparseReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

MODEL = """\
name: heat
parameters:
  a: 0.5
  b: 2.0e-4
states: [h, T]
inputs: [F, Q]
dynamics:
  h: -a*h + 0.02*F
  T: -0.1*(T - 20) + b*Q - 0.01*F*(T - 20)/(1 + h)
outputs:
  h: h
  T: T
constraints:
  T: [null, 29.5]
input_bounds:
  F: [0, 100]
  Q: [-9000, 9000]
mpc:
  sample_time: 0.5
  horizon: 20
  output_weights: [1.0, 1.0]
  input_rate_weights: [2.0e-5, 5.0e-10]
{scaling}simulation:
  initial_state: [2.0, 25.0]
  initial_input: [50, 1500]
"""
SCALING = "  scaling: {F: 100, Q: 9000, h: 2, T: 30}\n"
REFERENCE = "t,h,T\n0,2.0,25.0\n2,2.5,30\n20,2.5,30\n"
#: OSQP at a tolerance where its answer is the QP's to ~1e-9 (the file's 1e-5 is not).
TIGHT = SolverSettings(max_iter=200_000, eps_abs=1e-11, eps_rel=1e-11)


def _specs(tmp_path: Path) -> tuple[ModelSpec, ModelSpec, NumericModel]:
    specs = []
    for name, scaling in (("plain", ""), ("scaled", SCALING)):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "heat.yaml").write_text(MODEL.format(scaling=scaling))
        (folder / "heat_reference.csv").write_text(REFERENCE)
        specs.append(load_spec(folder / "heat.yaml"))
    return specs[0], specs[1], NumericModel(build_symbolic(specs[0]))


def _points(spec: ModelSpec, count: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(9)
    n = spec.mpc.horizon
    out = []
    for _ in range(count):
        x = np.array([2.0, 25.0]) + rng.normal(size=2) * [0.3, 2.0]
        u = np.array([50.0, 1500.0]) + rng.normal(size=2) * [10.0, 800.0]
        preview = np.column_stack([2.5 + 0.1 * rng.normal(size=n), 28 + rng.normal(size=n)])
        out.append((x, u, preview))
    return out


def test_the_scaled_qp_is_the_change_of_variables(tmp_path: Path) -> None:
    plain, scaled, numeric = _specs(tmp_path)
    layout = make_layout(plain)
    s = np.tile([100.0, 9000.0], plain.mpc.horizon)
    rows = np.ones(layout.n_con)
    rows[layout.n_g_rows:] = s  # both inputs are bounded: one row each per step
    for x, u, preview in _points(plain, 3):
        qps = []
        for spec in (plain, scaled):
            controller = ReferenceController(spec, model=numeric)
            controller.reset(u)
            qps.append(controller.build_qp(x, preview)[-1])
        a, b = qps
        np.testing.assert_allclose(b.P, s[:, None] * a.P * s[None, :], rtol=1e-12)
        np.testing.assert_allclose(b.q, s * a.q, rtol=1e-12, atol=1e-14 * np.abs(b.q).max())
        np.testing.assert_allclose(b.A, a.A * s[None, :] / rows[:, None], rtol=1e-12)
        np.testing.assert_allclose(b.l, a.l / rows, rtol=1e-12)
        np.testing.assert_allclose(b.u, a.u / rows, rtol=1e-12)
        assert np.all(b.A[layout.n_g_rows:][layout.a_pattern()[layout.n_g_rows:]] == 1.0)
        assert np.linalg.cond(b.P) < 1e-2 * np.linalg.cond(a.P)


@pytest.mark.parametrize("reference", ["condensed", "ltv", "sparse"])
def test_same_inputs_with_and_without_scaling(tmp_path: Path, reference: str) -> None:
    """The numpy references: the first input of a step equal to 1e-7 of its range (measured
    1e-11 for the condensed, 2e-10 for the sparse)."""
    plain, scaled, numeric = _specs(tmp_path)
    for x, u, preview in _points(plain, 4):
        found = []
        for spec in (plain, scaled):
            controller: object
            if reference == "condensed":
                controller = ReferenceController(spec, solver=TIGHT, model=numeric)
            elif reference == "ltv":
                controller = LtvReferenceController(spec, model=numeric, solver=TIGHT)
            else:
                controller = SparseReferenceController(spec, model=numeric)
            controller.reset(u)
            step = controller.step(x, preview)
            assert step.status == "solved"
            found.append(step.u)
        np.testing.assert_allclose(found[1], found[0], rtol=0, atol=1e-7 * 9000)


@pytest.mark.parametrize(("backend", "tolerance"), [("active_set", 1e-9), ("ipm", 1e-9)])
def test_generated_c_same_closed_loop(tmp_path: Path, backend: str, tolerance: float) -> None:
    """The 20 s closed loop of the C, scaled and not, exact solvers: the same inputs, in units
    of each input's range (measured 3.5e-14 active set, 5e-15 ipm)."""
    plain, scaled, numeric = _specs(tmp_path)
    loops = []
    for spec in (plain, scaled):
        root = tmp_path / ("scaled" if spec is scaled else "plain") / backend
        folder = generate(spec, root / "heat", backend=backend).folder
        reference = load_reference(Path(spec.file).parent / "heat_reference.csv", spec, None)
        x0, u0 = initial_conditions(spec)
        loop = simulate(spec, numeric, GeneratedController(folder, root / "build"), reference,
                        x0, u0)
        assert loop.metrics.failures == 0
        loops.append(loop.u / [100.0, 9000.0])
    print(f"\n{backend}: scaled - plain, in units of the input ranges: "
          f"{np.abs(loops[1] - loops[0]).max():.2e}")
    np.testing.assert_allclose(loops[1], loops[0], rtol=0, atol=tolerance)
    assert np.abs(np.diff(loops[0], axis=0)).max() > 0.05  # the inputs move


@pytest.mark.parametrize(("backend", "precision", "mode"), [
    ("active_set", "double", "slmpc"), ("active_set", "float32", "slmpc"),
    ("osqp", "double", "slmpc"), ("ipm", "double", "slmpc")])
def test_scaled_c_validates(tmp_path: Path, backend: str, precision: str, mode: str) -> None:
    _, scaled, _ = _specs(tmp_path)
    folder = tmp_path / "gen"
    built = CliRunner().invoke(main, ["build", scaled.file, "-o", str(folder), "--backend",
                                      backend, "--precision", precision, "--mode", mode])
    assert built.exit_code == 0, built.output
    assert "heat_input_scale" in (folder / "heat_data.h").read_text()
    checked = CliRunner().invoke(main, ["validate", scaled.file, "--points", "5", "--generated",
                                        str(folder)])
    assert checked.exit_code == 0, checked.output
    assert "all 10 checks passed" in checked.output


def test_scaled_ltv_c_is_its_reference(tmp_path: Path) -> None:
    """Mode ltv: the C's scaled QP against build_ltv_qp's, cold and with a plan (validate sees
    the cold start only), to 1e-10 of each array's scale."""
    _, scaled, numeric = _specs(tmp_path)
    layout = make_layout(scaled)
    c = GeneratedController(generate(scaled, tmp_path / "ltv" / "heat", mode="ltv").folder,
                            tmp_path / "build")
    rng = np.random.default_rng(4)
    for k, (x, u, preview) in enumerate(_points(scaled, 4)):
        plan = None
        if k % 2:
            steps = rng.normal(size=(layout.horizon, 2)) * [1.0, 100.0]
            plan = Plan(u=np.clip(u + np.cumsum(steps, axis=0), layout.u_lower, layout.u_upper),
                        x_next=x + 0.01 * (1 + np.abs(x)) * rng.normal(size=x.size))
        qp = build_ltv_qp(layout, numeric, x, u, preview, plan)[-1]
        c.reset(u)
        c.set_plan(plan)
        ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
        for field in ("P", "q", "A", "l", "u"):
            assert _rel(getattr(ours, field), getattr(qp, field)) <= LTV_RTOL, field


def test_float32_follows_double_closer_when_scaled(tmp_path: Path) -> None:
    """cond(P) at the initial state 2.4e8 unscaled (above float's 1e7 warning), 5.5e4 scaled;
    over the closed loop the float32 C's inputs stay within 2.7e-5 of the double C's (in units
    of each input's range) when scaled, against 3.6e-4 unscaled (measured: 13x closer)."""
    plain, scaled, numeric = _specs(tmp_path)
    worst = {}
    for spec in (plain, scaled):
        reference = load_reference(Path(spec.file).parent / "heat_reference.csv", spec, None)
        x0, u0 = initial_conditions(spec)
        inputs = {}
        for real in ("double", "float"):
            root = tmp_path / ("scaled" if spec is scaled else "plain") / real
            folder = generate(spec, root / "heat", real=real).folder
            loop = simulate(spec, numeric, GeneratedController(folder, root / "build"),
                            reference, x0, u0)
            assert loop.metrics.failures == 0
            inputs[real] = loop.u / [100.0, 9000.0]
        worst[spec is scaled] = float(np.abs(inputs["float"] - inputs["double"]).max())
    print(f"\nfloat32 - double, in units of the input ranges: unscaled {worst[False]:.2e}, "
          f"scaled {worst[True]:.2e}")
    assert worst[True] < 0.25 * worst[False]
    check = CliRunner().invoke(main, ["check", plain.file])
    assert "cond(P)     2.4e+08" in check.output
    scaled_check = CliRunner().invoke(main, ["check", scaled.file])
    assert "scaling     the QP's variables h / 2, T / 30, F / 100, Q / 9000" in \
        scaled_check.output
    assert "cond(P)     5.5e+04" in scaled_check.output


@pytest.mark.parametrize(("entry", "reason"), [
    ("{F: 100, w: 2}", "mpc.scaling.w: 'w' is not a state or an input"),
    ("{F: 0}", "mpc.scaling.F: expected a positive number, got 0"),
    ("{F: 1.0e12}", "mpc.scaling.F: a scale factor must lie in [1e-09, 1e+09]"),
    ("[F, 100]", "mpc.scaling: expected a mapping"),
])
def test_bad_scaling_is_refused(tmp_path: Path, entry: str, reason: str) -> None:
    path = tmp_path / "heat.yaml"
    path.write_text(MODEL.format(scaling=f"  scaling: {entry}\n"))
    result = CliRunner().invoke(main, ["check", str(path)])
    assert result.exit_code != 0
    assert reason in result.output, result.output
    assert "Traceback" not in result.output


@pytest.mark.parametrize("backend", ["active_set", "osqp"])
def test_scaled_soft_constraint_validates(tmp_path: Path, backend: str) -> None:
    """The soft constraints' slacks keep their scale (1): validate passes a scaled build with
    the temperature limit soft (the slack columns and the soft upper rows of the QP)."""
    text = MODEL.format(scaling=SCALING).replace(
        "  T: [null, 29.5]\n", "  T: {bounds: [null, 29.5], soft: {linear: 100, quadratic: 1}}\n")
    path = tmp_path / "heat.yaml"
    path.write_text(text)
    (tmp_path / "heat_reference.csv").write_text(REFERENCE)
    spec = load_spec(path)
    assert spec.constraints[0].soft is not None and spec.mpc.scaling is not None
    folder = tmp_path / "gen"
    generate(spec, folder, backend=backend)
    checked = CliRunner().invoke(main, ["validate", str(path), "--points", "4", "--generated",
                                        str(folder)])
    assert checked.exit_code == 0, checked.output
    assert "all 10 checks passed" in checked.output
