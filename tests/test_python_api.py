"""The Python API (slmpcgen.api) and its worked example, examples/python_api.py.

The example is run as a user runs it and what it prints is checked; the API's C closed loop
is compared with its numpy reference closed loop on the same plant (an independent solver:
OSQP's Python interface at eps 1e-5).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLES, ROOT

import slmpcgen
from slmpcgen.errors import ModelFileError


def test_the_example_script_runs_and_agrees_with_the_reference() -> None:
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py"), "3"],
                          capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    first = re.search(r"first input: C (\S+) \(solved\), numpy reference (\S+) \(solved\)",
                      done.stdout)
    assert first is not None, done.stdout
    # the C solves the QP exactly, the reference stops OSQP at eps 1e-5: ~1e-5 apart measured
    assert abs(float(first.group(1)) - float(first.group(2))) <= 1e-3
    assert re.search(r"closed loop: 151 steps, 151 solved, RMSE p \S+, theta \S+", done.stdout)


def test_build_simulate_and_stages_through_the_api(tmp_path: Path) -> None:
    """A C closed loop through the API tracks as the numpy reference's (measured: inputs
    8e-5 apart at most over 3 s, states 5e-6: OSQP's eps), and every stage is reachable."""
    model = slmpcgen.load(EXAMPLES / "cartpole.yaml")
    c = model.build(tmp_path / "cartpole")
    assert (tmp_path / "cartpole" / "slmpcgen.json").is_file()
    ours = model.simulate(controller=c, duration=3.0)
    theirs = model.simulate(duration=3.0)
    assert ours.statuses == ("solved",) * 151
    np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=1e-3)
    np.testing.assert_allclose(ours.metrics.rmse, theirs.metrics.rmse, rtol=1e-3)
    assert ours.metrics.rmse[0] > 1e-3  # the reference moves after 1 s: something tracked
    x0, u0 = model.initial_conditions()
    lin = c.linearize(x0, u0)
    np.testing.assert_allclose(lin.xdot, model.numeric.dynamics(x0, u0), rtol=1e-12,
                               atol=1e-12)
    assert model.build().prefix == "cartpole"  # a temporary folder of its own


def test_an_input_error_raises_the_cli_s_one_line_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text((EXAMPLES / "cartpole.yaml").read_text().replace("horizon: 40",
                                                                    "horizon: -1"))
    with pytest.raises(ModelFileError, match=r"mpc\.horizon"):
        slmpcgen.load(bad)
    with pytest.raises(AttributeError):
        slmpcgen.nothing  # noqa: B018
