"""Malformed model files: ``slmpcgen check`` rejects each with one line, exit 2, no traceback.

Every file in ``tests/malformed/`` is the small valid double integrator :data:`VALID` with one
defect; its first line says what the error must name: ``# expect: <key> | <reason substring>``
(an empty key for whole-file problems such as YAML syntax, where the line is
``error: FILE: reason``). Nothing in a model file may ever be executed.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from slmpcgen.cli import main
from slmpcgen.errors import ModelFileError
from slmpcgen.model.spec import load_spec
from slmpcgen.model.symbolic import build_symbolic

CORPUS = Path(__file__).resolve().parent / "malformed"
FILES = sorted(CORPUS.glob("*.yaml"))
ROOT = Path(__file__).resolve().parent.parent
#: A safety bound against hangs and exponential blow-ups, not a benchmark.
TIME_LIMIT_S = 2.0

#: The valid base of the corpus (tests/malformed/*.yaml are this with one defect each).
VALID = """\
name: dint
description: Double integrator with viscous friction (position x, velocity v, force f).
parameters:
  m: 2.0
  c: 0.1
  x0: 0.5
states: [x, v]
inputs: [f]
definitions:
  e: x - 1
dynamics:
  x: v
  v: f - c*v
mass_matrix:
  states: [v]
  matrix: [[m]]
outputs:
  x: x
constraints:
  v: [-1, 1]
input_bounds:
  f: [-2, 2]
mpc:
  sample_time: 0.1
  horizon: 10
  output_weights: [1.0]
  input_rate_weights: [0.01]
solver:
  max_iter: 100
simulation:
  initial_state: [x0, 0]
  initial_input: [0]
"""


@dataclass(frozen=True)
class Expectation:
    """What the ``# expect:`` header of a corpus file demands."""

    key: str
    reason: str


def expectation(path: Path) -> Expectation:
    # Bytes, not text: one corpus file is deliberately not UTF-8 after its first line.
    first = path.read_bytes().split(b"\n", 1)[0].decode("utf-8")
    assert first.startswith("# expect:"), f"{path.name}: first line must be '# expect: ...'"
    key, sep, reason = first.removeprefix("# expect:").partition("|")
    assert sep and reason.strip(), f"{path.name}: expected '# expect: <key> | <reason>'"
    return Expectation(key.strip(), reason.strip())


def run_check(path: Path) -> Result:
    return CliRunner().invoke(main, ["check", str(path)])


def assert_one_error_line(stderr: str, stdout: str, path: Path, expect: Expectation) -> None:
    assert "Traceback" not in stderr and "Traceback" not in stdout
    lines = stderr.splitlines()
    assert len(lines) == 1, f"expected exactly one line on stderr, got {stderr!r}"
    assert stderr == lines[0] + "\n"
    line = lines[0]
    prefix = f"error: {path}: {expect.key}: " if expect.key else f"error: {path}: "
    assert line.startswith(prefix), f"{line!r} does not start with {prefix!r}"
    assert expect.reason in line[len(prefix):], f"{expect.reason!r} not in {line!r}"


def test_corpus_has_enough_files() -> None:
    assert len(FILES) >= 30


