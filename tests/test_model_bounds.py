"""Issue 18: what takes unbounded time, blows up or can never work is refused (or warned about)
before the work, with one line naming the file and the key.

Each attack runs through the command line in a subprocess with a time limit and an address
space limit, so a hang or a blow-up fails the test instead of eating the machine.
"""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import EXAMPLES

from slmpcgen.cli import main
from slmpcgen.errors import ModelFileError
from slmpcgen.limits import LIMITS
from slmpcgen.model.spec import load_spec

TIMEOUT_S = 30
MEMORY_BYTES = 2 * 2**30


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_BYTES, MEMORY_BYTES))


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "slmpcgen.cli", *args], capture_output=True,
                          text=True, timeout=TIMEOUT_S, preexec_fn=_limit_memory, check=False)


def dint(dynamics_v: str = "f - c*v", mass: str = "[[m]]", extra: str = "") -> str:
    """The double integrator of tests/test_malformed.py with one entry replaced."""
    return f"""\
name: dint
parameters:
  m: 2.0
  c: 0.1
states: [x, v]
inputs: [f]
dynamics:
  x: v
  v: {dynamics_v}
mass_matrix:
  states: [v]
  matrix: {mass}
outputs:
  x: x
mpc:
  sample_time: 0.1
  horizon: 10
  output_weights: [1.0]
  input_rate_weights: [0.01]
{extra}"""


def product_model(n: int) -> str:
    """n states whose dynamics all share one product of n factors (a definition)."""
    states = [f"x{i}" for i in range(n)]
    dynamics = "".join(f"  {s}: P - {s}{' + f' if i == 0 else ''}\n" for i, s in enumerate(states))
    return (f"name: big\nstates: [{', '.join(states)}]\ninputs: [f]\n"
            f"definitions:\n  P: {'*'.join(states)}\ndynamics:\n{dynamics}"
            "outputs:\n  y: x0\nmpc:\n  sample_time: 0.1\n  horizon: 10\n"
            "  output_weights: [1.0]\n  input_rate_weights: [0.01]\n")


def wide_model(inputs: int, horizon: int, outputs: int = 1, mode: str = "slmpc") -> str:
    names = [f"u{i}" for i in range(inputs)]
    ys = "".join(f"  y{i}: x + u{i % inputs}\n" for i in range(outputs))
    return (f"name: wide\nstates: [x]\ninputs: [{', '.join(names)}]\n"
            f"dynamics:\n  x: -x + {' + '.join(names)}\noutputs:\n{ys}"
            f"mpc:\n  mode: {mode}\n  sample_time: 0.1\n  horizon: {horizon}\n"
            f"  output_weights: [{', '.join(['1.0'] * outputs)}]\n"
            f"  input_rate_weights: [{', '.join(['0.01'] * inputs)}]\n")


