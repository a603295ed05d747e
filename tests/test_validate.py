"""`slmpcgen validate` and the pytest plugin: a user validates their own generated controller."""

from __future__ import annotations

import importlib.metadata
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result
from conftest import EXAMPLES, ROOT, cartpole_project, example

from slmpcgen.backends.active_set import ActiveSetBackend
from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions
from slmpcgen.tools.validate import (
    POINT_CLASSES,
    STAGES,
    TOLERANCES,
    Report,
    StageCheck,
    Subject,
    ValidationUsageError,
    check_solver,
    format_report,
    model_box,
    parse_tolerances,
    sample_points,
    solvers,
    tolerances,
)

pytest_plugins = ["pytester"]

CARTPOLE = str(EXAMPLES / "cartpole.yaml")


def validate(*args: str) -> Result:
    return CliRunner().invoke(main, ["validate", *args])


def rows(output: str) -> dict[tuple[str, str], str]:
    """The table's rows by (stage, class)."""
    found = {}
    for line in output.splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] in STAGES and words[1] in POINT_CLASSES:
            found[words[0], words[1]] = line
    return found


# --------------------------------------------------------------------------- the command


def test_cli_passes_on_an_example() -> None:
    result = validate(CARTPOLE, "--points", "8")
    assert result.exit_code == 0, result.output
    table = rows(result.output)
    assert list(table) == [(s, c) for s in STAGES for c in POINT_CLASSES]
    for line in table.values():
        words = line.split()
        assert words[2] == "8" and words[6] == "pass", line
        assert float(words[4]) <= float(words[5]), line  # worst rel <= tolerance
    assert "built into a temporary folder" in result.output
    assert result.output.rstrip().endswith("all 10 checks passed")


def test_cli_validates_the_committed_folder() -> None:
    """generated/vsa_reaction_wheel matches its model file (its stamp is the file's sha256)."""
    result = validate(str(EXAMPLES / "vsa_reaction_wheel.yaml"), "--points", "4",
                      "--generated", str(ROOT / "generated" / "vsa_reaction_wheel"))
    assert result.exit_code == 0, result.output
    assert "its manifest names the model file's sha256" in result.output


def test_tolerance_override_fails_the_stage_it_names() -> None:
    result = validate(CARTPOLE, "--points", "4", "--tol", "qp=1e-16", "--tol", "solver=0.5")
    assert result.exit_code == 1, result.output
    table = rows(result.output)
    for (stage, _), line in table.items():
        assert ("FAIL" in line) == (stage == "qp"), line
    assert re.search(r"qp +box +4 .* 1e-16  FAIL +point \d+, \w+\[", table["qp", "box"])
    assert "tolerances changed: qp=1e-16, solver=0.5" in result.output
    assert "FAILED: 2 of 10 checks: qp (box), qp (near)" in result.output


def _broken_copy(tmp_path: Path) -> Path:
    """A cartpole folder whose pole gravity term m_p g l = 0.4905 is off by 1e-9 relative."""
    spec, _ = example("cartpole")
    folder = tmp_path / "cartpole"
    generate(spec, folder)
    model_c = folder / "cartpole_model.c"
    text = model_c.read_text()
    assert text.count("0.49050000000000005*") >= 1
    model_c.write_text(text.replace("0.49050000000000005*", "0.49050000049050005*", 1))
    return folder


def test_broken_folder_fails_naming_the_stage_and_the_entry(tmp_path: Path) -> None:
    folder = _broken_copy(tmp_path)
    result = validate(CARTPOLE, "--points", "6", "--generated", str(folder))
    assert result.exit_code == 1, result.output
    table = rows(result.output)
    # the constant sits in f, the right-hand side of d/dt dtheta (before the mass matrix)
    assert re.search(r"FAIL +point \d+, xdot\[(dp|dtheta)\]", table["dynamics", "box"]), \
        result.output
    assert "FAIL" in table["dynamics", "near"]
    assert "FAILED:" in result.output and "dynamics (box)" in result.output
    # its Jacobian is printed separately and was not touched: A_c is still right
    assert "A_c[" not in table["linearization", "box"]


