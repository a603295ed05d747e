"""Backend ``osqp`` on the sparse formulation: OSQP's embedded code on the stacked stage-wise QP.

Independent references:
* the structure: the counts the workspace is sized by equal the patterns OSQP is generated
  from;
* the C's OSQP data (P, A, q, l, u) against the numpy stage-wise QP
  stacked by :func:`~slmpcgen.backends.osqp_sparse.stacked_data` (from the numpy reference's
  StageQP, not from the C's stage data), to 1e-10 relative as validate's qp stage;
* the C solution against the exact dual active-set solution of the condensed QP (the same
  minimizer as the stage-wise QP), within what OSQP's eps 1e-5 allows;
* the double inverted pendulum at N = 100 (condensed condition ~1e35) balanced by the C
  with every step solved;
* the folder builds with the strict flags (OSQP's files with their silencers) and regenerates
  byte for byte; ``validate`` runs every stage (the solver stage: OSQP's Python solver set up
  as the generated one, the same status and iterations).
"""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import osqp
import pytest
from click.testing import CliRunner

from slmpcgen.backends.osqp_sparse import stacked_data, structure
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.backends.registry import backend, kinds
from slmpcgen.cli import main
from slmpcgen.codegen.emit import folder_digest, generate
from slmpcgen.formulations.choice import with_backend
from slmpcgen.formulations.condensed import ReferenceController, csc_pattern
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.sparse import SparseReferenceController
from slmpcgen.formulations.stages import CondensedQP, StageQP
from slmpcgen.model.spec import ModelSpec, Scaling, load_spec
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate
from slmpcgen.tools.validate import format_report, validate_model
from tests.conftest import EXAMPLES, example
from tests.test_sparse_formulation import _points

#: eps_abs = eps_rel of the examples' solver sections (OSQP's stopping test).
EPS = 1.0e-5


def _sparse_osqp(name: str, scaled: bool = False) -> tuple[ModelSpec, object]:
    spec, model = example(name)
    spec = with_backend(spec, "osqp", "sparse")
    if scaled:  # mpc.scaling: the selections of the input bounds become the input scales
        spec = replace(spec, mpc=replace(spec.mpc, scaling=Scaling(
            tuple(1.0 + 0.5 * k for k in range(spec.nx)),
            tuple(2.0 + k for k in range(spec.nu)))))
    return spec, model


def _built(tmp_path_factory: pytest.TempPathFactory, name: str) -> GeneratedController:
    """The example ``name`` built with osqp on the sparse formulation, compiled."""
    spec, _ = _sparse_osqp(name)
    folder = tmp_path_factory.mktemp(f"{name}_osqp_sparse") / spec.name
    generate(spec, folder)
    return GeneratedController(folder, folder.parent / "build")


@pytest.fixture(scope="module")
def vsa(tmp_path_factory: pytest.TempPathFactory) -> GeneratedController:
    return _built(tmp_path_factory, "vsa_reaction_wheel")


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory: pytest.TempPathFactory) -> GeneratedController:
    return _built(tmp_path_factory, "double_pendulum")


def test_osqp_serves_both_kinds_and_the_condensed_stays_its_default(tmp_path: Path) -> None:
    """One name, two instances: the model file's formulation picks the one built."""
    assert kinds("osqp") == ("condensed", "sparse")
    assert backend("osqp").serves == "condensed"
    source = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    model = tmp_path / "cartpole.yaml"
    model.write_text(source + "\nsolver:\n  backend: osqp\n", encoding="utf-8")
    assert load_spec(model).mpc.formulation == "condensed"
    model.write_text(source.replace("  input_rate_weights: [1.0e-3]\n",
                                    "  input_rate_weights: [1.0e-3]\n  formulation: sparse\n")
                     + "\nsolver:\n  backend: osqp\n", encoding="utf-8")
    spec = load_spec(model)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "osqp")


