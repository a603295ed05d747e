"""Runtime parameters (issue 14): ``m: {value: 2.0, runtime: true, range: [1, 4]}``.

The parameter is a symbol of the symbolic model, an argument of every generated model function
(``p``, ``ws->p``) and of the numpy reference (:meth:`NumericModel.with_parameters`). The
independent references: the numpy model at the same parameter values (validate, every stage,
at the model file's values and at seeded draws in the ranges), and a closed loop in which the
payload changes mid-run, the C told by ``<name>_set_parameters`` and the numpy reference given
the same change.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.integrate import solve_ivp

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference

MODEL = """\
name: rp
parameters:
  m: {value: 2.0, runtime: true, range: [1.0, 4.0]}
  c: {value: 0.1, runtime: true}
  k: 0.3
states: [x, v]
inputs: [f]
definitions:
  e: m*v**2
dynamics:
  x: v
  v: f - c*v + k*sin(x)
mass_matrix:
  states: [v]
  matrix: [[m + 0.1*cos(x)]]
outputs:
  x: x
constraints:
  v: [-1, 1]
  e: [null, 3]
input_bounds:
  f: [-5, 5]
mpc:
  sample_time: 0.1
  horizon: 12
  output_weights: [10.0]
  input_rate_weights: [0.01]
simulation:
  initial_state: [0.5, 0]
  initial_input: [-0.3*sin(0.5)]