def test_stale_folder_is_reported(tmp_path: Path) -> None:
    model = tmp_path / "cartpole.yaml"
    shutil.copyfile(CARTPOLE, model)
    out = tmp_path / "out"
    assert CliRunner().invoke(main, ["build", str(model), "-o", str(out)]).exit_code == 0
    assert validate(str(model), "--points", "2", "--generated", str(out)).exit_code == 0
    model.write_text(model.read_text().replace("m_c: 1.0 ", "m_c: 1.5 "))
    result = validate(str(model), "--points", "2", "--generated", str(out))
    assert result.exit_code == 1, result.output
    assert f"STALE: {out} is stale:" in result.output
    assert f"{model} has sha256" in result.output and "regenerate with slmpcgen build" in \
        result.output
    assert not rows(result.output)  # nothing compared with a model it was not built from


def test_folder_of_another_model_is_reported(tmp_path: Path) -> None:
    spec, _ = example("cartpole")
    generate(spec, tmp_path / "cartpole")
    result = validate(str(EXAMPLES / "sea_arm.yaml"), "--generated",
                      str(tmp_path / "cartpole"))
    assert result.exit_code == 1, result.output
    assert "WRONG FOLDER: " in result.output
    assert "holds the controller of another model (cartpole), not that of sea_arm" in \
        result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--tol", "qp"], "--tol 'qp': expected STAGE=VALUE"),
    (["--tol", "model=1e-9"], "--tol 'model=1e-9': unknown stage 'model' (stages: dynamics"),
    (["--tol", "qp=small"], "--tol 'qp=small': 'small' is not a number"),
    (["--tol", "qp=-1"], "--tol 'qp=-1': a tolerance is a finite non-negative number"),
    (["--points", "0"], "--points must be at least 1, got 0"),
    (["--generated", "/nonexistent/folder"], "/nonexistent/folder: no such folder"),
])
def test_bad_usage_is_one_line_exit_2(args: list[str], message: str) -> None:
    result = validate(CARTPOLE, *args)
    assert result.exit_code == 2, result.output
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: "), result.stderr
    assert message in result.stderr


def test_missing_model_and_empty_folder_are_one_line_exit_2(tmp_path: Path) -> None:
    result = validate(str(tmp_path / "nope.yaml"))
    assert result.exit_code == 2
    assert result.stderr == f"error: {tmp_path / 'nope.yaml'}: cannot read file " \
        "(No such file or directory)\n"
    result = validate(CARTPOLE, "--generated", str(tmp_path))
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1
    assert "not a folder written by slmpcgen build" in result.stderr


# --------------------------------------------------------------------------- the pieces


def test_tolerances_parse_and_override() -> None:
    assert parse_tolerances(["qp=1e-9", " solver = 2e-6"]) == {"qp": 1e-9, "solver": 2e-6}
    values = tolerances({"qp": 1e-9})
    assert values == {**{s: t.value for s, t in TOLERANCES.items()}, "qp": 1e-9}
    assert all(TOLERANCES[s].reason for s in STAGES)
    with pytest.raises(ValidationUsageError, match="unknown stage"):
        tolerances({"nope": 1.0})
    with pytest.raises(ValidationUsageError, match="finite"):
        parse_tolerances(["qp=inf"])


