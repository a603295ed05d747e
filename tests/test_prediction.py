"""Prediction matrices and the condensed QP against step-by-step simulation and closed forms."""

from __future__ import annotations

import numpy as np
from conftest import example, random_points

from slmpcgen.formulations.condensed import (
    ReferenceController,
    condense,
    discretize,
    linearize,
    predict,
)
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import SolverSettings
from slmpcgen.tools.simulate import initial_conditions

TOL = 1.0e-10


def test_prediction_reproduces_step_by_step_simulation(example_name: str) -> None:
    spec, model = example(example_name)
    layout = make_layout(spec)
    n, nu = layout.horizon, layout.nu
    rng = np.random.default_rng(6)
    for x, u_prev in random_points(example_name, 5, seed=7):
        lin = linearize(model, x, u_prev)
        disc = discretize(lin, spec.mpc.sample_time)
        pred = predict(layout, lin, disc, x, u_prev)
        du = 0.05 * rng.normal(size=n * nu)
        # explicit simulation of the discrete affine model
        u_seq = u_prev + np.cumsum(du.reshape(n, nu), axis=0)
        state, xs, ys, gs = x, [], [], []
        for i in range(1, n + 1):
            state = disc.A_d @ state + disc.B_d @ u_seq[i - 1] + disc.K_d
            held = u_seq[i - 1]  # the input acting over the interval ending at step i
            xs.append(state)
            ys.append(lin.C_c @ state + lin.D_c @ held + lin.y_c)
            gs.append(lin.G_c @ state + lin.H_c @ held + lin.g_c)
        for S, free, direct in ((pred.Sx, pred.x_free, xs), (pred.Sy, pred.y_free, ys),
                                (pred.Sg, pred.g_free, gs)):
            expected = np.concatenate(direct) if direct else np.zeros(0)
            got = S @ du + free
            assert np.linalg.norm(got - expected) <= TOL * max(1.0, np.linalg.norm(expected))


# The affine models must be the first-order Taylor expansion of the nonlinear functions at the
# operating point. Their error at (x + h dx, u + h du) is E(h) = b h^2 + c h^3 + ... for the
# tangent; the Richardson combination 4 E(h/2) - E(h) removes the h^2 term and leaves -c h^3 / 2,
# while a constant off by d leaves 3 d and a Jacobian off by J' leaves -h J' [dx; du]. At h = 1e-4
# on unit-size random directions the combination measured at most 3.4e-12 of the size of the
# terms (sea_arm's dynamics; it scales as h^3 from h = 1e-2, so rounding is below it): 1e-10
# leaves a margin of 30 and sees a constant off by 3e-11 of the terms (1e-6 on the VSA's K_c).
TAYLOR_STEP = 1.0e-4
TAYLOR_RTOL = 1.0e-10


def test_affine_maps_are_first_order_taylor_expansions(example_name: str) -> None:
    """A_c, B_c, K_c; C_c, D_c, y_c; G_c, H_c, g_c against the nonlinear dynamics, outputs and
    constraint functions evaluated at nearby points (not at the operating point, where
    ``K_c = F - A_c x - B_c u`` and the others hold by their definition)."""
    spec, model = example(example_name)
    rng = np.random.default_rng(13)
    for x, u in random_points(example_name, 5, seed=8):
        lin = linearize(model, x, u)
        dx, du = rng.normal(size=spec.nx), rng.normal(size=spec.nu)
        maps = (("dynamics", model.dynamics, lin.A_c, lin.B_c, lin.K_c),
                ("outputs", model.outputs, lin.C_c, lin.D_c, lin.y_c),
                ("constraints", model.constraints, lin.G_c, lin.H_c, lin.g_c))
        for name, fn, jac_x, jac_u, const in maps:
            if const.size == 0:
                continue
            far, near = (fn(x + h * dx, u + h * du)
                         - (jac_x @ (x + h * dx) + jac_u @ (u + h * du) + const)
                         for h in (TAYLOR_STEP, TAYLOR_STEP / 2))
            terms = (np.linalg.norm(fn(x, u)) + np.linalg.norm(jac_x @ x)
                     + np.linalg.norm(jac_u @ u) + np.linalg.norm(const) + 1.0)
            third = np.linalg.norm(4.0 * near - far)
            assert third <= TAYLOR_RTOL * terms, (name, third / terms)


def test_cost_equals_the_definition(example_name: str) -> None:
    """1/2 du'P du + q'du + const equals 1/2 (e'Qe + du'R du) for random du."""
    spec, model = example(example_name)
    layout = make_layout(spec)
    n = layout.horizon
    rng = np.random.default_rng(9)
    for x, u_prev in random_points(example_name, 3, seed=10):
        lin = linearize(model, x, u_prev)
        pred = predict(layout, lin, discretize(lin, spec.mpc.sample_time), x, u_prev)
        preview = rng.normal(size=(n, layout.ny))
        qp = condense(layout, pred, preview, u_prev)
        qd = np.tile(layout.output_weights, n)
        rd = np.tile(layout.input_rate_weights, n)
        e0 = pred.y_free - preview.ravel()
        for _ in range(3):
            du = rng.normal(size=layout.n_var)
            e = pred.Sy @ du + e0
            direct = 0.5 * (e @ (qd * e) + du @ (rd * du))
            via_qp = 0.5 * du @ qp.P @ du + qp.q @ du + 0.5 * e0 @ (qd * e0)
            assert abs(direct - via_qp) <= 1e-9 * max(1.0, abs(direct))


def test_unconstrained_solution_equals_closed_form(example_name: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Without constraints OSQP's minimizer is -P^-1 q (the paper's -G^-1 W)."""
    _, model = example(example_name)
    free = _without_constraints(example_name, tmp_path)
    controller = ReferenceController(free, solver=SolverSettings(max_iter=100_000,
                                                                 eps_abs=1e-12, eps_rel=1e-12))
    x0, u0 = initial_conditions(free)
    rng = np.random.default_rng(11)
    for x, u_prev in random_points(example_name, 3, seed=12):
        controller.reset(u_prev)
        preview = np.tile(model.outputs(x0, u0), (free.mpc.horizon, 1)) + 0.1 * rng.normal(
            size=(free.mpc.horizon, free.ny))
        result = controller.step(x, preview)
        closed = -np.linalg.solve(result.qp.P, result.qp.q)
        assert result.status == "solved"
        assert np.linalg.norm(result.du - closed) <= 1e-8 * max(1.0, np.linalg.norm(closed))


def _without_constraints(name: str, tmp_path):  # type: ignore[no-untyped-def]
    import yaml
    from conftest import EXAMPLES

    from slmpcgen.model.spec import load_spec

    data = yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text())
    data.pop("constraints", None)
    data.pop("input_bounds", None)
    path = tmp_path / f"{name}_free.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_spec(path)
