"""Mode "ltv" in the generated C against its numpy reference
(slmpcgen/formulations/condensed_ltv.py), stage by stage.

At seeded points of every example, cold (no plan) and warm (a random plan around the point),
with the exact intervals and (two examples) with RK4: every interval's discretization, the
operating points (xbar, ubar), the output and constraint blocks and free responses, and the
condensed QP equal :func:`slmpcgen.formulations.condensed_ltv.build_ltv_qp` to 1e-10 relative (the
issue's bound; the
same sums in another order, measured ~5e-15). The plan a C step leaves equals the reference's
:func:`~slmpcgen.formulations.condensed_ltv.plan_from` of the same solution. Closed loop on VSA:
the generated LTV
controller tracks as its reference (psi RMSE within 1e-3 deg) and better than SLMPC.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Generic, TypeVar, cast

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import CONDENSED_EXAMPLES, EXAMPLES, example, random_points, reference_closed_loop

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import OSQP_INFTY
from slmpcgen.formulations.condensed_ltv import (
    LtvReferenceController,
    LtvStepResult,
    Plan,
    build_ltv_qp,
    plan_from,
)
from slmpcgen.formulations.condensed_sqp import SqpStepResult
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

#: Relative to each array's largest finite entry (the issue: 1e-10).
RTOL = 1e-10


def _rel(ours: np.ndarray, ref: np.ndarray, *terms: np.ndarray) -> float:
    """Largest difference relative to the largest finite entry of ``ref`` or of the ``terms``
    it is a difference of (q is ``Y'Q yf - Y'Q r``: near an equilibrium it is ~0 while its
    terms are not, and its rounding is that of the terms, as in slmpcgen.tools.validate)."""
    ref = np.clip(ref, -OSQP_INFTY, OSQP_INFTY)
    finite = np.abs(ref) < OSQP_INFTY
    scale = max([float(np.abs(ref[finite]).max(initial=0.0)),
                 *(float(np.abs(t).max(initial=0.0)) for t in terms), 1e-300])
    return float(np.abs(ours - ref).max(initial=0.0)) / scale


def _q_terms(layout: object, pred: object, preview: np.ndarray) -> tuple[np.ndarray, ...]:
    dense = pred.dense()  # type: ignore[attr-defined]
    weights = np.tile(layout.output_weights, layout.horizon)  # type: ignore[attr-defined]
    return (dense.Sy.T @ (weights * dense.y_free),
            dense.Sy.T @ (weights * np.asarray(preview).reshape(-1)))


#: Every example with the exact intervals, and two with mpc.integrator: rk4 (RK4 steps).
BUILDS: tuple[tuple[str, str, int], ...] = (
    *((name, "exact", 1) for name in CONDENSED_EXAMPLES),
    ("vsa_reaction_wheel", "rk4", 2), ("cartpole", "rk4", 1))


@pytest.fixture(scope="module", params=BUILDS, ids=[f"{n}-{i}{s}" for n, i, s in BUILDS])
def built(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
          ) -> tuple[str, ModelSpec, GeneratedController]:
    name, integrator, steps = request.param
    base, _ = example(name)
    spec = replace(base, mpc=replace(base.mpc, mode="ltv", integrator=integrator,
                                     rk4_steps=steps))
    root = tmp_path_factory.mktemp(f"ltv_{name}_{integrator}")
    folder = generate(spec, root / spec.name).folder
    return name, spec, GeneratedController(folder, root / "build")


def test_ltv_stages_match_the_reference(
        built: tuple[str, ModelSpec, GeneratedController]) -> None:
    """Cold and along a plan from a predicted state: every interval's A_d, B_d, K_d, the
    operating points, the prediction and the QP, for both integrators."""
    name, spec, c = built
    _, model = example(name)
    layout = make_layout(spec)
    n, nu, nx = layout.horizon, layout.nu, layout.nx
    assert c.ltv
    rng = np.random.default_rng(17)
    worst = 0.0
    for k, (x, u) in enumerate(random_points(name, 6, seed=18)):
        preview = np.tile(model.outputs(x, u), (n, 1)) + rng.normal(size=(n, spec.ny)) * 0.05
        plan = seeded_plan(rng, layout, x, u) if k % 2 else None
        points, _, discs, pred, qp = build_ltv_qp(layout, model, x, u, preview, plan)
        c.reset(u)
        c.set_plan(plan)
        ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
        checks = {
            "xbar": (c._ws("xbar", n * nx, (n, nx)), points.x),
            "ubar": (c._ws("ubar", n * nu, (n, nu)), points.u),
            "A_d": (c._ws("ad", n * nx * nx, (n, nx, nx)), np.array([d.A_d for d in discs])),
            "B_d": (c._ws("bd", n * nx * nu, (n, nx, nu)), np.array([d.B_d for d in discs])),
            "K_d": (c._ws("kd", n * nx, (n, nx)), np.array([d.K_d for d in discs])),
            "xfree": (c._ws("xfree", n * nx, (n, nx)), pred.x_free),
            "yerr": (c._ws("yerr", n * spec.ny, (n, spec.ny)), pred.y_free - preview),
            **{f: (getattr(ours, f), getattr(qp, f)) for f in ("P", "q", "A", "l", "u")},
        }
        if layout.ng:
            checks["gfree"] = (c._ws("gfree", n * layout.ng, (n, layout.ng)), pred.g_free)
        ybl = c._ws("ybl", c.n_blocks * spec.ny * nu).reshape(c.n_blocks, spec.ny, nu)
        for i in range(1, n + 1):
            for l in range(i):
                checks[f"Y[{i},{l}]"] = (ybl[c.block_of(i, l)], pred.y_blocks[i - 1, l])
        for what, (a, b) in checks.items():
            err = _rel(np.asarray(a), np.asarray(b))
            worst = max(worst, err)
            assert err <= RTOL, (name, k, what, err)
    print(f"\n{name}: LTV C vs reference, worst relative error {worst:.2e}")


def seeded_plan(rng: np.random.Generator, layout: QpLayout, x: np.ndarray,
                u: np.ndarray) -> Plan:
    """A plan around ``u`` (random increments of 2 % of ``1 + |u|``, clipped) whose predicted
    state is off the measurement ``x`` by 1 % of ``1 + |x|``: the intervals start there, the
    free response at ``x``."""
    steps = rng.normal(size=(layout.horizon, layout.nu)) * 0.02 * (1 + np.abs(u))
    return Plan(u=np.clip(u + np.cumsum(steps, axis=0), layout.u_lower, layout.u_upper),
                x_next=x + 0.01 * (1 + np.abs(x)) * rng.normal(size=layout.nx))


def test_the_plan_a_step_leaves(built: tuple[str, ModelSpec, GeneratedController]) -> None:
    name, spec, c = built
    _, model = example(name)
    layout = make_layout(spec)
    x, u = initial_conditions(spec)  # a feasible point of every example
    preview = np.tile(model.outputs(x, u) + 0.01, (layout.horizon, 1))
    c.reset(u)
    assert c.plan() is None  # init: no plan, the first step is cold
    out = c.step(x, preview)
    assert out.status == "solved"
    du = c._ws("du", layout.n_var)[: layout.n_du]
    first = build_ltv_qp(layout, model, x, u, preview, None)[2][0]  # the cold interval 0
    expected = plan_from(du, u, np.asarray(layout.u_lower), np.asarray(layout.u_upper), x,
                         first)
    plan = c.plan()
    assert plan is not None
    np.testing.assert_allclose(plan.u, expected.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.u, plan.u[0], rtol=0, atol=1e-12)
    # the state it predicts at k+1, where the next step's intervals start (1e-10 of its scale)
    np.testing.assert_allclose(plan.x_next, expected.x_next, rtol=0,
                               atol=RTOL * max(1.0, float(np.max(np.abs(expected.x_next)))))


def test_ltv_closed_loop_tracks_like_its_reference_and_beats_slmpc(tmp_path: Path) -> None:
    spec, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    folder = generate(spec, tmp_path / spec.name, mode="ltv").folder
    ours = simulate(spec, model, GeneratedController(folder, tmp_path / "build"), reference,
                    x0, u0)
    theirs = simulate(spec, model, LtvReferenceController(spec, model=model), reference, x0, u0)
    slmpc = reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv")
    ltv_c, ltv_ref, sl = (float(np.degrees(r.metrics.rmse[0])) for r in (ours, theirs, slmpc))
    print(f"\nVSA psi RMSE: LTV C {ltv_c:.4f} deg, LTV reference {ltv_ref:.4f} deg, "
          f"SLMPC reference {sl:.4f} deg; LTV C step median "
          f"{ours.metrics.step_seconds_median * 1e6:.0f} us (cffi)")
    assert ours.metrics.failures == 0
    assert abs(ltv_c - ltv_ref) <= 1e-3
    assert ltv_c <= sl


def test_mode_from_the_model_file_and_the_command_line(tmp_path: Path) -> None:
    text = (EXAMPLES / "cartpole.yaml").read_text()
    assert "\nmpc:\n" in text
    model = tmp_path / "cartpole.yaml"
    model.write_text(text.replace("\nmpc:\n", "\nmpc:\n  mode: ltv\n", 1))
    assert load_spec(model).mpc.mode == "ltv"
    runner = CliRunner()
    for args, ltv in (([], "1"), (["--mode", "slmpc"], "0")):
        out = tmp_path / f"out{ltv}"
        result = runner.invoke(main, ["build", str(model), "-o", str(out), *args])
        assert result.exit_code == 0, result.output
        assert f"#define CARTPOLE_LTV {ltv} " in (out / "cartpole.h").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("\nmpc:\n", "\nmpc:\n  mode: nmpc\n", 1))
    result = runner.invoke(main, ["check", str(bad)])
    assert result.exit_code == 2
    assert result.output.strip().endswith(
        "mpc.mode: unknown mode 'nmpc' (allowed: slmpc, ltv, sqp)")


Result = TypeVar("Result", LtvStepResult, SqpStepResult)


class _Recorder(Generic[Result]):
    """A reference along a plan (LTV, or SQP) in a closed loop, keeping what each step saw
    and built: ``_Recorder[LtvStepResult](LtvReferenceController(...))``."""

    def __init__(self, inner: LtvReferenceController) -> None:
        self.inner = inner
        self.seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, Plan | None, Result]] = []

    def reset(self, u_prev: np.ndarray) -> None:
        self.inner.reset(u_prev)

    def step(self, x: np.ndarray, preview: np.ndarray) -> Result:
        u_prev, plan = self.inner.u_prev.copy(), self.inner.plan
        result = cast(Result, self.inner.step(x, preview))
        self.seen.append((np.array(x), np.array(preview), u_prev, plan, result))
        return result


def test_ltv_qp_at_recorded_closed_loop_states(tmp_path: Path) -> None:
    """The issue's check: at states (and plans) of the reference LTV closed loop, through the
    first transient with constraints active, the C's QP is the reference's to 1e-10."""
    spec, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, 3.0)
    x0, u0 = initial_conditions(spec)
    recorder = _Recorder[LtvStepResult](LtvReferenceController(spec, model=model))
    simulate(spec, model, recorder, reference, x0, u0)
    folder = generate(spec, tmp_path / spec.name, mode="ltv").folder
    c = GeneratedController(folder, tmp_path / "build")
    worst, warm = 0.0, 0
    for x, preview, u_prev, plan, result in recorder.seen[::10]:
        qp = result.qp
        c.reset(u_prev)
        c.set_plan(plan)
        warm += plan is not None
        ours = c.condense(x, preview, layout.p_pattern(), layout.a_pattern())
        pred = build_ltv_qp(layout, model, x, u_prev, preview, plan)[3]
        for name in ("P", "q", "A", "l", "u"):
            terms = _q_terms(layout, pred, preview) if name == "q" else ()
            err = _rel(getattr(ours, name), getattr(qp, name), *terms)
            worst = max(worst, err)
            assert err <= RTOL, (name, err)
    assert warm >= 25  # the plans of the closed loop, not cold starts
    print(f"\nLTV QP at {len(recorder.seen[::10])} recorded states: worst {worst:.2e}")
