"""``check`` and ``build`` warn when a float32 build is unlikely to solve its QP.

The warning's threshold (slmpcgen/tools/conditioning.py) separates the examples whose float32 closed
loops work (cart-pole, SEA arm, VSA: cond(P) 2e5 .. 1.1e6 at the initial state) from
vsa_chain3 (2.6e7), whose float32 active-set solver breaks down (tests/test_float32.py asserts
validate reports it).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import EXAMPLES

from slmpcgen.cli import main

WARNING = "codegen.precision: float32: the condensed QP's Hessian has the condition number"


def float_copy(name: str, folder: Path) -> Path:
    text = (EXAMPLES / f"{name}.yaml").read_text(encoding="utf-8")
    assert "codegen:" not in text
    path = folder / f"{name}.yaml"
    path.write_text(text + "\ncodegen:\n  precision: float32\n", encoding="utf-8")
    return path


@pytest.mark.parametrize(("name", "warned"), [("cartpole", False), ("sea_arm", False),
                                              ("vsa_reaction_wheel", False),
                                              ("vsa_chain3", True)])
def test_check_warns_about_float32_where_the_solver_breaks_down(
        tmp_path: Path, name: str, warned: bool) -> None:
    result = CliRunner().invoke(main, ["check", str(float_copy(name, tmp_path))])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(lines) == (1 if warned else 0), result.stderr
    if warned:
        assert WARNING in lines[0] and "2.6e+07" in lines[0], lines[0]
    # (in double nothing is said: tests/test_model_bounds.py checks every example)


def test_build_with_precision_float32_warns_and_still_writes(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "vsa_chain3.yaml"),
                                       "--precision", "float32", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert result.stderr.count(WARNING) == 1, result.stderr
    assert (out / "vsa_chain3.h").is_file()
