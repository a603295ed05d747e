"""The command line as a user sees it: output, files written, exit codes."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES

from slmpcgen.cli import main

VSA = str(EXAMPLES / "vsa_reaction_wheel.yaml")
VSA_REF = str(EXAMPLES / "vsa_reference_16s.csv")


def test_check_prints_dimensions_and_qp_size() -> None:
    result = CliRunner().invoke(main, ["check", VSA])
    assert result.exit_code == 0, result.output
    assert ("states         7  psi [rad], dpsi [rad/s], dzeta [rad/s], th1 [rad], th2 [rad], "
            "dth1 [rad/s], dth2 [rad/s]") in result.output
    assert "horizon       20  steps of 0.01 s (0.2 s)" in result.output
    assert "mass matrix 2x2" in result.output
    # 20 steps x 3 inputs; 20 x 5 constraint rows + 20 x 3 input-bound rows
    assert "60 variables, 160 constraint rows (100 state/output, 60 input)" in result.output


def test_check_every_example(example_name: str) -> None:
    result = CliRunner().invoke(main, ["check", str(EXAMPLES / f"{example_name}.yaml")])
    assert result.exit_code == 0, result.output


def test_simulate_prints_metrics_and_writes_the_trajectory(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "run.csv"
    result = CliRunner().invoke(main, ["simulate", VSA, "--reference", VSA_REF,
                                       "--duration", "0.5", "--csv", str(out)])
    assert result.exit_code == 0, result.output
    assert "51 steps (0.5 s)" in result.output
    assert result.output.splitlines()[0] == f"wrote {out} (51 rows)"  # never silently
    assert "solver status: solved 51 (0 not solved)" in result.output
    assert result.output.splitlines()[-1] == "every step solved (51 of 51)"
    for word in ("psi", "dpsi", "delta1", "Iw (in)", "step time [us]: median"):
        assert word in result.output
    with open(out, newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:3] == ["t", "psi", "dpsi"] and "y_psi" in rows[0]
    assert "psi_ref" in rows[0] and rows[0][-2:] == ["status", "step_us"]
    assert len(rows) == 52
    assert float(rows[-1][0]) == 0.5


def test_bad_reference_is_one_line_exit_2(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "ref.csv"
    bad.write_text("t,psi_ref\n0,1\n0.01,2\n")
    result = CliRunner().invoke(main, ["simulate", VSA, "--reference", str(bad)])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1
    assert result.stderr.startswith(f"error: {bad}: no column 'dpsi' or 'dpsi_ref'")


def test_missing_model_file_is_one_line_exit_2(tmp_path) -> None:  # type: ignore[no-untyped-def]
    result = CliRunner().invoke(main, ["check", str(tmp_path / "nope.yaml")])
    assert result.exit_code == 2
    assert result.stderr == f"error: {tmp_path / 'nope.yaml'}: cannot read file " \
        "(No such file or directory)\n"


def test_status_line_says_what_the_steps_that_did_not_solve_applied() -> None:
    """"solved inaccurate 24 (24 not solved)" read as alarming: the line now says that those
    steps applied the solver's iterate, and how many held the previous input (an error)."""
    from slmpcgen.cli import _not_solved

    assert _not_solved((("solved", 51),)) == "0 not solved"
    assert _not_solved((("solved", 5), ("solved inaccurate", 2), ("primal infeasible", 1))) == (
        "3 not solved: the solver's iterate applied at 2, the previous input held at 1")
    assert _not_solved((("solved", 1), ("warn_not_solved", 4), ("err_solver", 2),
                        ("err_nonfinite", 1))) == (
        "7 not solved: the solver's iterate applied at 4, the previous input held at 3")