def test_points_follow_the_documented_rule() -> None:
    spec, model = example("cartpole")  # states p, theta, dp, dtheta; p and dp in [-1, 1]
    box = model_box(spec)
    assert box.x_lower.tolist() == [-1.0, -0.6, -1.0, -0.6]
    assert box.x_upper.tolist() == [1.0, 0.6, 1.0, 0.6]
    assert (box.u_lower.tolist(), box.u_upper.tolist()) == ([-10.0], [10.0])
    points = sample_points(spec, model, 50, 3, "box")
    xs = np.array([p.x for p in points])
    assert np.all(xs >= box.x_lower) and np.all(xs <= box.x_upper)
    assert np.ptp(xs[:, 0]) > 1.5  # the whole track, not a neighbourhood of x0
    # point i does not depend on how many are drawn; the classes are separate streams
    assert np.array_equal(sample_points(spec, model, 5, 3, "box")[4].x, points[4].x)
    near = sample_points(spec, model, 50, 3, "near")
    x0, _ = initial_conditions(spec)
    assert max(np.max(np.abs(p.x - x0)) for p in near) <= 0.02 * 1.0 + 1e-15
    assert all(p.preview.shape == (spec.mpc.horizon, spec.ny) for p in near)
    assert not np.array_equal(near[0].x - x0, 0.02 * (points[0].x - x0))


def test_vsa_box_uses_the_state_bounds() -> None:
    spec, _ = example("vsa_reaction_wheel")
    box = model_box(spec)
    x0, _ = initial_conditions(spec)
    i = spec.states.index("dzeta")  # constraints: dzeta [-260, 260]
    assert (box.x_lower[i], box.x_upper[i]) == (-260.0, 260.0)
    j = spec.states.index("psi")  # no bound: x0 +- (0.6 + 0.2 |x0|)
    assert box.x_upper[j] - x0[j] == pytest.approx(0.6 + 0.2 * abs(x0[j]))


@pytest.fixture(scope="module")
def active_set_cartpole(tmp_path_factory: pytest.TempPathFactory) -> Subject:
    spec, model = example("cartpole")
    folder = tmp_path_factory.mktemp("active_set") / spec.name
    generate(spec, folder, backend="active_set")
    return Subject(spec, GeneratedController(folder, folder.parent / "build"), model)


def test_solver_stage_of_the_active_set_backend(active_set_cartpole: Subject) -> None:
    """Against the numpy twin of the C solver, given the C's QP."""
    assert active_set_cartpole.c.backend == "active_set"
    spec, model = example("cartpole")
    for point_class in POINT_CLASSES:
        check = check_solver(active_set_cartpole,
                             sample_points(spec, model, 10, 0, point_class))
        assert check.passed and check.points == 10 and not check.skipped, check


def test_solver_stage_is_skipped_for_a_backend_without_a_reference(
        active_set_cartpole: Subject, monkeypatch: pytest.MonkeyPatch) -> None:
    spec, model = example("cartpole")
    monkeypatch.setattr(ActiveSetBackend, "reference_solver", lambda *args: None)
    monkeypatch.setattr(solvers, "_REFERENCES", {})  # none cached for this library yet
    check = check_solver(active_set_cartpole, sample_points(spec, model, 3, 0, "near"))
    assert not check.passed and not check.failed and check.result == "skip"
    assert check.points == 0
    assert check.skipped == "the 'active_set' backend has no reference solver"


def test_report_shows_a_skipped_check() -> None:
    spec, _ = example("cartpole")
    skipped = StageCheck("solver", "near", 0, 0.0, 0.0, 1e-6, False, -1, "", skipped="why")
    passed = StageCheck("qp", "near", 3, 1e-12, 1e-14, 1e-10, True, 1, "q[0 (du_0.F)]")
    report = Report(spec, "", 3, 0, tolerances(), (passed, skipped), None)
    text = format_report(report)
    assert re.search(r"^solver +near +- +- +- +1e-06  skip   why$", text, re.M), text
    assert re.search(r"^qp +near +3 .* pass$", text, re.M), text
    # a skip is not a pass: neither the report nor its last line says all passed
    assert not report.passed
    assert "all" not in text.splitlines()[-1]
    assert text.endswith("NOT VALIDATED: 1 of 2 checks skipped (not checked, so not passed): "
                         "solver (near); the other 1 passed")
    with pytest.raises(ValueError, match="a skipped check has not passed"):
        StageCheck("solver", "near", 0, 0.0, 0.0, 1e-6, True, -1, "", skipped="why")


