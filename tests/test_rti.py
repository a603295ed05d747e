"""Modes ltv and sqp (issue 15): the real-time-iteration split and the RK4 integrator.

The independent references:
* RK4's sensitivities against central finite differences of the RK4 map itself, and its state
  against a DOP853 integration of the nonlinear model at rtol 1e-12 (the accuracy it is
  documented with, beside the exponential Euler step of ``mpc.integrator: exact``);
* the generated C's RK4 intervals and QP against the numpy reference: in tests/test_c_ltv.py,
  with the exact ones;
* ``<name>_prepare`` then ``<name>_feedback`` against the numpy LTV step at the states, inputs
  and plans of a reference closed loop (the prepare saw none of the measurement), and against
  ``<name>_step`` input for input; a setter between the phases, a failing prepare and a cold
  start behave as documented in the header.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import EXAMPLES, example, random_points
from scipy.integrate import solve_ivp
from test_c_ltv import _Recorder

from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed_ltv import (
    LtvReferenceController,
    LtvStepResult,
    Plan,
    interval,
)
from slmpcgen.formulations.integrators import rk4_discretize
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import ModelSpec, SolverSettings
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

#: OSQP where its answer is the QP's to ~1e-9, so that C (exact active set) and reference agree.
TIGHT = SolverSettings(max_iter=200_000, eps_abs=1e-11, eps_rel=1e-11)


def _mode(spec: ModelSpec, mode: str = "ltv", integrator: str = "exact",
          steps: int = 1) -> ModelSpec:
    return replace(spec, mpc=replace(spec.mpc, mode=mode, integrator=integrator,
                                     rk4_steps=steps))


def _controller(spec: ModelSpec, tmp_path: Path, name: str, **kwargs: Any
                ) -> GeneratedController:
    folder = generate(spec, tmp_path / name / spec.name, **kwargs).folder
    return GeneratedController(folder, tmp_path / name / "build")


@pytest.mark.parametrize("steps", [1, 3])
def test_rk4_sensitivities_are_its_derivatives(steps: int) -> None:
    """A_d, B_d of rk4_discretize against central differences of the map phi (step 1e-6 of
    each variable's size): the truncation error is ~1e-12 and the rounding ~1e-10 of phi's
    scale, so 1e-7 of each matrix's scale separates a wrong chain rule (order 1) from them."""
    spec, model = example("vsa_reaction_wheel")
    ts = spec.mpc.sample_time
    for x, u in random_points("vsa_reaction_wheel", 4, seed=31):
        disc, phi = rk4_discretize(model, x, u, ts, steps)
        z = np.concatenate([x, u])
        jac = np.zeros((spec.nx, z.size))
        for j in range(z.size):
            h = 1e-6 * (1 + abs(z[j]))
            plus, minus = z.copy(), z.copy()
            plus[j] += h
            minus[j] -= h
            up = rk4_discretize(model, plus[:spec.nx], plus[spec.nx:], ts, steps)[1]
            down = rk4_discretize(model, minus[:spec.nx], minus[spec.nx:], ts, steps)[1]
            jac[:, j] = (up - down) / (2 * h)
        for ours, fd in ((disc.A_d, jac[:, :spec.nx]), (disc.B_d, jac[:, spec.nx:])):
            assert np.abs(ours - fd).max() <= 1e-7 * max(1.0, np.abs(fd).max())
        # the affine form reproduces the map at the point
        np.testing.assert_allclose(disc.A_d @ x + disc.B_d @ u + disc.K_d, phi, rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(phi).max()))