def test_simulate_and_compare_find_the_reference_as_bench_does() -> None:
    """bench found the model's sibling <name>_reference.csv, simulate and compare required
    --reference (issue 17): now all three find it the same way."""
    result = CliRunner().invoke(main, ["simulate", str(EXAMPLES / "cartpole.yaml"),
                                       "--duration", "0.1"])
    assert result.exit_code == 0, result.output
    assert "closed loop: cartpole, 6 steps (0.1 s)" in result.output
    result = CliRunner().invoke(main, ["compare", str(EXAMPLES / "vsa_reaction_wheel.yaml"),
                                       "--duration", "0.05", "--no-nmpc"])
    assert result.exit_code == 0, result.output
    assert "vsa_reference_16s.csv" in result.output


def test_progress_bars_on_a_terminal_unless_quiet(monkeypatch: pytest.MonkeyPatch) -> None:
    """validate draws a bar over its checks on stderr when stderr is a terminal (issue 17: it
    ran 31 s silent); --quiet turns every bar off; stdout is the same either way."""
    import slmpcgen.cli as cli

    monkeypatch.setattr(cli, "_stderr_is_terminal", lambda: True)
    args = ["validate", str(EXAMPLES / "cartpole.yaml"), "--points", "1"]
    shown = CliRunner().invoke(main, args)
    quiet = CliRunner().invoke(main, ["--quiet", *args])
    assert shown.exit_code == quiet.exit_code == 0, shown.output + quiet.output
    assert "validating" in shown.stderr
    assert "validating" not in quiet.stderr
    assert shown.stdout == quiet.stdout


def test_simulate_figure_shows_the_run(tmp_path: Path) -> None:
    """simulate --figure (issue 17: only compare drew one): a PNG whose panels hold the run's
    own numbers (outputs against references, inputs with bounds, constraint margins, the
    status of each step), and a 'wrote' line."""
    from slmpcgen.model.spec import load_spec
    from slmpcgen.tools.figures import margins, write_simulation_figure
    from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

    figure = tmp_path / "run.png"
    result = CliRunner().invoke(main, ["simulate", VSA, "--duration", "0.3", "--figure",
                                       str(figure)])
    assert result.exit_code == 0, result.output
    assert f"wrote {figure}" in result.output.splitlines()
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    spec = load_spec(VSA)
    from slmpcgen.formulations.condensed import ReferenceController
    from slmpcgen.model.numeric import NumericModel
    from slmpcgen.model.symbolic import build_symbolic

    numeric = NumericModel(build_symbolic(spec))
    run = simulate(spec, numeric, ReferenceController(spec, model=numeric),
                   load_reference(VSA_REF, spec, 0.3), *initial_conditions(spec))
    data = write_simulation_figure(spec, run, "numpy", tmp_path / "again.png")
    titles = [p.title for p in data.panels]
    assert titles[:2] == ["output psi", "output dpsi"] and titles[2] == "input I1"
    assert len(titles) == spec.ny + spec.nu + len(spec.constraints) + 1
    # the model file's display: psi in degrees, dpsi in deg/s; inputs in their unit A
    assert [p.ylabel for p in data.panels[:3]] == ["psi [deg]", "dpsi [deg/s]", "I1 [A]"]
    psi = {line.label: line for line in data.panels[0].lines}
    np.testing.assert_allclose(psi["reference"].y, np.degrees(run.r[:, 0]), rtol=1e-15)
    np.testing.assert_allclose(psi["numpy"].y, np.degrees(run.y[:, 0]), rtol=1e-15)
    np.testing.assert_allclose(psi["reference"].x, run.t, rtol=0)
    bounds = {line.label: line.y[0] for line in data.panels[2].lines if "bound" in line.label}
    assert bounds == {"lower bound": -3.1, "upper bound": 3.1}
    np.testing.assert_array_equal(data.panels[2].lines[0].y, run.u[:, 0])
    dzeta = data.panels[spec.ny + spec.nu]
    assert dzeta.title.startswith("constraint dzeta") and dzeta.ylabel == "dzeta margin [rad/s]"
    np.testing.assert_array_equal(dzeta.lines[0].y, margins(spec, run)[:, 0])
    assert np.all(margins(spec, run)[:, 0] == np.minimum(run.g[:, 0] + 260, 260 - run.g[:, 0]))
    assert list(data.panels[-1].lines[0].y) == [0] * len(run.t)  # every step solved
