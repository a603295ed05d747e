"""``codegen.runtime: [weights, bounds]`` (issue 14): weights and bounds changed after
``<name>_init``, with setters that check their arguments.

The independent reference for a setter is the same model with the new values compiled in: its C
(and its numpy reference) must apply the same inputs as the runtime build after the setters.
A refused call must leave the workspace's bytes unchanged, and the next step must give the
input it gives without the call.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import SimulationResult, initial_conditions, load_reference, simulate

MODEL = """\
name: rt
parameters:
  m: 2.0
  c: 0.1
states: [x, v]
inputs: [f, g]
dynamics:
  x: v
  v: (f + 0.5*g - c*v)/m + 0.1*sin(x)
outputs:
  x: x
  v: v
constraints:
  v: [{v_lo}, {v_hi}]
  x: {{bounds: [-2, {x_hi}], soft: {{linear: 100, quadratic: 10}}}}
input_bounds:
  f: [{f_lo}, {f_hi}]
mpc:
  sample_time: 0.1
  horizon: 12
  output_weights: [{q0}, 0.1]
  input_rate_weights: [{r0}, 0.02]
  terminal_weights: [{qt0}, 2.0]
  input_weights: [{w0}, 0.2]
codegen:
  runtime: {runtime}
simulation:
  initial_state: [0.5, 0]
  initial_input: [0, 0]
