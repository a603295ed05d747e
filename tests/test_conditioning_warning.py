"""check and build warn in one line when a condensed build's Hessian is ill-conditioned in
double (issue 13: an unstable plant over a long horizon broke the C Cholesky at every step
while check and build said nothing), check prints cond(P), and ``mpc.formulation: auto`` (the
default) builds such a model sparse, without the warning.

The independent reference is the condensed Hessian of a scalar unstable plant written out by
hand: x' = a x + u, exactly discretized, P = S'QS + R I with S the lower-triangular Toeplitz
matrix of the step responses Gamma_j = sum_{m <= j} A^m B.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from slmpcgen.cli import main

MODEL = """\
name: unstable
parameters:
  a: 10.0
states: [x]
inputs: [u]
dynamics:
  x: a*x + u
outputs:
  x: x
input_bounds:
  u: [-4, 4]
mpc:
  sample_time: 0.04
  horizon: {horizon}
  output_weights: [1.0]
  input_rate_weights: [0.01]
"""


def _by_hand(horizon: int) -> float:
    a, ts = 10.0, 0.04
    ad, bd = math.exp(a * ts), (math.exp(a * ts) - 1.0) / a
    gamma = np.cumsum([ad**m * bd for m in range(horizon)])
    s = np.zeros((horizon, horizon))
    for i in range(horizon):
        s[i, :i + 1] = gamma[i::-1]
    return float(np.linalg.cond(s.T @ s + 0.01 * np.eye(horizon)))


@pytest.mark.parametrize(("horizon", "warned"), [(10, False), (40, True)])
def test_check_prints_the_condition_and_warns_above_1e10(tmp_path: Path, horizon: int,
                                                          warned: bool) -> None:
    """With the condensed formulation written: the condition, and the warning above 1e10."""
    path = tmp_path / "unstable.yaml"
    path.write_text(MODEL.format(horizon=horizon).replace(
        "  sample_time:", "  formulation: condensed\n  sample_time:"))
    result = CliRunner().invoke(main, ["check", str(path)])
    assert result.exit_code == 0, result.output
    printed = float(re.search(r"cond\(P\)\s+(\S+)", result.output).group(1))  # type: ignore[union-attr]
    expected = _by_hand(horizon)
    assert printed == pytest.approx(expected, rel=0.05), (printed, expected)  # 2 digits shown
    warning = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert bool(warning) == warned and (expected > 1e10) == warned
    if warned:
        assert len(warning) == 1 and "mpc.horizon: the condensed QP's Hessian has the " \
            "condition number" in warning[0]
        built = CliRunner().invoke(main, ["build", str(path), "-o", str(tmp_path / "gen")])
        assert built.exit_code == 0 and "warning: " in built.output
        assert "mpc.horizon" in built.output


@pytest.mark.parametrize(("horizon", "sparse"), [(10, False), (40, True)])
def test_auto_builds_the_ill_conditioned_model_sparse(tmp_path: Path, horizon: int,
                                                      sparse: bool) -> None:
    """Without mpc.formulation: condensed at N = 10 (cond 1.3e4), sparse at N = 40 (cond by
    hand above 1e10); check says which and why, and neither check nor build warns."""
    path = tmp_path / "unstable.yaml"
    path.write_text(MODEL.format(horizon=horizon))
    result = CliRunner().invoke(main, ["check", str(path)])
    assert result.exit_code == 0, result.output
    kind = "sparse" if sparse else "condensed"
    assert f"formulation {kind} (auto: cond(P) of the condensed QP" in result.output
    assert "warning:" not in result.output
    assert (_by_hand(horizon) > 1e10) == sparse
    built = CliRunner().invoke(main, ["build", str(path), "-o", str(tmp_path / "gen")])
    assert built.exit_code == 0 and "warning: " not in built.output, built.output
    manifest = (tmp_path / "gen" / "slmpcgen.json").read_text(encoding="utf-8")
    assert f'"formulation": "{kind}"' in manifest