"""
REFERENCE = "t,x\n0,0.5\n0.5,1.5\n4,1.5\n"
pytest_plugins = ["pytester"]
TIGHT = SolverSettings(max_iter=200_000, eps_abs=1e-10, eps_rel=1e-10)


def _spec(tmp_path: Path) -> ModelSpec:
    (tmp_path / "rp.yaml").write_text(MODEL)
    (tmp_path / "rp_reference.csv").write_text(REFERENCE)
    return load_spec(tmp_path / "rp.yaml")


def test_runtime_parameters_are_read_and_declared(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    assert [(r.name, r.value, r.lower, r.upper) for r in spec.runtime_parameters] == [
        ("m", 2.0, 1.0, 4.0), ("c", 0.1, pytest.approx(0.08), pytest.approx(0.12))]
    assert dict(spec.parameters) == {"m": 2.0, "c": 0.1, "k": 0.3}
    model = build_symbolic(spec)
    assert [str(s) for s in model.p] == ["m", "c"]
    assert "c" in {str(s) for s in model.f.free_symbols}
    assert model.mass is not None and "m" in {str(s) for s in model.mass.free_symbols}
    folder = tmp_path / "gen"
    generate(spec, folder)
    header = (folder / "rp.h").read_text()
    assert "#define RP_NP 2      /* runtime parameters: m, c */" in header
    assert "int rp_set_parameters(rp_workspace *ws, const rp_real *p);" in header
    assert "const rp_real *p, rp_real *xdot);" in header
    source = (folder / "rp_model.c").read_text()
    assert "p[0]" in source and "p[1]" in source  # symbols, not the model file's numbers


def test_check_names_the_runtime_parameters(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["check", _spec(tmp_path).file])
    assert result.exit_code == 0, result.output
    assert "  runtime     parameters m, c (setters in rp.h)" in result.output


def test_validate_checks_every_stage_at_drawn_parameters(tmp_path: Path) -> None:
    """validate runs every check at the model file's values and at two seeded draws in the
    ranges (C and numpy given the same values), for both backends."""
    spec = _spec(tmp_path)
    for backend in ("active_set", "osqp"):
        folder = tmp_path / backend
        generate(spec, folder / "rp", backend=backend)
        result = CliRunner().invoke(main, ["validate", spec.file, "--points", "3",
                                           "--generated", str(folder / "rp")])
        assert result.exit_code == 0, result.output
        assert "all 30 checks passed" in result.output
        assert result.output.count("runtime parameters (seeded draw in the ranges): m = ") == 2


def _payload_loop(spec: ModelSpec, controller: object, numeric: NumericModel,
                  set_mass: object, steps: int = 40, at: int = 15, heavier: float = 3.2
                  ) -> np.ndarray:
    """A closed loop whose plant picks up a payload at step ``at`` (m: 2 -> ``heavier``); the
    controller is told with ``set_mass`` at the same step."""
    reference = load_reference(Path(spec.file).parent / "rp_reference.csv", spec, 4.0)
    x, u0 = initial_conditions(spec)
    controller.reset(u0)  # type: ignore[attr-defined]
    plant = numeric
    inputs = []
    for k in range(steps):
        if k == at:
            plant = numeric.with_parameters([heavier, 0.1])
            set_mass(heavier)  # type: ignore[operator]
        u = np.asarray(controller.step(x, reference.preview(k, spec.mpc.horizon)).u)  # type: ignore[attr-defined]
        inputs.append(u)
        x = solve_ivp(lambda _t, s, m=plant, a=u: m.dynamics(s, a),
                      (0.0, spec.mpc.sample_time), x, method="DOP853", rtol=1e-10,
                      atol=1e-10).y[:, -1]
    return np.array(inputs)


def test_payload_picked_up_mid_run_matches_the_reference(tmp_path: Path) -> None:
    """40 steps, the mass 2 -> 3.2 at step 15 on the plant and in both controllers: the C's
    inputs are the numpy reference's (OSQP at eps 1e-10: 1e-6), and differ from a C that is
    not told (by more than 0.01: the parameter reaches the QP)."""
    spec = _spec(tmp_path)
    numeric = NumericModel(build_symbolic(spec))
    generate(spec, tmp_path / "gen" / "rp")
    c = GeneratedController(tmp_path / "gen" / "rp", tmp_path / "build")

    def tell_c(mass: float) -> None:
        assert c.set_parameters([mass, 0.1]) == "ok"

    ours = _payload_loop(spec, c, numeric, tell_c)

    class Reference:
        def __init__(self) -> None:
            self.inner = ReferenceController(spec, model=numeric, solver=TIGHT)

        def reset(self, u_prev: np.ndarray) -> None:
            self.inner.reset(u_prev)

        def step(self, x: np.ndarray, preview: np.ndarray) -> object:
            return self.inner.step(x, preview)

    reference = Reference()

    def tell_reference(mass: float) -> None:
        u_prev = reference.inner.u_prev
        reference.inner = ReferenceController(spec, model=numeric.with_parameters([mass, 0.1]),
                                              solver=TIGHT)
        reference.inner.reset(u_prev)

    theirs = _payload_loop(spec, reference, numeric, tell_reference)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6)
    untold = GeneratedController(tmp_path / "gen" / "rp", tmp_path / "build2")
    blind = _payload_loop(spec, untold, numeric, lambda _m: None)
    assert np.abs(blind[15:] - ours[15:]).max() > 0.01


@pytest.mark.parametrize("bad", [[np.nan, 0.1], [2.0, np.inf], [-np.inf, 0.1]])
def test_set_parameters_refuses_non_finite_values(tmp_path: Path, bad: list[float]) -> None:
    spec = _spec(tmp_path)
    generate(spec, tmp_path / "gen" / "rp")
    c = GeneratedController(tmp_path / "gen" / "rp", tmp_path / "build")
    c.reset(initial_conditions(spec)[1])
    before = c.workspace_bytes()
    assert c.set_parameters(bad) == "err_argument"
    assert c.workspace_bytes() == before


def test_simulate_param_sets_controller_and_plant(tmp_path: Path) -> None:
    """simulate --param m=3: the C and the numpy reference run at m = 3 (plant too), so their
    trajectories agree (1e-2: the reference's OSQP at the file's eps 1e-5 against the exact
    active set, measured 2.9e-3 at two steps; the payload test above compares at eps 1e-10)
    and differ from the run at the file's m = 2 (measured 4.8); a constant or unknown name is
    a one-line error."""
    spec = _spec(tmp_path)
    runs = {}
    for controller, extra in (("c", ["--param", "m=3"]), ("reference", ["--param", "m=3"]),
                              ("c", [])):
        out = tmp_path / f"{controller}{len(extra)}.csv"
        result = CliRunner().invoke(main, ["simulate", spec.file, "--controller", controller,
                                           "--csv", str(out), *extra])
        assert result.exit_code == 0, result.output
        runs[(controller, bool(extra))] = np.genfromtxt(out, delimiter=",", names=True)
    np.testing.assert_allclose(runs[("c", True)]["f"], runs[("reference", True)]["f"],
                               rtol=0, atol=1e-2)
    assert np.abs(runs[("c", True)]["f"] - runs[("c", False)]["f"]).max() > 1.0
    for item, message in (("k=1", "'k' is a constant of the generated C"),
                          ("q=1", "'q' is not a parameter (runtime parameters: m, c)"),
                          ("m=nan", "must be finite")):
        bad = CliRunner().invoke(main, ["simulate", spec.file, "--param", item])
        assert bad.exit_code == 2 and message in bad.output, bad.output


def test_pytest_plugin_checks_the_drawn_parameters(pytester: pytest.Pytester) -> None:
    """``pytest --slmpcgen`` runs validate's rounds: the model file's values, then each seeded
    draw in the ranges (items ``<stage>[<class>-p1]``, ``-p2``), 30 items in all; a tolerance
    no draw can meet fails the draws' items too (they are checked, not skipped)."""
    (pytester.path / "rp.yaml").write_text(MODEL)
    result = pytester.runpytest("--slmpcgen", "rp.yaml", "--slmpcgen-points", "3", "-v")
    result.assert_outcomes(passed=30)
    out = result.stdout.str()
    for suffix in ("", "-p1", "-p2"):
        assert f"rp.yaml::qp[near{suffix}] PASSED" in out
        assert f"rp.yaml::solver[box{suffix}] PASSED" in out
    strict = pytester.runpytest("--slmpcgen", "rp.yaml", "--slmpcgen-points", "3",
                                "--slmpcgen-tol", "qp=1e-30", "-k", "qp")
    strict.assert_outcomes(failed=6, deselected=24)