def test_valid_base_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "dint.yaml"
    path.write_text(VALID)
    result = run_check(path)
    assert result.exit_code == 0, result.stderr
    assert result.stdout.startswith(f"model dint: {path} (ok)")
    assert result.stderr == ""


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_malformed_file_is_rejected(path: Path) -> None:
    result = run_check(path)
    assert result.exit_code == 2, (result.stderr, result.exception)
    assert isinstance(result.exception, SystemExit)
    assert result.stdout == ""
    assert_one_error_line(result.stderr, result.stdout, path, expectation(path))


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_malformed_file_is_rejected_in_bounded_time(path: Path) -> None:
    start = time.perf_counter()
    result = run_check(path)
    elapsed = time.perf_counter() - start
    assert result.exit_code == 2
    assert elapsed < TIME_LIMIT_S, f"check took {elapsed:.2f} s"


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_library_raises_model_file_error(path: Path) -> None:
    """``load_spec`` (or the symbolic stage ``check`` runs) raises the same, typed error."""
    expect = expectation(path)
    try:
        build_symbolic(load_spec(path))
    except ModelFileError as exc:
        assert (exc.file, exc.key) == (str(path), expect.key)
        assert expect.reason in exc.reason
        assert "\n" not in str(exc)
    else:
        pytest.fail("no ModelFileError")


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(("name", "data", "reason"), [
    ("zero_bytes.yaml", b"", "file is empty"),
    ("blank.yaml", b"\n  \n\n", "file is empty"),
    ("huge.yaml", b"# padding\n" * 200_000, "more than the 1000000 a model file may have"),
    ("utf16.yaml", VALID.encode("utf-16"), "file is not UTF-8 text"),
])
def test_whole_file_problems(tmp_path: Path, name: str, data: bytes, reason: str) -> None:
    path = _write(tmp_path, name, data)
    start = time.perf_counter()
    result = run_check(path)
    assert time.perf_counter() - start < TIME_LIMIT_S
    assert result.exit_code == 2
    assert_one_error_line(result.stderr, result.stdout, path, Expectation("", reason))


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.yaml"
    result = run_check(path)
    assert result.exit_code == 2
    assert_one_error_line(result.stderr, result.stdout, path,
                          Expectation("", "cannot read file"))


# -- end to end: the real interpreter, no CliRunner ------------------------------------------

SUBPROCESS_FILES = ["yaml_python_tag", "expr_import_os_system", "expr_deep_parentheses",
                    "not_utf8"]


@pytest.mark.parametrize("stem", SUBPROCESS_FILES)
def test_console_script_end_to_end(stem: str) -> None:
    path = CORPUS / f"{stem}.yaml"
    proc = subprocess.run([sys.executable, "-m", "slmpcgen.cli", "check", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert_one_error_line(proc.stderr, proc.stdout, path, expectation(path))


# -- nothing in a model file is ever executed -------------------------------------------------

def _yaml_quoted(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _hostile_models(marker: Path) -> dict[str, str]:
    system = _yaml_quoted(f"__import__('os').system('touch {marker}')")
    execute = _yaml_quoted(f"exec(\"import os; os.system('touch {marker}')\")")
    tag = f'!!python/object/apply:os.system ["touch {marker}"]'
    return {
        "dynamics": VALID.replace("  v: f - c*v\n", f"  v: {system}\n"),
        "definition": VALID.replace("  e: x - 1\n", f"  e: {system}\n"),
        "output": VALID.replace("outputs:\n  x: x\n", f"outputs:\n  x: {system}\n"),
        "mass_matrix": VALID.replace("[[m]]", f"[[{system}]]"),
        "initial_state": VALID.replace("[x0, 0]", f"[x0, {system}]"),
        "exec_call": VALID.replace("  v: f - c*v\n", f"  v: {execute}\n"),
        "python_tag_parameter": VALID.replace("  c: 0.1\n", f"  c: {tag}\n"),
        "python_tag_expression": VALID.replace("  v: f - c*v\n", f"  v: {tag}\n"),
        "python_tag_document": f"{tag}\n",
    }


@pytest.mark.parametrize("where", sorted(_hostile_models(Path("/m"))))
def test_nothing_from_the_file_is_executed(tmp_path: Path, where: str) -> None:
    marker = tmp_path / "MARKER"
    model = _hostile_models(marker)[where]
    assert str(marker) in model
    path = tmp_path / f"{where}.yaml"
    path.write_text(model)
    result = run_check(path)
    assert result.exit_code == 2, result.stderr
    assert result.stderr.startswith(f"error: {path}: ")
    assert len(result.stderr.splitlines()) == 1
    assert "Traceback" not in result.stderr
    assert not marker.exists()
    with pytest.raises(ModelFileError):
        load_spec(path)
    assert not marker.exists()


def test_nothing_is_executed_end_to_end(tmp_path: Path) -> None:
    marker = tmp_path / "MARKER"
    for where in ("dynamics", "python_tag_parameter"):
        path = tmp_path / f"{where}.yaml"
        path.write_text(_hostile_models(marker)[where])
        proc = subprocess.run([sys.executable, "-m", "slmpcgen.cli", "check", str(path)],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert len(proc.stderr.splitlines()) == 1
        assert not marker.exists()