def test_soft_constraints_and_equalities_are_accepted(tmp_path: Path) -> None:
    """Soft constraints (the slacks as stage states; its stacked pattern's counts are those of
    the pattern formed) and, unlike the interior-point method, equality rows ``lower ==
    upper``: OSQP solves both."""
    source = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    model = tmp_path / "cartpole.yaml"
    sparse = "  input_rate_weights: [1.0e-3]\n  formulation: sparse\n"
    soft = source.replace("  p: [-1.0, 1.0]",
                          "  p: {bounds: [-1.0, 1.0], soft: {linear: 10.0, quadratic: 1.0}}", 1)
    model.write_text(soft.replace("  input_rate_weights: [1.0e-3]\n", sparse)
                     + "\nsolver:\n  backend: osqp\n", encoding="utf-8")
    spec = load_spec(model)
    assert (spec.mpc.formulation, spec.solver.backend) == ("sparse", "osqp")
    layout = make_layout(spec, sizes_only=True)
    shape = structure(layout)
    assert layout.n_soft == 1 and (shape.nz, shape.nv) == (layout.stage_size,
                                                            layout.stage_inputs)
    assert (int(shape.p_pattern.sum()), int(shape.a_pattern.sum())) == (shape.p_nnz,
                                                                        shape.a_nnz)
    equality = source.replace("  p: [-1.0, 1.0]", "  p: [0.0, 0.0]", 1)
    model.write_text(equality.replace("  input_rate_weights: [1.0e-3]\n", sparse)
                     + "\nsolver:\n  backend: osqp\n", encoding="utf-8")
    assert load_spec(model).solver.backend == "osqp"


def test_cli_refuses_a_backend_of_the_other_kind() -> None:
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "cartpole.yaml"), "--backend",
                                       "active_set", "--formulation", "sparse"])
    assert result.exit_code == 2
    assert "--backend active_set solves the condensed QP, not the sparse one" in result.output


@pytest.mark.parametrize("name", ["vsa_reaction_wheel", "double_pendulum", "cartpole"])
def test_the_sizes_are_the_patterns_counts(name: str) -> None:
    """The workspace and the header are sized by counts computed without forming the
    patterns (the spec's size bound asks first): they equal the patterns OSQP is built from."""
    spec, model = _sparse_osqp(name)
    shape = structure(make_layout(spec, model))
    assert (int(shape.p_pattern.sum()), int(shape.a_pattern.sum())) == (shape.p_nnz,
                                                                        shape.a_nnz)


@pytest.mark.parametrize(("name", "scaled"), [("vsa_reaction_wheel", False),
                                              ("vsa_reaction_wheel", True),
                                              ("double_pendulum", False)])
def test_c_gives_osqp_the_numpy_stacked_qp(name: str, scaled: bool, tmp_path: Path,
                                           vsa: GeneratedController,
                                           pendulum: GeneratedController) -> None:
    """After a step, the C's P, A, q, l and u against the numpy reference's StageQP at the
    same point, stacked in Python: 1e-10 of each array's largest entry (validate's qp
    tolerance: the C and numpy round the linearization and the exponential differently), the
    absent bounds +-1e30 exactly; with mpc.scaling too (the selections are the input scales)."""
    spec, model = _sparse_osqp(name, scaled)
    if scaled:
        folder = tmp_path / spec.name
        generate(spec, folder)
        c = GeneratedController(folder, tmp_path / "build")
    else:
        c = vsa if name == "vsa_reaction_wheel" else pendulum
    shape = structure(make_layout(spec, model))
    reference = SparseReferenceController(spec, model=model)
    for x, u, preview in _points(spec, model, 3, seed=4):
        c.reset(u)
        c.step(x, preview)
        reference.reset(u)
        _, _, qp = reference.build_qp(x, preview)
        expected = stacked_data(shape, qp)
        ours = {"P_x": c._ws("P_x", shape.p_nnz), "A_x": c._ws("A_x", shape.a_nnz),
                "q": c._ws("q", shape.n_var), "l": c._ws("l", shape.n_con),
                "u": c._ws("u", shape.n_con)}
        wanted = {"P_x": expected.px, "A_x": expected.ax,
                  "q": expected.q, "l": expected.low, "u": expected.up}
        for key, value in wanted.items():
            absent = np.abs(value) >= 1e30
            np.testing.assert_array_equal(ours[key][absent], value[absent], err_msg=key)
            finite = value[~absent]
            error = np.abs(ours[key][~absent] - finite).max(initial=0.0)
            assert error <= 1e-10 * max(1.0, float(np.abs(finite).max(initial=0.0))), key


def _stacked_point(qp: StageQP, v: np.ndarray) -> np.ndarray:
    """``[v; z_1..z_N]`` with the stages rolled out through the dynamics."""
    z = qp.z0
    stages = []
    for i in range(qp.B.shape[0]):
        z = qp.A[i] @ z + qp.B[i] @ v[i] + qp.b[i]
        stages.append(z)
    return np.concatenate([v.reshape(-1), np.concatenate(stages)])


