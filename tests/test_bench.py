"""``slmpcgen bench``: the table's structure, the replay's consistency and the errors.

No timing thresholds: the machine is shared and noisy. Only that every time is a positive
finite number, that the statistics are ordered, and that the C replay solved the same QPs.
"""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example

from slmpcgen.cli import main
from slmpcgen.codegen.emit import Generated, generate
from slmpcgen.tools import bench
from slmpcgen.tools.bench import BenchResult, harness_source, run_bench, truncate
from slmpcgen.tools.simulate import load_reference

CARTPOLE = str(EXAMPLES / "cartpole.yaml")
VSA = str(EXAMPLES / "vsa_reaction_wheel.yaml")
STEPS = 30
ROWS = ("C linearize", "C discretize", "C condense", "C solve", "C sum of stages", "C step",
        "reference step")
# Both OSQPs stop at eps 1e-5 (absolute and relative); the replayed C inputs may differ from
# the recorded ones by that tolerance amplified by the conditioning of the QP. On these
# cart-pole steps both follow the same iterates (measured 1.5e-11).
INPUT_TOL = 1e-4


def _invoke(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, ["bench", *args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def table() -> str:
    code, out, err = _invoke(CARTPOLE, "--steps", str(STEPS), "--repeat", "1",
                             "--backend", "osqp")
    assert code == 0, out + err
    return out


def test_active_set_backend_is_timed_without_solver_data() -> None:
    code, out, err = _invoke(CARTPOLE, "--steps", "10", "--repeat", "1", "--backend",
                             "active_set")
    assert code == 0, out + err
    assert "solver data 0 B" in out and "C (active_set)" in out
    assert "C status: solved 10;" in out


def test_ltv_and_float_builds_are_timed_against_their_own_reference(tmp_path: Path) -> None:
    """--mode ltv times the LTV controller against the numpy LTV reference; --precision float32
    the float build (its workspace: half the double one)."""
    spec, _ = example("cartpole")
    code, out, err = _invoke(CARTPOLE, "--steps", "12", "--repeat", "1", "--mode", "ltv")
    assert code == 0, out + err
    assert "controller: backend active_set, double, mode ltv" in out
    assert "around LtvReferenceController.step" in out
    assert "C status: solved 12; reference status: solved 12" in out
    made = generate(spec, tmp_path / "ltv" / spec.name, mode="ltv")
    assert f"workspace {made.workspace_bytes} B" in out
    code, out, err = _invoke(CARTPOLE, "--steps", "12", "--repeat", "1", "--precision",
                             "float32")
    assert code == 0, out + err
    assert "controller: backend active_set, float32, mode slmpc" in out
    made = generate(spec, tmp_path / "f32" / spec.name, real="float")
    assert f"workspace {made.workspace_bytes} B" in out


@pytest.fixture(scope="module")
def vsa_folder(tmp_path_factory: pytest.TempPathFactory) -> Generated:
    spec, _ = example("vsa_reaction_wheel")
    return generate(spec, tmp_path_factory.mktemp("bench") / spec.name)


def _row(table: str, label: str) -> list[float]:
    """The numbers of the table line that starts with ``label`` and a number."""
    match = re.search(rf"^{re.escape(label)}\s+([-+\d.e]+(?:\s+[-+\d.e]+)*)\s*$", table, re.M)
    assert match is not None, (label, table)
    return [float(v) for v in match.group(1).split()]


def test_every_stage_has_positive_finite_ordered_times(table: str) -> None:
    header = next(line for line in table.splitlines() if line.startswith("time per step [us]"))
    assert header.split()[4:] == ["median", "p90", "p99", "max", "max", "at", ">", "20", "ms"]
    for label in ROWS:
        median, p90, p99, worst, at, over = _row(table, label)
        assert all(math.isfinite(v) and v > 0 for v in (median, p90, p99, worst)), label
        assert median <= p90 <= p99 <= worst, label
        assert at == int(at) and 0 <= at < STEPS, label
        assert over == int(over) and 0 <= over <= STEPS, label


def test_ratio_iterations_ram_and_machine_are_reported(table: str) -> None:
    assert table.startswith(f"bench: cartpole, {STEPS} steps (0.58 s) of ")
    ratio = re.search(r"^reference / C step\s+([\d.]+)x", table, re.M)
    assert ratio is not None and math.isfinite(float(ratio.group(1)))
    assert float(ratio.group(1)) > 0
    for label in ("C (osqp)", "reference (osqp)"):
        median, p99, worst = _row(table, label)
        assert 1 <= median <= p99 <= worst, label
    ram = re.search(r"static RAM: workspace (\d+) B \+ solver data (\d+) B = (\d+) B", table)
    assert ram is not None
    workspace, solver, total = (int(v) for v in ram.groups())
    assert workspace > 0 and solver > 0 and workspace + solver == total
    machine = re.search(r"^machine: (.+), (\d+) logical CPUs \((\d+) usable\), (.+), "
                        r"(\d{4}-\d\d-\d\d)$", table, re.M)
    assert machine is not None and int(machine.group(2)) >= 1
    compiler = re.search(r"^C: (.+); (.+) -O2 -std=c99 -Wall -Wextra -pedantic -Werror", table,
                         re.M)
    assert compiler is not None and compiler.group(1).strip()
    assert re.search(r"^reference: Python [\d.]+, numpy .+, osqp [\d.]+", table, re.M)


def test_replayed_c_inputs_equal_the_recorded_reference_inputs(table: str) -> None:
    assert f"C status: solved {STEPS}; reference status: solved {STEPS}" in table
    deviation = re.search(r"max \|u_C - u_ref\| / max\(1, \|u_ref\|\) = (\S+) \(tolerance "
                          r"(\S+): pass\)$", table, re.M)
    assert deviation is not None, table
    assert 0 <= float(deviation.group(1)) <= INPUT_TOL
    assert float(deviation.group(2)) == bench.INPUT_TOLERANCE


def test_generated_folder_is_used_and_its_ram_is_the_generated_one(
        vsa_folder: Generated) -> None:
    code, out, err = _invoke(VSA, "--steps", "5", "--repeat", "2", "--generated",
                             str(vsa_folder.folder))
    assert code == 0, out + err
    assert out.startswith("bench: vsa_reaction_wheel, 5 steps (0.04 s) of ")
    assert "vsa_reference_16s.csv, 2 replays of each" in out.splitlines()[0]
    assert (f"static RAM: workspace {vsa_folder.workspace_bytes} B + solver data "
            f"{vsa_folder.solver_bytes} B") in out
    assert "C status: solved 5;" in out


def test_folder_of_another_model_is_one_line_exit_2(vsa_folder: Generated) -> None:
    code, _, err = _invoke(CARTPOLE, "--steps", "2", "--generated", str(vsa_folder.folder))
    assert code == 2
    assert err.count("\n") == 1 and err.startswith(
        f"error: {vsa_folder.folder} holds the controller of another model (vsa_reaction_wheel)")


def test_folder_of_another_model_version_is_one_line_exit_2(vsa_folder: Generated,
                                                            tmp_path: Path) -> None:
    model = tmp_path / "vsa_reaction_wheel.yaml"
    model.write_text(Path(VSA).read_text().replace("horizon: 20", "horizon: 21"))
    shutil.copyfile(EXAMPLES / "vsa_reference_16s.csv", tmp_path / "vsa_reference_16s.csv")
    code, _, err = _invoke(str(model), "--steps", "2", "--generated", str(vsa_folder.folder))
    assert code == 2
    assert err.count("\n") == 1 and f"{vsa_folder.folder} is stale: it was generated from a " \
        "model file with sha256" in err


def test_missing_reference_is_one_line_exit_2(tmp_path: Path) -> None:
    model = tmp_path / "pole.yaml"
    shutil.copyfile(CARTPOLE, model)
    code, _, err = _invoke(str(model))
    assert code == 2
    assert err.count("\n") == 1
    assert err.startswith(f"error: {model}: no reference found (looked for "
                          f"{tmp_path / 'pole_reference.csv'}, "
                          f"{tmp_path / 'cartpole_reference.csv'}): pass --reference")


def test_more_steps_than_the_reference_is_one_line_exit_2() -> None:
    code, _, err = _invoke(CARTPOLE, "--steps", "100000")
    assert code == 2
    assert err == "error: --steps 100000: the reference has 501 steps\n"


def test_missing_compiler_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    code, _, err = _invoke(CARTPOLE, "--steps", "2")
    assert code == 2
    assert err == "error: cannot run the C compiler '/nonexistent/cc': No such file or " \
        "directory\n"


def test_a_short_run_is_the_beginning_of_the_full_one() -> None:
    spec, _ = example("cartpole")
    full = load_reference(EXAMPLES / "cartpole_reference.csv", spec, None)
    short = truncate(full, 5)
    assert len(short.t) == 5 and short.values.shape == (5, spec.ny)
    for k in range(5):  # the previews look past the end of the short run
        np.testing.assert_array_equal(short.preview(k, spec.mpc.horizon),
                                      full.preview(k, spec.mpc.horizon))


def test_harness_is_plain_c99_that_calls_every_stage() -> None:
    text = harness_source("cartpole")
    for call in ("cartpole_init(&ws", "cartpole_step(&ws", "cartpole_linearize(&ws",
                 "cartpole_discretize(&ws", "cartpole_condense(&ws", "cartpole_solve(&ws",
                 "clock_gettime(CLOCK_MONOTONIC"):
        assert call in text, call
    assert "{{" not in text and "{%" not in text


# --- the exit status -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_result() -> BenchResult:
    """A real bench result of a few cart-pole steps (every C step solved, inputs agree)."""
    return run_bench(CARTPOLE, None, 10, 1)


def _bench_with(monkeypatch: pytest.MonkeyPatch, result: BenchResult) -> tuple[int, str, str]:
    """``slmpcgen bench`` as if it had measured ``result``."""
    monkeypatch.setattr(bench, "run_bench", lambda *args, **kwargs: result)
    return _invoke(CARTPOLE, "--steps", "10", "--repeat", "1")


def test_a_double_build_against_its_twin_is_judged_closer(
        short_result: BenchResult, monkeypatch: pytest.MonkeyPatch) -> None:
    """Against the C's own numpy twin (backend ipm) a double build's inputs must agree to
    TWIN_TOLERANCE (1e-3: the same method), not the gross 1.0 kept for another solver and
    for a float build against the double twin."""
    twin = dataclasses.replace(short_result, reference_solver="ipm", formulation="sparse",
                               max_input_deviation=1e-2)
    assert bench.input_tolerance(twin) == bench.TWIN_TOLERANCE == 1e-3
    assert bench.failures(twin) == ("the C inputs differ from the reference's by 0.01 > 0.001",)
    code, out, err = _bench_with(monkeypatch, twin)
    assert code == 1, out + err
    assert ("C inputs vs reference inputs: max |u_C - u_ref| / max(1, |u_ref|) = 0.01 "
            "(tolerance 0.001: FAIL)") in out.splitlines()
    close = dataclasses.replace(twin, max_input_deviation=3.5e-5)
    assert bench.failures(close) == ()
    floated = dataclasses.replace(twin, precision="float32")
    assert bench.input_tolerance(floated) == bench.INPUT_TOLERANCE
    assert bench.failures(floated) == ()


def test_c_inputs_off_the_reference_exit_1_after_the_table(
        short_result: BenchResult, monkeypatch: pytest.MonkeyPatch) -> None:
    assert bench.failures(short_result) == ()
    off = dataclasses.replace(short_result, max_input_deviation=1.2)
    code, out, err = _bench_with(monkeypatch, off)
    assert code == 1, out + err
    assert out.startswith("bench: cartpole, 10 steps")
    tolerance = f"{bench.INPUT_TOLERANCE:g}"
    assert (f"C inputs vs reference inputs: max |u_C - u_ref| / max(1, |u_ref|) = 1.2 "
            f"(tolerance {tolerance}: FAIL)") in out.splitlines()
    assert out.splitlines()[-1] == (f"FAILED: the C inputs differ from the reference's by 1.2 > "
                                    f"{tolerance}; exit status 1")
    nan = dataclasses.replace(short_result, max_input_deviation=math.nan)
    assert _bench_with(monkeypatch, nan)[0] == 1


def test_a_c_step_with_an_error_status_exits_1(short_result: BenchResult,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    codes = short_result.replay.codes.copy()
    codes[3] = -4  # <PREFIX>_ERR_SOLVER
    broken = dataclasses.replace(short_result,
                                 replay=dataclasses.replace(short_result.replay, codes=codes))
    code, out, err = _bench_with(monkeypatch, broken)
    assert code == 1, out + err
    assert out.splitlines()[-1] == ("FAILED: 1 of 10 C steps returned an error status; exit "
                                    "status 1")
    # a step that ran into the iteration limit is not an error (its iterate is applied)
    codes[3] = 1  # <PREFIX>_WARN_NOT_SOLVED
    limited = dataclasses.replace(short_result,
                                  replay=dataclasses.replace(short_result.replay, codes=codes))
    assert _bench_with(monkeypatch, limited)[0] == 0


def test_a_sparse_build_reports_its_stacked_stage_wise_qp() -> None:
    """The header's QP is the one the C solves: for the sparse double pendulum (N = 100,
    nz = 6 + 1, one input, a track constraint and the force bound per stage) N (nu + nz) = 800
    variables and N (nz + 2) = 900 rows, the dynamics' equality rows included, not the
    condensed QP's 100 and 200; its twin tolerance applies."""
    code, out, err = _invoke(str(EXAMPLES / "double_pendulum.yaml"), "--steps", "2",
                             "--repeat", "1")
    assert code == 0, out + err
    assert ("QP (stage-wise, stacked): 800 variables, 900 rows (the dynamics' equality rows "
            "included); static RAM:") in out, out
    assert f"(tolerance {bench.TWIN_TOLERANCE:g}: pass)" in out, out