def assert_refused(result: subprocess.CompletedProcess[str], path: Path, key: str,
                   reason: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1, result.stderr
    prefix = f"error: {path}: {key}: "
    assert result.stderr.startswith(prefix), result.stderr
    assert reason in result.stderr, result.stderr


# -- 1. constants that are not finite in double, or would take unbounded time ------------------

@pytest.mark.parametrize(("command", "expression"), [
    ("build", "sin(exp(exp(100)))"),      # sympy evaluates e^(e^100) ordering terms: a hang
    ("build", "tanh(exp(exp(100)))"),     # an OverflowError inside sympy
    ("check", "v*sin(exp(exp(100)))"),    # the hang in check's Jacobians
    ("check", "exp(1000)"),               # constant, and never finite in the C
])
def test_constant_not_finite_in_double(tmp_path: Path, command: str, expression: str) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(dint(dynamics_v=f"'{expression}'"))
    out = tmp_path / "out"
    args = (command, str(path), *(("-o", str(out)) if command == "build" else ()))
    result = cli(*args)
    assert_refused(result, path, "dynamics.v", "is not a finite double")
    assert not out.exists()


# -- 2. size bounds, before any heavy work ----------------------------------------------------

def test_product_of_200_factors_over_200_states(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    path.write_text(product_model(200))
    result = cli("check", str(path))
    # 80,203 nodes in all: refused by the total before the Jacobians' estimate (16 million)
    assert_refused(result, path, "dynamics.x0", f"80203 nodes together once the definitions "
                   f"are substituted, more than the bound {LIMITS.total_nodes}")


def test_jacobian_work_bound_through_the_cli(tmp_path: Path) -> None:
    """80 states sharing a product of 80 factors: 12,883 nodes, but their derivatives about a
    million (13 s of sympy before the bound; 146 s at 200 states)."""
    path = tmp_path / "big.yaml"
    path.write_text(product_model(80))
    result = cli("check", str(path))
    assert_refused(result, path, "dynamics.x0", "the Jacobians' work estimate is 1037127 nodes")


def test_huge_horizon_and_inputs(tmp_path: Path) -> None:
    """1000 steps x 200 inputs: 37 GiB of dense QP arrays (a MemoryError before)."""
    path = tmp_path / "wide.yaml"
    path.write_text(wide_model(200, 1000))
    result = cli("build", str(path), "-o", str(tmp_path / "out"))
    assert_refused(result, path, "mpc.horizon", "the condensed QP's dense arrays would need "
                   "298 GiB")
    assert not (tmp_path / "out").exists()


def test_a_model_at_the_bounds_is_accepted(tmp_path: Path) -> None:
    """The validator alone (no symbolic work): just inside each bound passes, just outside
    is refused with the bound."""
    inside, outside = tmp_path / "in.yaml", tmp_path / "out.yaml"
    inside.write_text(product_model(62))    # work about 485,000
    outside.write_text(product_model(63))   # work about 508,000
    load_spec(inside)
    with pytest.raises(ModelFileError, match="more than the bound 500000"):
        load_spec(outside)
    inside.write_text(wide_model(200, 5))   # 1000 variables: 7.63 MiB of dense arrays
    load_spec(inside)
    outside.write_text(wide_model(200, 6))
    with pytest.raises(ModelFileError, match=r"mpc\.horizon: the condensed QP's dense arrays"):
        load_spec(outside)


def test_workspace_bound(tmp_path: Path) -> None:
    """LTV's output blocks grow with the horizon squared: 1000 steps, 1 input, 5 outputs need
    about 19 MiB of workspace although the QP's arrays fit."""
    path = tmp_path / "ltv.yaml"
    path.write_text(wide_model(1, 1000, outputs=5))
    with pytest.raises(ModelFileError, match=r"mpc\.horizon: the generated workspace would need"):
        load_spec(path)


def test_jacobian_entries_bound(tmp_path: Path) -> None:
    path = tmp_path / "wide.yaml"
    path.write_text(wide_model(200, 1, outputs=100))  # (1 + 100) x 201 entries
    load_spec(path)
    path.write_text(wide_model(200, 1, outputs=200))  # (1 + 200) x 201 = 40,401
    with pytest.raises(ModelFileError, match="inputs: the Jacobians would have 40401 entries"):
        load_spec(path)


# -- 3. accepted but can never work -----------------------------------------------------------

@pytest.mark.parametrize("matrix", ["[[0]]", "'[[m - 2]]'", "[[m*0]]"])
def test_constant_singular_mass_matrix(tmp_path: Path, matrix: str) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(dint(mass=matrix.strip("'")))
    result = cli("check", str(path))
    assert_refused(result, path, "mass_matrix.matrix", "singular at every state")


def test_identity_denominator_is_never_finite(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(dint(dynamics_v="f/(sin(v)**2 + cos(v)**2 - 1)"))
    result = cli("check", str(path))
    assert_refused(result, path, "dynamics.v", "simplifies to 0")


def test_singular_determinant_is_refused(tmp_path: Path) -> None:
    """Non-zero entries on a diagonal, but a determinant that is 0 at every state."""
    text = dint().replace("states: [v]\n  matrix: [[m]]",
                          "states: [x, v]\n  matrix: [[cos(x)**2, 1], [1 - sin(x)**2, 1]]")
    path = tmp_path / "m.yaml"
    path.write_text(text)
    result = cli("check", str(path))
    assert_refused(result, path, "mass_matrix.matrix", "its determinant simplifies to 0")


def test_singular_only_somewhere_is_a_warning_at_the_initial_state(tmp_path: Path) -> None:
    """A mass matrix singular at x = 0 only, dynamics infinite at x = 0 only: they can work
    elsewhere, so check accepts them and warns, as the simulation starts at x = 0."""
    path = tmp_path / "m.yaml"
    path.write_text(dint(dynamics_v="f - c*v + 1/x", mass="[[x]]"))
    result = cli("check", str(path))
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 2 and all(line.startswith(f"warning: {path}: ") for line in lines)
    assert lines[0].startswith(f"warning: {path}: dynamics.v: not finite at the simulation's "
                               "initial state")
    assert lines[1].startswith(f"warning: {path}: mass_matrix.matrix: singular at the "
                               "simulation's initial state")
    assert result.stdout.startswith(f"model dint: {path} (ok)")
    # away from the singular point: no warning
    path.write_text(dint(dynamics_v="f - c*v + 1/x", mass="[[x]]",
                         extra="simulation:\n  initial_state: [0.5, 0]\n"))
    result = cli("check", str(path))
    assert result.returncode == 0 and result.stderr == "", result.stderr


@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("*.yaml")))
def test_every_example_checks_without_a_warning(example: str) -> None:
    result = CliRunner().invoke(main, ["check", str(EXAMPLES / example)])
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