@pytest.mark.parametrize("name", ["vsa_reaction_wheel", "cartpole"])
def test_stacked_qp_has_the_exact_optimum(name: str) -> None:
    """The data the C gives OSQP (equal to :func:`stacked_data`, test above) is the condensed
    QP kept in stages: OSQP's Python solver on it at eps 1e-9 reaches the exact dual
    active-set optimum of the condensed QP to 1e-7 of the objective (measured: <= 5e-9)."""
    spec, model = _sparse_osqp(name)
    shape = structure(make_layout(spec, model))
    condensed = ReferenceController(spec, model=model)
    sparse = SparseReferenceController(spec, model=model)
    for x, u, preview in _points(spec, model, 2, seed=5):
        condensed.reset(u)
        *_, qp = condensed.build_qp(x, preview)
        exact = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        assert exact.status == QpStatus.OK
        sparse.reset(u)
        *_, stages = sparse.build_qp(x, preview)
        data = stacked_data(shape, stages)
        solver = osqp.OSQP()
        solver.setup(csc_pattern(shape.p_pattern, data.px), data.q,
                     csc_pattern(shape.a_pattern, data.ax), data.low, data.up, eps_abs=1e-9,
                     eps_rel=1e-9, max_iter=200_000, polishing=False, verbose=False)
        result = solver.solve(raise_error=False)
        assert result.info.status == "solved"
        du = result.x[:shape.horizon * shape.nu]

        def objective(d: np.ndarray, qp: CondensedQP = qp) -> float:
            return float(0.5 * d @ qp.P @ d + qp.q @ d)

        best = objective(exact.x)
        assert abs(objective(du) - best) <= 1e-7 * max(1.0, abs(best))


@pytest.mark.parametrize("name", ["vsa_reaction_wheel", "cartpole"])
def test_c_solution_is_the_exact_optimum_within_osqps_eps(name: str, tmp_path: Path,
                                                          vsa: GeneratedController) -> None:
    """The C's increments against the exact dual active-set solution of the condensed QP at
    the same point (the same minimizer), from a cold start. OSQP stops when its stationarity
    residual ``|P w + q + A'y|`` is below ``eps_d = eps_abs + eps_rel G``, G the largest entry
    of ``P w``, ``A'y`` or ``q``; on the stacked QP those are the stages' gradients (output
    weight x error: G ~ 1e2 on the VSA), so ``eps_d`` ~ 1e-3 and the objective may exceed the
    optimum by up to ``eps_d |w - w*|_1`` (convexity: ``f(w) - f* <= (w - w*)'(Pw + q)``, plus
    the multipliers times the row residuals, of order eps). That is the bound asserted, with
    w the C's increments rolled out through the dynamics, G taken at the optimum and a factor 2
    for G's value at w (measured gaps up to 0.05 absolute, 2.4 % relative on the VSA: far
    looser than the condensed OSQP's ~1e-5, whose gradient is the reduced one), and below it
    by as much where the rows are violated within eps (measured on the cart-pole); a
    ``warn_not_solved`` step (OSQP at max_iter, "solved inaccurate") gets 10 times it. The rows
    hold to eps times the largest bound per stage, accumulated over the N stages' dynamics
    residuals."""
    spec, model = _sparse_osqp(name)
    if name == "vsa_reaction_wheel":
        c = vsa
    else:
        folder = tmp_path / spec.name
        generate(spec, folder)
        c = GeneratedController(folder, tmp_path / "build")
    shape = structure(make_layout(spec, model))
    condensed = ReferenceController(spec, model=model)
    sparse = SparseReferenceController(spec, model=model)
    solved = 0
    for x, u, preview in _points(spec, model, 6, seed=5):
        condensed.reset(u)
        *_, qp = condensed.build_qp(x, preview)
        exact = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        assert exact.status == QpStatus.OK
        sparse.reset(u)
        *_, stages = sparse.build_qp(x, preview)
        c.reset(u)
        out = c.step(x, preview)
        assert out.status in ("solved", "warn_not_solved"), out.status
        solved += out.status == "solved"
        du = c._ws("du", c.n_var)
        data = stacked_data(shape, stages)
        P = np.zeros((shape.n_var, shape.n_var))
        P.T[shape.p_pattern.T] = data.px
        P = P + np.triu(P, 1).T
        w, best_w = (_stacked_point(stages, d.reshape(shape.horizon, shape.nu))
                     for d in (du, exact.x))
        gradient = float(np.abs(P @ best_w + data.q).max())
        size = max(gradient, float(np.abs(P @ best_w).max()), float(np.abs(data.q).max()))
        eps_d = EPS + EPS * 2 * size
        bound = eps_d * float(np.abs(w - best_w).sum()) * (1 if out.status == "solved" else 10)

        def objective(d: np.ndarray, qp: CondensedQP = qp) -> float:
            return float(0.5 * d @ qp.P @ d + qp.q @ d)

        best = objective(exact.x)
        gap = objective(du) - best
        assert abs(gap) <= bound + 1e-9 * abs(best), (gap, bound)  # below: rows violated
        rows = qp.A @ du
        violation = float(np.max(np.concatenate([qp.l - rows, rows - qp.u, [0.0]])))
        finite = np.abs(np.concatenate([qp.l, qp.u]))
        largest = float(finite[finite < 1e30].max(initial=1.0))
        assert violation <= shape.horizon * (EPS + EPS * largest), violation
    assert solved >= 3  # cold starts on drawn points: OSQP reaches max_iter on some