def test_rk4_accuracy_against_the_exact_one() -> None:
    """One interval of the VSA model (10 ms, the input held) from states of the reference
    closed loop, against the ODE's solution (DOP853, rtol 1e-12): RK4 with one step is as
    close as the exponential Euler step of mpc.integrator: exact (which is exact on the
    linear part, and VSA is mildly nonlinear over 10 ms), and RK4 with 4 steps ~4^4 = 256
    times closer (fourth order). Errors relative to each state's largest magnitude over the
    points; measured medians 4.0e-7 (exponential Euler), 2.6e-7 (RK4), 1.1e-9 (RK4 x 4),
    worst 3.4e-4, 3.0e-5 and 8.4e-8: in the transients RK4 is ~10 times closer."""
    spec, model = example("vsa_reaction_wheel")
    ts = spec.mpc.sample_time
    loop = simulate(spec, model, LtvReferenceController(spec, model=model),
                    load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 4.0),
                    *initial_conditions(spec))
    states, inputs = loop.x[:-1:8], loop.u[::8]
    scale = np.maximum(np.abs(loop.x).max(axis=0), 1e-3)
    errors: dict[str, list[float]] = {"exact": [], "rk4": [], "rk4x4": []}
    for x, u in zip(states, inputs):
        truth = solve_ivp(lambda _t, s, u=u: model.dynamics(s, u), (0.0, ts), x,
                          method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        for key, (integrator, steps) in {"exact": ("exact", 1), "rk4": ("rk4", 1),
                                         "rk4x4": ("rk4", 4)}.items():
            following = interval(model, ts, x, u, integrator, steps)[2]
            errors[key].append(float(np.max(np.abs(following - truth) / scale)))
    median = {k: float(np.median(v)) for k, v in errors.items()}
    print("\none-interval state error, median relative: " +
          ", ".join(f"{k} {v:.1e}" for k, v in median.items()))
    print("worst: " + ", ".join(f"{k} {max(v):.1e}" for k, v in errors.items()))
    assert median["rk4"] <= median["exact"]
    assert median["rk4x4"] < median["rk4"] / 100
    assert max(errors["rk4"]) < max(errors["exact"]) / 5
    assert max(errors["rk4"]) < 1e-4


@pytest.mark.parametrize("integrator", ["exact", "rk4"])
def test_prepare_then_feedback_is_the_reference_step(integrator: str, tmp_path: Path) -> None:
    """At the states, inputs and plans of 1.5 s of the numpy LTV closed loop (through the first
    reference step, constraints active): prepare with the plan alone, then feedback with the
    measurement, gives the reference's input to 1e-6 of the bound (the C's exact active set
    against OSQP at 1e-11); the plan's predicted state is where the prepare started."""
    base, model = example("vsa_reaction_wheel")
    spec = _mode(base, integrator=integrator)
    recorder = _Recorder[LtvStepResult](LtvReferenceController(spec, model=model,
                                                               solver=TIGHT))
    simulate(spec, model, recorder, load_reference(EXAMPLES / "vsa_reference_16s.csv", spec,
                                                   1.5), *initial_conditions(spec))
    c = _controller(spec, tmp_path, integrator)
    layout = make_layout(spec)
    warm = 0
    for x, preview, u_prev, plan, result in recorder.seen[::6]:
        c.reset(u_prev)
        c.set_plan(plan)
        assert c.prepare() == "solved"
        assert int(c.ws.prepared[0]) == (0 if plan is None else 1)
        if plan is not None:
            warm += 1
            np.testing.assert_array_equal(c._ws("xbar", layout.nx), plan.x_next)
        out = c.feedback(x, preview)
        assert out.status == "solved"
        np.testing.assert_allclose(out.u, result.u, rtol=0, atol=1e-6 * 3.1)
        assert int(c.ws.prepared[0]) == 0  # consumed
    assert warm >= 20


def test_step_is_prepare_then_feedback(tmp_path: Path) -> None:
    """Closed loops of the same C (mode sqp, K = 2) through <name>_step, through prepare and
    feedback, and through feedback alone (it prepares itself): the same inputs, bit for bit
    (the same operations on the same data in one process), every step solved."""
    base, model = example("vsa_reaction_wheel")
    spec = replace(_mode(base, mode="sqp"), mpc=replace(_mode(base, mode="sqp").mpc,
                                                        sqp_iterations=2))
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 1.0)
    x0, u0 = initial_conditions(spec)
    c = _controller(spec, tmp_path, "sqp")
    stepped = simulate(spec, model, c, reference, x0, u0)

    class Split:
        def __init__(self, prepare: bool) -> None:
            self.prepare = prepare

        def reset(self, u_prev: np.ndarray) -> None:
            c.reset(u_prev)

        def step(self, x: np.ndarray, preview: np.ndarray) -> Any:
            if self.prepare:
                c.prepare()
            return c.feedback(x, preview)

    for prepare in (True, False):
        split = simulate(spec, model, Split(prepare), reference, x0, u0)
        np.testing.assert_array_equal(split.u, stepped.u)
    assert stepped.metrics.failures == 0


