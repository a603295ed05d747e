"""Issue 11, section 4: what validate and its pytest plugin may call a pass.

* a skipped check is not a pass (report, last line, exit status);
* the float32 solver stage is a real check;
* the plugin judges a float32 model at the float tolerances and checks a given folder
  (``--slmpcgen-generated``), refusing a stale one;
* the qp stage reads the C's own constraint matrix (a wrong sign in the C's operator fails it,
  naming the entry);
* the solver stage runs on QPs HiGHS certifies feasible, and an err_* of the C step there
  fails it.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, cartpole_project, example

from slmpcgen.backends.active_set import ActiveSetBackend
from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.native.loader import GeneratedController, StepOutput
from slmpcgen.tools import validate
from slmpcgen.tools.validate import (
    TOLERANCES_FLOAT,
    Subject,
    check_qp,
    check_solver,
    feasibility_margin,
    run_check,
    sample_points,
    solvers,
)

pytest_plugins = ["pytester"]

CARTPOLE = EXAMPLES / "cartpole.yaml"


def _float_cartpole(folder: Path) -> Path:
    text = CARTPOLE.read_text()
    assert "\ncodegen:" not in text
    model = folder / "cartpole.yaml"
    model.write_text(text + "\ncodegen: {precision: float32}\n")
    return model


# --------------------------------------------------------------------------- skipped


def test_cli_exits_1_when_a_check_is_skipped(monkeypatch: pytest.MonkeyPatch) -> None:
    """A backend without a reference solver: its solver stage is skipped, never passed."""
    monkeypatch.setattr(ActiveSetBackend, "reference_solver", lambda *args: None)
    monkeypatch.setattr(solvers, "_REFERENCES", {})  # none cached for this library yet
    result = CliRunner().invoke(main, ["validate", str(CARTPOLE), "--points", "2"])
    assert result.exit_code == 1, result.output
    last = result.output.rstrip().splitlines()[-1]
    assert last.startswith("NOT VALIDATED: 2 of 10 checks skipped"), last
    assert "all" not in last and "passed" in last  # "the other 8 passed", never "all passed"


# --------------------------------------------------------------------------- float32


def test_float_solver_stage_is_checked(tmp_path: Path) -> None:
    spec = validate.load_spec(_float_cartpole(tmp_path))
    folder = generate(spec, tmp_path / spec.name).folder
    subject = Subject(spec, GeneratedController(folder, tmp_path / "build"))
    assert subject.real == "float"
    for point_class in ("box", "near"):
        check = run_check(subject, "solver", point_class, 5)
        assert not check.skipped and check.passed, check
        assert check.points == 5 and check.statuses == ("solved",) * 5, check
        assert check.tolerance == TOLERANCES_FLOAT["solver"].value
        assert 0.0 < check.max_rel <= check.tolerance  # float, not bitwise
    # a tolerance far below float's rounding fails it: it is compared
    assert not run_check(subject, "solver", "near", 3, tolerance=1e-6).passed


# --------------------------------------------------------------------------- the plugin


@pytest.fixture
def project(pytester: pytest.Pytester) -> pytest.Pytester:
    return cartpole_project(pytester)


def test_plugin_judges_a_float32_model_at_float_tolerances(project: pytest.Pytester) -> None:
    _float_cartpole(project.path / "examples")
    result = project.runpytest("--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-points", "3")
    result.assert_outcomes(passed=10)


def test_plugin_checks_the_given_folder_and_refuses_a_stale_one(
        project: pytest.Pytester) -> None:
    model = project.path / "examples" / "cartpole.yaml"
    out = project.path / "out"
    assert CliRunner().invoke(main, ["build", str(model), "-o", str(out)]).exit_code == 0
    args = ["--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-generated", "out",
            "--slmpcgen-points", "2"]
    project.runpytest(*args).assert_outcomes(passed=10)
    model.write_text(model.read_text().replace("m_c: 1.0 ", "m_c: 1.5 "))
    result = project.runpytest(*args)
    result.assert_outcomes(failed=10)
    result.stdout.fnmatch_lines(["*STALE: out is stale: *regenerate with slmpcgen build*"])
    # another model's folder
    sea = project.path / "examples" / "sea_arm.yaml"
    shutil.copyfile(EXAMPLES / "sea_arm.yaml", sea)
    result = project.runpytest("--slmpcgen", "examples/sea_arm.yaml", "--slmpcgen-generated",
                               "out", "-k", "dynamics")
    result.assert_outcomes(failed=2, deselected=8)
    result.stdout.fnmatch_lines(["*WRONG FOLDER: out holds the controller of another model*"])


def test_plugin_generated_needs_one_folder_per_model(project: pytest.Pytester) -> None:
    result = project.runpytest("--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-generated",
                               "a", "--slmpcgen-generated", "b")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--slmpcgen-generated: 2 folders for 1 --slmpcgen models*"])


# --------------------------------------------------------------------------- the C's A


def _subject(folder: Path, build: Path) -> Subject:
    spec, model = example("cartpole")
    return Subject(spec, GeneratedController(folder, build), model)


@pytest.mark.parametrize(("function", "old", "new", "entry"), [
    # an input row of the row function: a[l * NU + b] = 1
    ("cartpole_row", "a[l * CARTPOLE_NU + b] = 1;", "a[l * CARTPOLE_NU + b] = -1;", "A["),
    # the running sums of the product
    ("cartpole_product", "sum += x[i * CARTPOLE_NU + b];", "sum -= x[i * CARTPOLE_NU + b];",
     "A_product["),
])
def test_qp_stage_fails_on_a_wrong_active_set_operator(
        tmp_path: Path, function: str, old: str, new: str, entry: str) -> None:
    spec, model = example("cartpole")
    folder = generate(spec, tmp_path / spec.name, backend="active_set").folder
    solver_c = folder / "cartpole_solver.c"
    text = solver_c.read_text()
    start = text.index(f"static void {function}(")
    assert text.count(old, start) >= 1
    solver_c.write_text(text[:start] + text[start:].replace(old, new, 1))
    check = check_qp(_subject(folder, tmp_path / "build"), sample_points(spec, model, 3, 0,
                                                                         "near"))
    assert not check.passed, check
    assert check.worst_entry.startswith(entry), check.worst_entry
    assert re.search(r"\(F@k\+\d+\)", check.worst_entry), check.worst_entry  # an input row


def test_qp_stage_fails_on_a_wrong_osqp_a_x(tmp_path: Path) -> None:
    spec, model = example("cartpole")
    folder = generate(spec, tmp_path / spec.name, backend="osqp").folder
    solver_c = folder / "cartpole_solver.c"
    text = solver_c.read_text()
    old = "ws->A_x[idx++] = 1;"
    assert text.count(old) == 1
    solver_c.write_text(text.replace(old, "ws->A_x[idx++] = -1;"))
    check = check_qp(_subject(folder, tmp_path / "build"), sample_points(spec, model, 2, 0,
                                                                         "near"))
    assert not check.passed and check.worst_entry.startswith("A["), check


# --------------------------------------------------------------------------- feasible points


@pytest.fixture(scope="module")
def sea_arm(tmp_path_factory: pytest.TempPathFactory) -> Subject:
    spec, model = example("sea_arm")
    folder = tmp_path_factory.mktemp("sea") / spec.name
    generate(spec, folder)
    return Subject(spec, GeneratedController(folder, folder.parent / "build"), model)


def test_solver_stage_runs_on_feasible_qps(sea_arm: Subject) -> None:
    """sea_arm's box points are all infeasible QPs (measured: 20 of 20 at seed 0): the stage
    pulls them towards x0 until HiGHS certifies their QP feasible, and the C solves each."""
    spec, model = sea_arm.spec, sea_arm.model
    first = sample_points(spec, model, 1, 0, "box")[0]
    assert feasibility_margin(validate._c_qp(sea_arm, first)) < 0  # infeasible as drawn
    check = run_check(sea_arm, "solver", "box", 3)
    assert check.passed, check
    assert check.points == 3 and check.statuses == ("solved",) * 3, check
    assert check.pulled > 0 and check.drawn >= 3


def test_an_error_of_the_c_step_on_a_feasible_qp_fails(sea_arm: Subject,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    real_step = sea_arm.c.step

    def failing(x: np.ndarray, preview: np.ndarray) -> StepOutput:
        out = real_step(x, preview)
        return StepOutput(sea_arm.c.u_prev, "err_solver", -4, out.iterations, out.slack)

    monkeypatch.setattr(sea_arm.c, "step", failing)
    check = check_solver(sea_arm, sample_points(sea_arm.spec, sea_arm.model, 2, 0, "near"))
    assert check.failed and check.statuses == ("err_solver",) * 2, check
    assert "returned err_solver on a QP HiGHS certifies feasible" in check.problems[0]