def test_pendulum_balances_with_every_step_solved(pendulum: GeneratedController) -> None:
    """The double inverted pendulum at N = 100 (condensed: condition ~1e35, every step fails)
    on its whole reference, the C with OSQP on the stage-wise QP: every step solved, the links
    within 20 degrees of upright, the cart tracked as by the ipm build (4.09 mm RMSE) to 5 %."""
    spec, model = _sparse_osqp("double_pendulum")
    reference = load_reference(EXAMPLES / "double_pendulum_reference.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    result = simulate(spec, model, pendulum, reference, x0, u0)
    assert result.metrics.failures == 0, result.metrics.status_counts
    assert np.max(np.abs(result.x[:, 1:3])) < np.radians(20.0)
    assert abs(result.metrics.rmse[0] - 4.09e-3) < 0.05 * 4.09e-3, result.metrics.rmse


def test_folder_builds_strictly_and_regenerates_byte_for_byte(tmp_path: Path) -> None:
    """Two generations give the same bytes (OSQP's time stamp stripped); ``make`` builds our
    files with -std=c99 -Wall -Wextra -pedantic -Werror and OSQP's with their silencers."""
    spec, _ = _sparse_osqp("cartpole")
    first, second = tmp_path / "a" / spec.name, tmp_path / "b" / spec.name
    generate(spec, first)
    generate(spec, second)
    assert folder_digest(first) == folder_digest(second)
    assert "#define CARTPOLE_OSQP_A_NNZ" in (first / "cartpole.h").read_text()
    subprocess.run(["make", "-s", "-C", str(first), "libcartpole.a", "example_main"],
                   check=True, capture_output=True)


@pytest.mark.parametrize("name", ["double_pendulum", "cartpole"])
def test_validate_checks_every_stage(name: str, tmp_path: Path) -> None:
    """``slmpcgen validate`` of a model file naming osqp and the sparse formulation: the qp
    stage on the stage data, the solver stage against OSQP's Python solver set up as the
    generated one (the same status and iterations, u_k to 1e-6)."""
    source = (EXAMPLES / f"{name}.yaml").read_text(encoding="utf-8")
    model = tmp_path / f"{name}.yaml"
    text = source.replace("\n  horizon:", "\n  formulation: sparse\n  horizon:", 1)
    if "\nsolver:" in text:
        text = text.replace("\nsolver:\n", "\nsolver:\n  backend: osqp\n", 1)
    else:
        text += "\nsolver:\n  backend: osqp\n"
    model.write_text(text, encoding="utf-8")
    assert load_spec(model).solver.backend == "osqp"
    report = validate_model(model, count=5)
    assert {c.stage for c in report.checks} == {"dynamics", "linearization", "discretization",
                                                 "qp", "solver"}
    assert report.passed, format_report(report)
    assert all(c.points >= 5 for c in report.checks), format_report(report)


def test_validate_command_takes_the_backend_and_the_formulation() -> None:
    """``slmpcgen validate --backend osqp --formulation sparse`` builds that combination (the
    report names the C step's statuses) and refuses either option with ``--generated``."""
    model = str(EXAMPLES / "cartpole.yaml")
    result = CliRunner().invoke(main, ["--quiet", "validate", model, "--backend", "osqp",
                                       "--formulation", "sparse", "--points", "2"])
    assert result.exit_code == 0, result.output
    assert "all 10 checks passed" in result.output
    refused = CliRunner().invoke(main, ["validate", model, "--generated", "somewhere",
                                        "--backend", "osqp"])
    assert refused.exit_code == 2
    assert "not with --generated" in refused.output
