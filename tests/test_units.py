"""``units:`` and ``display:`` (issue 17): labels in the header, ``check``, the tables and the
figures; conversions in the tables and figures only, never in the C.

The conversion factors are checked against their definitions (math.degrees, 60 s a minute), the
tables against the run's own metrics converted independently with numpy, and "never in the C"
by generating the VSA example with and without the two sections and comparing the C with its
comments removed.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES
from hypothesis import given
from hypothesis import strategies as st

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.model.units import UnitError, check_unit, conversion
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

VSA = EXAMPLES / "vsa_reaction_wheel.yaml"
VSA_REF = EXAMPLES / "vsa_reference_16s.csv"


@pytest.mark.parametrize(("source", "target", "factor"), [
    ("rad", "deg", 180.0 / math.pi),
    ("rad/s", "deg/s", math.degrees(1.0)),
    ("rad/s", "rpm", 60.0 / (2.0 * math.pi)),
    ("rev", "rad", 2.0 * math.pi),
    ("h", "s", 3600.0),
    ("min", "s", 60.0),
    ("N*m", "Nm", 1.0),
    ("kg*m^2", "g*cm**2", 1000.0 * 100.0**2),
    ("m/s^2", "mm/s**2", 1000.0),
    ("kmol/h", "mol/s", 1000.0 / 3600.0),
    ("kg m/s^2", "N", 1.0),
    ("L", "m^3", 1e-3),
])
def test_conversion_factors(source: str, target: str, factor: float) -> None:
    assert conversion(source, target) == pytest.approx(factor, rel=1e-15)


@pytest.mark.parametrize(("source", "target", "reason"), [
    ("rad", "m", "different dimensions"),
    ("rad/s", "1/s", "different dimensions"),  # an angle is a dimension of its own
    ("degC", "K", "unknown unit 'degC'"),  # an offset, not a scale: not in the table
    ("mol/L", "mol/furlong", "unknown unit 'furlong'"),
])
def test_impossible_conversions_are_refused(source: str, target: str, reason: str) -> None:
    with pytest.raises(UnitError, match=re.escape(reason)):
        conversion(source, target)


@given(st.text(alphabet="ams12^*/ -", max_size=12))
def test_an_accepted_unit_cannot_end_a_c_comment(text: str) -> None:
    """Units are printed in the C's comments: whatever the grammar accepts holds no */ or /*."""
    try:
        check_unit(text)
    except UnitError:
        return
    assert "*/" not in text and "/*" not in text and text.strip() == text


def _strip_comments(c: str) -> str:
    return re.sub(r"/\*.*?\*/", "", c, flags=re.S)


def test_units_change_only_comments_of_the_c(tmp_path: Path) -> None:
    text = VSA.read_text()
    bare = text[:text.index("\n# Labels for the header comments")] + "\n"
    assert "units:" not in bare and "display:" not in bare
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / VSA.name).write_text(bare)
    generate(load_spec(VSA), tmp_path / "with")
    generate(load_spec(tmp_path / "bare" / VSA.name), tmp_path / "without")
    sources = sorted(p.name for p in (tmp_path / "with").glob("*.[ch]"))
    assert sources == sorted(p.name for p in (tmp_path / "without").glob("*.[ch]"))
    assert len(sources) >= 8
    for name in sources:
        ours = (tmp_path / "with" / name).read_text()
        theirs = (tmp_path / "without" / name).read_text()
        assert _strip_comments(ours) == _strip_comments(theirs), name
    header = (tmp_path / "with" / "vsa_reaction_wheel.h").read_text()
    assert " *     x[0] = psi [rad]\n" in header and " *     u[2] = Iw [A]\n" in header
    assert " *     r[j * VSA_REACTION_WHEEL_NY + 1] = dpsi [rad/s]\n" in header
    assert "time in s" in header
    data = (tmp_path / "with" / "vsa_reaction_wheel_data.h").read_text()
    assert "#define VSA_REACTION_WHEEL_TS 0.01  /* sample time [s] */" in data


def test_simulate_table_is_in_display_units() -> None:
    """The VSA file displays psi in degrees and dpsi in deg/s: the printed RMSE is the run's
    (rad) times 180/pi, to the 6 digits printed; bounds stay in their own unit."""
    result = CliRunner().invoke(main, ["simulate", str(VSA), "--duration", "0.5"])
    assert result.exit_code == 0, result.output
    spec = load_spec(VSA)
    numeric = NumericModel(build_symbolic(spec))
    run = simulate(spec, numeric, ReferenceController(spec, model=numeric),
                   load_reference(VSA_REF, spec, 0.5), *initial_conditions(spec))
    rows = {line.split("]")[0] + "]": line.split("]")[1].split()
            for line in result.output.splitlines() if re.match(r"^\w+( \(in\))? \[", line)}
    for j, name, unit in ((0, "psi", "deg"), (1, "dpsi", "deg/s")):
        rmse, worst = (float(v) for v in rows[f"{name} [{unit}]"])
        assert rmse == pytest.approx(np.degrees(run.metrics.rmse[j]), rel=1e-5)
        assert worst == pytest.approx(np.degrees(run.metrics.max_abs_error[j]), rel=1e-5)
    assert rows["dzeta [rad/s]"][:2] == ["-260", "260"]
    assert rows["I1 (in) [A]"][:2] == ["-3.1", "3.1"]


HOURS = """\
name: tank
parameters:
  k: 0.5
states: [level]
inputs: [inflow]
dynamics:
  level: inflow - k*level
outputs:
  level: level
mpc:
  sample_time: 0.05
  horizon: 10
  output_weights: [1.0]
  input_rate_weights: [0.1]
simulation:
  initial_state: [1.0]
  initial_input: [0.5]
units:
  time: h
  level: m
  inflow: m/h
display:
  time: min
  level: cm
"""


def test_time_unit_in_check_and_messages_and_display(tmp_path: Path) -> None:
    """A model in hours: check prints its sample time in hours, --duration is in hours, the
    table shows minutes and centimetres (the file's display)."""
    model = tmp_path / "tank.yaml"
    model.write_text(HOURS)
    (tmp_path / "tank_reference.csv").write_text("t,level\n0,1\n1,1.2\n")
    checked = CliRunner().invoke(main, ["check", str(model)])
    assert checked.exit_code == 0, checked.output
    assert "horizon       10  steps of 0.05 h (0.5 h)" in checked.output
    assert "states         1  level [m]" in checked.output
    beyond = CliRunner().invoke(main, ["simulate", str(model), "--duration", "2"])
    assert beyond.exit_code == 2
    assert "--duration 2 h is beyond the reference's last time 1 h" in beyond.output
    ran = CliRunner().invoke(main, ["simulate", str(model)])
    assert ran.exit_code == 0, ran.output
    assert "closed loop: tank, 21 steps (60 min)" in ran.output
    assert re.search(r"^level \[cm\] +\d", ran.output, re.M)