def test_a_setter_between_the_phases_counts_at_once(tmp_path: Path) -> None:
    """codegen.runtime: weights, mode ltv: weights set after prepare make that feedback
    prepare again, so it equals the step with the weights set before; and they do change the
    input (the test can fail)."""
    base, model = example("vsa_reaction_wheel")
    spec = _mode(base)
    spec = replace(spec, codegen=replace(spec.codegen, runtime=("weights",)))
    c = _controller(spec, tmp_path, "weights")
    x, u = initial_conditions(spec)
    n = spec.mpc.horizon
    preview = np.tile(model.outputs(x, u) + np.array([0.01, 0.0]), (n, 1))  # no input bound hit
    heavier = np.array(spec.mpc.output_weights) * [0.01, 1.0]

    def second_input(between: bool | None) -> np.ndarray:
        c.reset(u)
        c.step(x, preview)  # a plan
        if between is False:
            assert c.set_output_weights(heavier) == "ok"
        c.prepare()
        if between:
            assert c.set_output_weights(heavier) == "ok"
        return np.asarray(c.feedback(x, preview).u)

    after, before, unchanged = second_input(True), second_input(False), second_input(None)
    np.testing.assert_array_equal(after, before)
    assert np.abs(after - unchanged).max() > 1e-3


def test_a_failed_prepare_and_a_cold_start(tmp_path: Path) -> None:
    """A plan whose predicted state overflows the model: prepare returns err_nonfinite, and
    the feedback tries once more cold, from the measurement at the held input: the input of a
    cold step from there, solved. A measurement the model overflows at fails both ways: the
    error, the held input, no plan. Without a plan prepare does nothing (ok, nothing
    prepared)."""
    base, model = example("vsa_reaction_wheel")
    spec = _mode(base)
    c = _controller(spec, tmp_path, "fail")
    x, u = initial_conditions(spec)
    n = spec.mpc.horizon
    preview = np.tile(model.outputs(x, u), (n, 1))
    c.reset(u)
    assert c.prepare() == "solved" and int(c.ws.prepared[0]) == 0  # cold: nothing to do
    assert c.feedback(x, preview).status == "solved"
    plan = c.plan()
    assert plan is not None
    held = c.u_prev.copy()
    c.reset(held)
    cold = c.step(x, preview)  # what a cold step from here gives
    c.reset(held)
    c.set_plan(Plan(u=plan.u, x_next=np.full(spec.nx, 1e200)))
    assert c.prepare() == "err_nonfinite"
    out = c.feedback(x, preview)
    assert out.status == "solved"
    np.testing.assert_array_equal(out.u, cold.u)
    # overflowing at the measurement too: the error, the held input, no plan
    c.reset(held)
    c.set_plan(Plan(u=plan.u, x_next=np.full(spec.nx, 1e200)))
    c.prepare()
    far = np.full(spec.nx, 1e200)
    out = c.feedback(far, preview)
    assert out.status == "err_nonfinite"
    layout = make_layout(spec)
    np.testing.assert_array_equal(out.u, np.clip(held, layout.u_lower, layout.u_upper))
    assert c.plan() is None
    assert c.step(x, preview).status == "solved"


@pytest.mark.parametrize("mode", ["ltv", "sqp"])
def test_float32_follows_double(mode: str, tmp_path: Path) -> None:
    """The float32 build of modes ltv and sqp (RK4) on 1 s of the VSA reference: every step
    solved and within 2e-3 of the bound (3.1 A) of the double build's inputs (float's 6e-8
    rounding through a QP of condition ~1e5, measured 4e-4)."""
    base, model = example("vsa_reaction_wheel")
    spec = _mode(base, mode=mode, integrator="rk4")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 1.0)
    x0, u0 = initial_conditions(spec)
    loops = {real: simulate(spec, model, _controller(spec, tmp_path, real, real=real),
                            reference, x0, u0) for real in ("double", "float")}
    assert all(loop.metrics.failures == 0 for loop in loops.values())
    gap = float(np.abs(loops["float"].u - loops["double"].u).max())
    print(f"\n{mode}: |u_float32 - u_double| max {gap:.1e} A")
    assert gap <= 2e-3 * 3.1