# --------------------------------------------------------------------------- the plugin


def test_plugin_is_registered_for_pytest() -> None:
    found = [e for e in importlib.metadata.entry_points(group="pytest11")
             if e.name == "slmpcgen"]
    assert [e.value for e in found] == ["slmpcgen.pytest_plugin"]


@pytest.fixture
def model_dir(pytester: pytest.Pytester) -> pytest.Pytester:
    """A project holding examples/cartpole.yaml (its own rootdir, no other tests)."""
    return cartpole_project(pytester)


def test_plugin_adds_one_item_per_stage_and_point_class(model_dir: pytest.Pytester) -> None:
    result = model_dir.runpytest("--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-points",
                                 "5", "-v")
    result.assert_outcomes(passed=10)
    out = result.stdout.str()
    assert "collected 10 items" in out
    for stage in STAGES:
        for point_class in POINT_CLASSES:
            assert f"examples/cartpole.yaml::{stage}[{point_class}] PASSED" in out


def test_plugin_reports_a_failing_stage(model_dir: pytest.Pytester) -> None:
    result = model_dir.runpytest("--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-points",
                                 "5", "--slmpcgen-seed", "4", "--slmpcgen-tol", "qp=1e-16",
                                 "-k", "qp or dynamics")
    result.assert_outcomes(passed=2, failed=2, deselected=6)
    assert re.search(r"qp at 5 box points: worst relative error \S+ > tolerance 1e-16 \(worst "
                     r"absolute \S+\) at point \d+, \w+\[", result.stdout.str())


@pytest.mark.parametrize(("args", "message"), [
    (["--slmpcgen-tol", "qp"], "*--slmpcgen-tol 'qp': expected STAGE=VALUE*"),
    (["--slmpcgen-points", "0"], "*--slmpcgen-points must be at least 1, got 0*"),
])
def test_plugin_usage_errors(model_dir: pytest.Pytester, args: list[str], message: str) -> None:
    result = model_dir.runpytest("--slmpcgen", "examples/cartpole.yaml", *args)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([message])


def test_plugin_missing_model_is_a_usage_error(model_dir: pytest.Pytester) -> None:
    result = model_dir.runpytest("--slmpcgen", "examples/nope.yaml")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--slmpcgen examples/nope.yaml: no such model file*"])


def test_plugin_bad_model_fails_its_items_with_one_line(model_dir: pytest.Pytester) -> None:
    bad = model_dir.path / "examples" / "bad.yaml"
    bad.write_text((EXAMPLES / "cartpole.yaml").read_text().replace("horizon: 40",
                                                                    "horizon: -1"))
    result = model_dir.runpytest("--slmpcgen", "examples/bad.yaml")
    result.assert_outcomes(failed=10)
    result.stdout.fnmatch_lines(["*error: examples/bad.yaml: mpc.horizon: *"])


def test_plugin_run_from_a_project_root_collects_the_models_only(
        model_dir: pytest.Pytester) -> None:
    """`pytest --slmpcgen MODEL` at the root of a project with testpaths collected the whole
    suite too; now only the model's checks, unless paths are given explicitly."""
    model_dir.makeini("[pytest]\ntestpaths = tests\n")
    (model_dir.path / "tests").mkdir()
    (model_dir.path / "tests" / "test_project.py").write_text("def test_project():\n    pass\n")
    args = ("--slmpcgen", "examples/cartpole.yaml", "--slmpcgen-points", "2", "-k",
            "dynamics or project")
    model_dir.runpytest(*args).assert_outcomes(passed=2, deselected=8)
    model_dir.runpytest(*args, "tests").assert_outcomes(passed=3, deselected=8)


def test_plugin_is_inert_without_its_option(model_dir: pytest.Pytester) -> None:
    model_dir.makepyfile("def test_one():\n    pass\n")
    result = model_dir.runpytest()
    result.assert_outcomes(passed=1)