"""
DEFAULT = dict(v_lo=-1, v_hi=1, x_hi=1.4, f_lo=-5, f_hi=5, q0=10.0, r0=0.01, qt0=50.0, w0=0.5)
#: Retuned: every weight kind and every bound kind changed, the speed limit made binding.
RETUNED = dict(v_lo=-0.4, v_hi=0.35, x_hi=1.3, f_lo=-1.5, f_hi=2.5, q0=30.0, r0=0.05, qt0=5.0,
               w0=0.1)
REFERENCE = "t,x,v,f_ref,g_ref\n0,0.5,0,0,0\n0.5,1.5,0,0.2,-0.1\n4,1.5,0,0.2,-0.1\n"
INF = 1e30  # beyond OSQP_INFTY: an absent side
TIGHT = SolverSettings(max_iter=200_000, eps_abs=1e-10, eps_rel=1e-10)


def _spec(tmp_path: Path, name: str, values: dict[str, float], runtime: str,
          formulation: str = "auto") -> ModelSpec:
    folder = tmp_path / name
    folder.mkdir()
    path = folder / "rt.yaml"
    path.write_text(MODEL.format(runtime=runtime, **values).replace(
        "  horizon: 12\n", f"  horizon: 12\n  formulation: {formulation}\n"))
    (folder / "rt_reference.csv").write_text(REFERENCE)
    return load_spec(path)


def _controller(tmp_path: Path, spec: ModelSpec, name: str, mode: str = "slmpc"
                ) -> GeneratedController:
    generate(spec, tmp_path / name / "gen" / "rt", mode=mode)  # type: ignore[arg-type]
    return GeneratedController(tmp_path / name / "gen" / "rt", tmp_path / name / "build")


def _retune(c: GeneratedController, values: dict[str, float]) -> list[str]:
    return [c.set_output_weights([values["q0"], 0.1]),
            c.set_input_rate_weights([values["r0"], 0.02]),
            c.set_terminal_weights([values["qt0"], 2.0]),
            c.set_input_weights([values["w0"], 0.2]),
            c.set_input_bounds([values["f_lo"], -INF], [values["f_hi"], INF]),
            c.set_constraint_bounds([values["v_lo"], -2.0], [values["v_hi"], values["x_hi"]])]


class _Switched:
    """A controller that is retuned by setters after its reset (from step ``at`` on)."""

    def __init__(self, c: GeneratedController, values: dict[str, float], at: int = 0) -> None:
        self.c, self.values, self.at, self.k = c, values, at, 0

    def reset(self, u_prev: Any) -> None:
        self.c.reset(u_prev)
        self.k = 0
        if self.at == 0:
            assert _retune(self.c, self.values) == ["ok"] * 6

    def step(self, x: Any, preview: Any) -> Any:
        if self.k == self.at and self.at > 0:
            assert _retune(self.c, self.values) == ["ok"] * 6
        self.k += 1
        return self.c.step(x, preview)


def _run(spec: ModelSpec, controller: Any) -> SimulationResult:
    numeric = NumericModel(build_symbolic(spec))
    reference = load_reference(Path(spec.file).parent / "rt_reference.csv", spec, 4.0)
    return simulate(spec, numeric, controller, reference, *initial_conditions(spec))


@pytest.mark.parametrize("mode", ["slmpc", "ltv"])
def test_setters_equal_the_values_compiled_in(tmp_path: Path, mode: str) -> None:
    """41 steps: the runtime build retuned by its setters applies the inputs of the build with
    the retuned values in the model file (the same arithmetic on the same numbers: 1e-12), the
    retuned speed limit binds, and without setters the runtime build is the plain one."""
    runtime = _spec(tmp_path, "runtime", DEFAULT, "[weights, bounds]")
    compiled = _spec(tmp_path, "compiled", RETUNED, "[]")
    plain = _spec(tmp_path, "plain", DEFAULT, "[]")
    ours = _run(runtime, _Switched(_controller(tmp_path, runtime, "runtime", mode), RETUNED))
    theirs = _run(compiled, _controller(tmp_path, compiled, "compiled", mode))
    assert ours.metrics.failures == 0 and theirs.metrics.failures == 0
    np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=1e-12)
    assert ours.x[:, 1].max() == pytest.approx(0.35, abs=0.02)  # the new speed limit binds
    assert np.all(ours.u[:, 0] <= 2.5) and np.all(ours.u[:, 0] >= -1.5)
    default = _run(runtime, _controller(tmp_path, runtime, "runtime2", mode))
    unchanged = _run(plain, _controller(tmp_path, plain, "plain", mode))
    np.testing.assert_allclose(default.u, unchanged.u, rtol=0, atol=1e-12)
    assert np.abs(default.u - ours.u).max() > 0.1  # the retuning did change the inputs


def test_sparse_bounds_made_an_equality_at_run_time(tmp_path: Path) -> None:
    """The sparse build (backend ipm) with the speed bound set to ``[0.2, 0.2]`` by the setter,
    the other values retuned: the inputs of the build with those values in the model file (the
    same arithmetic: 1e-12), every step solved, and the speed held at 0.2 from the first step
    on (to 1e-3: the controller's model is linearized, the plant is not)."""
    held = dict(RETUNED, v_lo=0.2, v_hi=0.2)
    runtime = _spec(tmp_path, "runtime", DEFAULT, "[weights, bounds]", "sparse")
    compiled = _spec(tmp_path, "compiled", held, "[]", "sparse")
    assert runtime.solver.backend == compiled.solver.backend == "ipm"
    ours = _run(runtime, _Switched(_controller(tmp_path, runtime, "runtime"), held))
    theirs = _run(compiled, _controller(tmp_path, compiled, "compiled"))
    assert ours.metrics.failures == 0 and theirs.metrics.failures == 0
    np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.x[1:, 1], 0.2, atol=1e-3)


