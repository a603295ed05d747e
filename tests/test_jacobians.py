"""Jacobians of the symbolic model against central finite differences of the numeric model."""

from __future__ import annotations

import numpy as np
from conftest import example, random_points

# Central differences with step h = 1e-6 (1 + |z|) have truncation error ~h^2 |f'''| and
# rounding error ~eps |f| / h ~ 1e-10 relative: 1e-6 leaves two orders of margin either way.
RTOL = 1.0e-6


def central_difference(fn, x, u, wrt):  # type: ignore[no-untyped-def]
    z = x if wrt == "x" else u
    cols = []
    for j in range(len(z)):
        h = 1.0e-6 * (1.0 + abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        args_p = (zp, u) if wrt == "x" else (x, zp)
        args_m = (zm, u) if wrt == "x" else (x, zm)
        cols.append((fn(*args_p) - fn(*args_m)) / (2.0 * h))
    return np.column_stack(cols) if cols else np.zeros((0, 0))


def assert_close(exact: np.ndarray, approx: np.ndarray) -> None:
    scale = max(np.linalg.norm(exact), 1.0e-300)
    assert np.linalg.norm(exact - approx) <= RTOL * scale, (exact, approx)


def test_jacobians_match_finite_differences(example_name: str) -> None:
    spec, model = example(example_name)
    for x, u in random_points(example_name, 20, seed=1):
        dyn = model.linearize_dynamics(x, u)
        np.testing.assert_allclose(dyn.value, model.dynamics(x, u), rtol=1e-13, atol=1e-13)
        assert_close(dyn.jac_x, central_difference(model.dynamics, x, u, "x"))
        assert_close(dyn.jac_u, central_difference(model.dynamics, x, u, "u"))
        out = model.linearize_outputs(x, u)
        assert_close(out.jac_x, central_difference(model.outputs, x, u, "x"))
        assert_close(out.jac_u, central_difference(model.outputs, x, u, "u"))
        if spec.constraints:
            con = model.linearize_constraints(x, u)
            assert_close(con.jac_x, central_difference(model.constraints, x, u, "x"))
            assert_close(con.jac_u, central_difference(model.constraints, x, u, "u"))


def test_mass_matrix_dynamics_solve_the_manipulator_equation(example_name: str) -> None:
    """M(x) * d/dt x_S equals the right-hand side entries (checked with a separate solve)."""
    spec, model = example(example_name)
    if spec.mass_matrix is None:
        return
    sym = model.model
    import sympy as sp

    mass = sp.lambdify([*sym.x, *sym.u], sym.mass, "numpy")
    rhs = sp.lambdify([*sym.x, *sym.u], sym.f, "numpy")
    idx = list(sym.mass_index)
    for x, u in random_points(example_name, 5, seed=2):
        m = np.asarray(mass(*x, *u), dtype=float)
        f = np.asarray(rhs(*x, *u), dtype=float).ravel()
        xdot = model.dynamics(x, u)
        np.testing.assert_allclose(m @ xdot[idx], f[idx], rtol=1e-12, atol=1e-12)
