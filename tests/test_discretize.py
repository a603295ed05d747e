"""Exact ZOH discretization of the affine model against two independent references."""

from __future__ import annotations

import numpy as np
import scipy.signal
from conftest import example, random_points
from scipy.integrate import solve_ivp

from slmpcgen.formulations.condensed import discretize, linearize

# Both references are exact up to rounding: cont2discrete uses the same expm of a different
# (non-augmented) block matrix; the RK45 integration runs at rtol = atol = 1e-13.
TOL = 1.0e-10


def test_matches_cont2discrete_zoh(example_name: str) -> None:
    spec, model = example(example_name)
    ts = spec.mpc.sample_time
    for x, u in random_points(example_name, 20, seed=3):
        lin = linearize(model, x, u)
        disc = discretize(lin, ts)
        # K_c is a constant input held over the sample: append it as an input column.
        b_aug = np.column_stack([lin.B_c, lin.K_c])
        a_d, b_d, *_ = scipy.signal.cont2discrete(
            (lin.A_c, b_aug, np.eye(spec.nx), np.zeros((spec.nx, spec.nu + 1))), ts,
            method="zoh")
        scale = max(1.0, np.linalg.norm(a_d))
        assert np.linalg.norm(disc.A_d - a_d) <= TOL * scale
        assert np.linalg.norm(disc.B_d - b_d[:, :spec.nu]) <= TOL * max(1.0, np.linalg.norm(b_d))
        assert np.linalg.norm(disc.K_d - b_d[:, spec.nu]) <= TOL * max(1.0, np.linalg.norm(b_d))


def test_matches_fine_integration_of_the_affine_model(example_name: str) -> None:
    spec, model = example(example_name)
    ts = spec.mpc.sample_time
    for x, u in random_points(example_name, 3, seed=4):
        lin = linearize(model, x, u)
        disc = discretize(lin, ts)
        rng = np.random.default_rng(5)
        x_start = x + 0.1 * rng.normal(size=spec.nx)
        u_held = u + 0.1 * rng.normal(size=spec.nu)
        sol = solve_ivp(lambda _t, s, lin=lin, u_held=u_held: lin.A_c @ s + lin.B_c @ u_held
                        + lin.K_c, (0.0, ts),
                        x_start, method="RK45", rtol=1e-13, atol=1e-13)
        exact = sol.y[:, -1]
        step = disc.A_d @ x_start + disc.B_d @ u_held + disc.K_d
        assert np.linalg.norm(step - exact) <= TOL * max(1.0, np.linalg.norm(exact))


def test_singular_state_matrix_is_handled(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A double integrator has A_c nilpotent (paper eq. 9 divides by A_c): the augmented
    exponential still gives the textbook result."""
    from slmpcgen.model.numeric import NumericModel
    from slmpcgen.model.spec import load_spec
    from slmpcgen.model.symbolic import build_symbolic

    path = tmp_path / "dint.yaml"
    path.write_text(
        "name: dint\nstates: [p, v]\ninputs: [a]\ndynamics: {p: v, v: a}\noutputs: {p: p}\n"
        "mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], input_rate_weights: [1]}\n")
    model = NumericModel(build_symbolic(load_spec(path)))
    lin = linearize(model, np.array([0.3, -0.2]), np.array([0.7]))
    assert np.linalg.matrix_rank(lin.A_c) == 1
    disc = discretize(lin, 0.1)
    np.testing.assert_allclose(disc.A_d, [[1.0, 0.1], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(disc.B_d, [[0.005], [0.1]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(disc.K_d, [0.0, 0.0], rtol=0, atol=1e-15)