def test_retuned_mid_run_matches_the_reference_given_the_same_change(tmp_path: Path) -> None:
    """Weights and bounds changed at step 15: the C follows the numpy reference controller that
    switches to the retuned model file at the same step. The reference's OSQP runs at eps 1e-10
    (at the file's 1e-5 it is 6e-3 away from the exact active set on this QP with a soft
    constraint, before any change): 1e-6."""
    runtime = _spec(tmp_path, "runtime", DEFAULT, "[weights, bounds]")
    compiled = _spec(tmp_path, "compiled", RETUNED, "[]")
    numeric = NumericModel(build_symbolic(runtime))

    class Reference:
        def __init__(self) -> None:
            self.k = 0
            self.inner = ReferenceController(runtime, model=numeric, solver=TIGHT)

        def reset(self, u_prev: Any) -> None:
            self.inner.reset(u_prev)
            self.k = 0

        def step(self, x: Any, preview: Any) -> Any:
            if self.k == 15:
                u_prev = self.inner.u_prev
                self.inner = ReferenceController(compiled, model=numeric, solver=TIGHT)
                self.inner.reset(u_prev)
            self.k += 1
            return self.inner.step(x, preview)

    ours = _run(runtime, _Switched(_controller(tmp_path, runtime, "runtime"), RETUNED, at=15))
    theirs = _run(runtime, Reference())
    np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=1e-6)
    assert np.abs(ours.u[16:, 0] - ours.u[15, 0]).max() > 0.05  # the change mattered


BAD_CALLS = [
    ("output_weights", ([np.nan, 0.1],)), ("output_weights", ([-1.0, 0.1],)),
    ("output_weights", ([np.inf, 0.1],)), ("input_rate_weights", ([0.0, 0.02],)),
    ("input_rate_weights", ([0.01, -0.02],)), ("terminal_weights", ([1.0, np.nan],)),
    ("input_weights", ([-0.1, 0.2],)),
    ("input_bounds", ([2.0, -INF], [1.0, INF])),  # lo > hi
    ("input_bounds", ([np.nan, -INF], [1.0, INF])),
    ("input_bounds", ([-1.0, -3.0], [1.0, INF])),  # g is unbounded in the file: no QP rows
    ("constraint_bounds", ([0.5, -2.0], [0.4, 1.4])),
    ("constraint_bounds", ([-1.0, np.nan], [1.0, 1.4])),
]


@pytest.mark.parametrize(("setter", "arguments"), BAD_CALLS)
def test_a_refused_call_changes_nothing(tmp_path: Path, setter: str,
                                        arguments: tuple[list[float], ...]) -> None:
    spec = _spec(tmp_path, "runtime", DEFAULT, "[weights, bounds]")
    c = _controller(tmp_path, spec, "runtime")
    twin = _controller(tmp_path, spec, "twin")
    x0, u0 = initial_conditions(spec)
    preview = load_reference(Path(spec.file).parent / "rt_reference.csv", spec, 4.0).preview(
        0, spec.mpc.horizon)
    for ctl in (c, twin):
        ctl.reset(u0)
        ctl.step(x0, preview)  # a solved step: the solver's hot-start state is in the workspace
    before = c.workspace_bytes()
    assert getattr(c, f"set_{setter}")(*arguments) == "err_argument"
    assert c.workspace_bytes() == before
    x1 = x0 + np.array([0.01, 0.02])
    assert np.array_equal(c.step(x1, preview).u, twin.step(x1, preview).u)


def test_setters_exist_only_when_asked(tmp_path: Path) -> None:
    spec = _spec(tmp_path, "plain", DEFAULT, "[weights]")
    c = _controller(tmp_path, spec, "plain")
    c.reset(initial_conditions(spec)[1])
    assert c.set_output_weights([1.0, 1.0]) == "ok"
    with pytest.raises(AttributeError, match="rt_set_input_bounds: not in this build"):
        c.set_input_bounds([-1, -INF], [1, INF])
    header = (tmp_path / "plain" / "gen" / "rt" / "rt.h").read_text()
    assert "rt_set_output_weights" in header and "rt_set_input_bounds" not in header


def test_check_prints_the_cost_terms_and_runtime_data(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from slmpcgen.cli import main

    spec = _spec(tmp_path, "checked", DEFAULT, "[bounds, weights]")
    result = CliRunner().invoke(main, ["check", spec.file])
    assert result.exit_code == 0, result.output
    assert ("  cost        Q, R, terminal weights at k+N, input weights; a row of r has 4 "
            "columns") in result.output
    assert "  runtime     weights, bounds (setters in rt.h)" in result.output
