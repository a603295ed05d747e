"""Outputs written ``{expression: ..., track: false}`` (issue 17): constrained, never tracked.

Before, an output used only in a constraint needed a weight of 0 and a reference column that
the controller ignored. An untracked output has neither: no weight, no column of ``r``, no row of
the C's outputs. The independent reference is the old way of writing the same problem: the same
model with the output tracked at weight 0, whose QP is the same (a weight of 0 adds exact zeros
to the Hessian and the gradient), so the two controllers must apply the same inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import SimulationResult, initial_conditions, load_reference, simulate

#: A double integrator with friction that tracks its position; the look-ahead point
#: x + 0.5 v is kept below 1.3 (it binds: the reference asks x = 1.5).
BASE = """\
name: dint
parameters:
  m: 2.0
  c: 0.1
states: [x, v]
inputs: [f]
dynamics:
  x: v
  v: (f - c*v)/m
outputs:
  x: x
{ahead}
constraints:
  ahead: [null, 1.3]
  v: [-1, 1]
input_bounds:
  f: [-5, 5]
mpc:
  sample_time: 0.1
  horizon: 15
  output_weights: {weights}
  input_rate_weights: [0.01]
simulation:
  initial_state: [0.5, 0]
  initial_input: [0]
"""
UNTRACKED = BASE.format(ahead="  ahead: {expression: x + 0.5*v, track: false}",
                        weights="[10.0]")
WEIGHT_ZERO = BASE.format(ahead="  ahead: x + 0.5*v", weights="[10.0, 0.0]")
#: The reference of the untracked model: t and x only.
REFERENCE = "t,x\n0,0.5\n0.5,1.5\n6,1.5\n"
#: With the ahead column (any values: its weight is 0), as the weight-0 model needs.
REFERENCE_AHEAD = "t,x,ahead\n0,0.5,7\n0.5,1.5,-3\n6,1.5,11\n"


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _loop(spec: ModelSpec, controller: object, reference_file: Path) -> SimulationResult:
    numeric = NumericModel(build_symbolic(spec))
    return simulate(spec, numeric, controller,  # type: ignore[arg-type]
                    load_reference(reference_file, spec, 6.0), *initial_conditions(spec))


def test_untracked_output_has_no_weight_column_or_c_row(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, "dint.yaml", UNTRACKED))
    assert spec.output_names == ("x",) and spec.ny == 1
    assert [n for n, _ in spec.untracked] == ["ahead"]
    assert spec.mpc.output_weights == (10.0,)
    assert [(c.name, c.kind) for c in spec.constraints] == [("ahead", "output"), ("v", "state")]
    folder = tmp_path / "gen"
    generate(spec, folder)
    header = (folder / "dint.h").read_text()
    assert "#define DINT_NY 1\n" in header
    assert " *     r[j * DINT_NY + 0] = x\n" in header and "DINT_NY + 1]" not in header
    assert "Not tracked (track: false; constrained only, no column): ahead." in header
    # the reference needs no column for it (the CSV has t and x only)
    assert load_reference(_write(tmp_path, "ref.csv", REFERENCE), spec, 1.0).values.shape[1] == 1


def test_untracked_output_controls_as_the_weight_zero_output(tmp_path: Path) -> None:
    """C and numpy reference of the untracked model against the weight-0 model, 61 steps with
    the look-ahead constraint binding: the same inputs. Tolerances: the two QPs are equal but
    not laid out the same (one output row fewer), so sums of products may round differently:
    1e-10 on inputs of size 1 is 1e6 ulps of headroom and far below any real difference (a
    missing constraint changes the inputs by 0.1 or more here)."""
    untracked = load_spec(_write(tmp_path, "dint.yaml", UNTRACKED))
    (tmp_path / "zero").mkdir()
    zero = load_spec(_write(tmp_path / "zero", "dint.yaml", WEIGHT_ZERO))
    ref, ref_ahead = (_write(tmp_path, "ref.csv", REFERENCE),
                      _write(tmp_path, "ref_ahead.csv", REFERENCE_AHEAD))
    generate(untracked, tmp_path / "a" / "dint")
    generate(zero, tmp_path / "b" / "dint")
    c_untracked = _loop(untracked, GeneratedController(tmp_path / "a" / "dint",
                                                       tmp_path / "a" / "build"), ref)
    c_zero = _loop(zero, GeneratedController(tmp_path / "b" / "dint", tmp_path / "b" / "build"),
                   ref_ahead)
    assert c_untracked.metrics.failures == 0 and c_zero.metrics.failures == 0
    np.testing.assert_allclose(c_untracked.u, c_zero.u, rtol=0, atol=1e-10)
    # the constraint binds: the look-ahead point reaches 1.3 (x stops short of the reference)
    ahead = c_untracked.g[:, 0]
    assert ahead.max() == pytest.approx(1.3, abs=2e-3), ahead.max()
    assert c_untracked.x[-1, 0] < 1.31
    # the numpy reference of the untracked model applies the C's inputs (the active set is
    # exact and the reference's OSQP stops at eps 1e-5: 1e-3 on forces of size 1)
    numeric = NumericModel(build_symbolic(untracked))
    numpy_run = _loop(untracked, ReferenceController(untracked, model=numeric), ref)
    np.testing.assert_allclose(numpy_run.u, c_untracked.u, rtol=0, atol=1e-3)


def test_untracked_model_validates_stage_by_stage(tmp_path: Path) -> None:
    """validate (C against numpy at seeded points, every stage) passes on the untracked model."""
    path = _write(tmp_path, "dint.yaml", UNTRACKED)
    result = CliRunner().invoke(main, ["validate", str(path), "--points", "4"])
    assert result.exit_code == 0, result.output
    assert "FAIL" not in result.output


def test_check_names_the_untracked_outputs(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["check", str(_write(tmp_path, "dint.yaml", UNTRACKED))])
    assert result.exit_code == 0, result.output
    assert "outputs        1  x (not tracked: ahead)" in result.output
