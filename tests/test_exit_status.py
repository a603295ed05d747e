"""Exit status of the commands a script or CI job relies on: ``simulate`` and ``compare`` exit 1
when a closed-loop step did not solve (``--allow-failures`` keeps 0), and ``build`` succeeds when
only its optional Cortex-M4F size measurement fails."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import pytest
from click.testing import CliRunner, Result
from conftest import EXAMPLES

from slmpcgen.cli import main
from slmpcgen.tools import compare

CARTPOLE_REF = str(EXAMPLES / "cartpole_reference.csv")


def failing_cartpole(folder: Path) -> str:
    """A copy of the cart-pole whose QPs cannot be solved within the iteration limit: the cart
    starts near its speed bound with the pole tipped (constraints active from the first QP) and
    ``solver.max_iter`` is 1, so the reference's OSQP and the generated active-set solver stop
    every step with a not-solved status (docs/model-file.md, ``solver``)."""
    text = (EXAMPLES / "cartpole.yaml").read_text()
    assert "initial_state: [0, 0, 0, 0]" in text and "\nsolver:" not in text
    text = text.replace("initial_state: [0, 0, 0, 0]", "initial_state: [0, 0.1, 0.9, 0]")
    path = folder / "cartpole.yaml"
    path.write_text(text + "\nsolver: {max_iter: 1}\n")
    return str(path)


def _invoke(*args: str) -> Result:
    return CliRunner().invoke(main, list(args))


def _not_solved(output: str) -> int:
    """The count of the ``solver status: ... (N not solved)`` line."""
    found = re.search(r"^solver status: .* \((\d+) not solved[):]", output, re.M)
    assert found is not None, output
    return int(found.group(1))


@pytest.mark.parametrize("controller", ["reference", "c"])
def test_simulate_exits_1_when_steps_did_not_solve(tmp_path: Path, controller: str) -> None:
    args = ("simulate", failing_cartpole(tmp_path), "--reference", CARTPOLE_REF,
            "--duration", "0.1", "--controller", controller)
    result = _invoke(*args)
    assert result.exit_code == 1, result.output
    assert result.stderr == ""
    failed = _not_solved(result.stdout)
    assert failed > 0
    # the table is printed in full, and its last line says how many steps failed and why 1
    lines = result.stdout.splitlines()
    assert lines[0].startswith("closed loop: cartpole, 6 steps (0.1 s)")
    assert lines[-2].startswith("step time [us]: median ")
    assert lines[-1] == (f"FAILED: {failed} of 6 steps not solved (an error or not-solved "
                         f"status); exit status 1 (--allow-failures: 0)")

    allowed = _invoke(*args, "--allow-failures")
    assert allowed.exit_code == 0, allowed.output
    assert _not_solved(allowed.stdout) == failed
    assert allowed.stdout.splitlines()[-1] == (
        f"{failed} of 6 steps not solved (an error or not-solved status); allowed by "
        f"--allow-failures")


def test_simulate_that_solves_every_step_exits_0_and_says_so() -> None:
    result = _invoke("simulate", str(EXAMPLES / "cartpole.yaml"), "--reference", CARTPOLE_REF,
                     "--duration", "0.1")
    assert result.exit_code == 0, result.output
    assert _not_solved(result.stdout) == 0
    assert result.stdout.splitlines()[-1] == "every step solved (6 of 6)"


def test_compare_exits_1_when_a_closed_loop_has_failed_steps(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The real failing closed loops once; the --allow-failures run gets the same result (the
    exit rule reads only the result, and the C builds cost a few seconds each)."""
    runs: list[compare.CompareResult] = []
    real = compare.run_compare

    def recorded(*args: object, **kwargs: object) -> compare.CompareResult:
        if not runs:
            runs.append(real(*args, **kwargs))  # type: ignore[arg-type]
        return runs[0]

    monkeypatch.setattr(compare, "run_compare", recorded)
    markdown = tmp_path / "table.md"
    args = ("compare", failing_cartpole(tmp_path), "--reference", CARTPOLE_REF,
            "--duration", "0.1", "--no-nmpc", "--markdown", str(markdown))
    result = _invoke(*args)
    assert result.exit_code == 1, result.output
    failed = {run.label: run.result.metrics.failures for run in runs[0].runs}
    assert set(failed) == {compare.LABELS["slmpc"], compare.LABELS["ltv"],
                           compare.sqp_label(compare.SQP_ITERATIONS)}
    assert all(n > 0 for n in failed.values()), failed
    text = "; ".join(f"{label} {n} of 6" for label, n in failed.items())
    assert (f"FAILED: steps not solved (an error or not-solved status): {text}; exit status 1 "
            f"(--allow-failures: 0)") in result.stdout.splitlines()
    # printed and written before the exit status
    assert result.stdout.startswith("compare: cartpole, 6 steps (0.1 s)")
    assert result.stdout.splitlines()[-1] == f"wrote {markdown}" and markdown.is_file()

    allowed = _invoke(*args, "--allow-failures")
    assert allowed.exit_code == 0, allowed.output
    assert (f"steps not solved (an error or not-solved status): {text}; allowed by "
            f"--allow-failures") in allowed.stdout.splitlines()


def test_build_warns_when_the_cross_compiler_cannot_build(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An arm-none-eabi-gcc without newlib (what a bare ``apt install gcc-arm-none-eabi`` gives)
    fails on every source: the controller is still written, the size line becomes a warning."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "arm-none-eabi-gcc"
    fake.write_text("#!/bin/sh\n"
                    "echo \"cartpole.c:1:10: fatal error: math.h: No such file or directory\" "
                    ">&2\nexit 1\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    out = tmp_path / "out"
    result = _invoke("build", str(EXAMPLES / "cartpole.yaml"), "-o", str(out))
    assert result.exit_code == 0, result.output
    assert result.stderr == ("warning: Cortex-M4F size not measured: arm-none-eabi-gcc failed: "
                             "cartpole.c:1:10: fatal error: math.h: No such file or "
                             "directory\n")
    assert "Cortex-M4F" not in result.stdout
    assert result.stdout.splitlines()[-1].startswith("generated in ")
    for name in ("cartpole.h", "cartpole.c", "cartpole_solver.c", "Makefile"):
        assert (out / name).is_file(), name


def test_a_reader_that_stops_early_ends_the_command_quietly() -> None:
    """``slmpcgen check MODEL | head -0``: the reader is gone before anything is written. No
    BrokenPipeError message, no traceback (it was exit 1 with both): the process ends by
    SIGPIPE, as coreutils do (a shell reports the reader's status)."""
    import signal
    import subprocess
    import sys

    process = subprocess.Popen([sys.executable, "-m", "slmpcgen.cli", "check",
                                str(EXAMPLES / "cartpole.yaml")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert process.stdout is not None and process.stderr is not None
    process.stdout.close()  # the reader stops before the first line
    err = process.stderr.read().decode()
    code = process.wait(timeout=120)
    assert "Broken pipe" not in err and "Traceback" not in err, err
    assert code == -signal.SIGPIPE, (code, err)
