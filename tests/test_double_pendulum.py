"""The double inverted pendulum on a cart (examples/double_pendulum.yaml, issue 13): do-mpc's DIP
example, whose upright equilibrium the condensed formulation cannot hold over 100 steps.

Independent references: the Lagrange equations written out in numpy from the kinematics of the
two links (not from the model file), energy conservation of the unforced motion, and the
unstable poles the issue gives (+10.6 and +4.5 rad/s), found from a finite-difference Jacobian
of the numeric dynamics (not from the symbolic Jacobian).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, csv_mismatch, example
from scipy.integrate import solve_ivp

from slmpcgen.cli import main
from slmpcgen.model.numeric import initial_conditions
from slmpcgen.tools.simulate import load_reference

NAME = "double_pendulum"
MODEL = EXAMPLES / f"{NAME}.yaml"
REFERENCE = EXAMPLES / f"{NAME}_reference.csv"

# do-mpc's examples/DIP/template_model.py
M0, M1, M2, L1, L2, G = 0.6, 0.2, 0.2, 0.5, 0.5, 9.80665
LC1, LC2 = L1 / 2, L2 / 2
J1, J2 = M1 * LC1**2 / 3, M2 * LC2**2 / 3


def _centres(q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocities of the links' centres of mass (x, y) from the kinematics."""
    _, t1, t2 = q
    dx, dt1, dt2 = dq
    v1 = np.array([dx + LC1 * np.cos(t1) * dt1, -LC1 * np.sin(t1) * dt1])
    v2 = np.array([dx + L1 * np.cos(t1) * dt1 + LC2 * np.cos(t2) * dt2,
                   -L1 * np.sin(t1) * dt1 - LC2 * np.sin(t2) * dt2])
    return v1, v2


def _energy(state: np.ndarray) -> float:
    q, dq = state[:3], state[3:]
    v1, v2 = _centres(q, dq)
    kinetic = 0.5 * (M0 * dq[0]**2 + M1 * v1 @ v1 + J1 * dq[1]**2 + M2 * v2 @ v2
                     + J2 * dq[2]**2)
    potential = G * (M1 * LC1 * np.cos(q[1]) + M2 * (L1 * np.cos(q[1]) + LC2 * np.cos(q[2])))
    return float(kinetic + potential)


def _lagrange(state: np.ndarray, force: float) -> np.ndarray:
    """d/dt state from the Lagrange equations M(q) ddq = tau(q, dq, F), written out by hand."""
    _, t1, t2, _, dt1, dt2 = state
    a, b = M1 * LC1 + M2 * L1, M2 * LC2
    c12, s12 = np.cos(t1 - t2), np.sin(t1 - t2)
    mass = np.array([
        [M0 + M1 + M2, a * np.cos(t1), b * np.cos(t2)],
        [a * np.cos(t1), M1 * LC1**2 + M2 * L1**2 + J1, M2 * LC2 * L1 * c12],
        [b * np.cos(t2), M2 * LC2 * L1 * c12, M2 * LC2**2 + J2]])
    tau = np.array([force + a * np.sin(t1) * dt1**2 + b * np.sin(t2) * dt2**2,
                    a * G * np.sin(t1) - M2 * LC2 * L1 * s12 * dt2**2,
                    b * G * np.sin(t2) + M2 * LC2 * L1 * s12 * dt1**2])
    return np.concatenate([state[3:], np.linalg.solve(mass, tau)])


def test_the_spec_loads_with_do_mpcs_problem() -> None:
    spec, model = example(NAME)
    assert spec.states == ("x", "theta1", "theta2", "dx", "dtheta1", "dtheta2")
    assert spec.inputs == ("F",) and spec.output_names == ("x", "theta1", "theta2")
    assert (spec.mpc.sample_time, spec.mpc.horizon) == (0.04, 100)
    assert [(b.lower, b.upper) for b in spec.input_bounds] == [(-4.0, 4.0)]
    assert spec.mass_matrix is not None and spec.mass_matrix.states == ("dx", "dtheta1", "dtheta2")
    assert (model.nx, model.nu, model.ny) == (6, 1, 3)


def test_the_upright_start_is_an_equilibrium_at_the_first_reference() -> None:
    spec, model = example(NAME)
    x0, u0 = initial_conditions(spec)
    np.testing.assert_array_equal(x0, np.zeros(6))
    np.testing.assert_array_equal(u0, np.zeros(1))
    # exact: every term of the right-hand side is a sine of 0 or a rate of 0
    np.testing.assert_array_equal(model.dynamics(x0, u0), np.zeros(6))
    reference = load_reference(REFERENCE, spec, None)
    np.testing.assert_array_equal(model.outputs(x0, u0), reference.values[0])


def test_dynamics_are_the_lagrange_equations_written_out() -> None:
    _, model = example(NAME)
    rng = np.random.default_rng(21)
    for _ in range(20):
        state = rng.normal(size=6) * np.array([0.5, 1.0, 1.0, 1.0, 3.0, 3.0])
        force = float(rng.uniform(-4.0, 4.0))
        np.testing.assert_allclose(model.dynamics(state, np.array([force])),
                                   _lagrange(state, force), rtol=1e-12, atol=1e-12)


def test_the_unforced_motion_conserves_energy() -> None:
    """An independent check of the derivation: with F = 0 and no friction, T + V is constant
    along the model's own trajectories (a sign error in a Coriolis term breaks this)."""
    _, model = example(NAME)
    zero = np.zeros(1)
    start = np.array([0.1, 0.4, -0.3, 0.2, 1.0, -2.0])
    sol = solve_ivp(lambda _t, s: model.dynamics(s, zero), (0.0, 2.0), start, method="DOP853",
                    rtol=1e-11, atol=1e-11, t_eval=np.linspace(0.0, 2.0, 41))
    assert sol.success
    energy = np.array([_energy(s) for s in sol.y.T])
    assert np.ptp(sol.y[1]) > 1.0  # the links really swing
    assert np.abs(energy - energy[0]).max() < 1e-8 * max(1.0, abs(energy[0]))


def test_the_upright_poles_are_those_of_the_issue() -> None:
    """+10.6 and +4.5 rad/s (issue 13), from a central-difference Jacobian of the numeric
    dynamics; the hand-written Lagrange equations give the same matrix."""
    spec, model = example(NAME)
    x0, u0 = initial_conditions(spec)
    h = 1e-6
    jac = np.column_stack([(model.dynamics(x0 + h * e, u0) - model.dynamics(x0 - h * e, u0))
                           / (2 * h) for e in np.eye(6)])
    by_hand = np.column_stack([(_lagrange(x0 + h * e, 0.0) - _lagrange(x0 - h * e, 0.0))
                               / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(jac, by_hand, rtol=1e-8, atol=1e-8)
    poles = np.linalg.eigvals(jac)
    assert np.abs(poles.imag).max() < 1e-6
    real = np.sort(poles.real)
    unstable = real[real > 1e-3]
    print(f"\nupright poles [rad/s]: {np.array2string(real, precision=4)}")
    assert unstable == pytest.approx([4.5, 10.6], abs=0.1)
    # measured: 4.46892, 10.63288; mirrored stable pair and the free cart's double pole at 0
    assert unstable == pytest.approx([4.46892, 10.63288], abs=1e-4)
    assert real[:2] == pytest.approx([-10.63288, -4.46892], abs=1e-4)
    assert np.abs(real[2:4]).max() < 1e-6


def test_check_chooses_sparse_and_a_forced_condensed_build_warns(tmp_path: Path) -> None:
    """``auto`` (no mpc.formulation written) picks the sparse formulation from the condensed
    Hessian's condition at the initial state, without a warning; the model forced condensed
    gets the one-line warning instead."""
    result = CliRunner().invoke(main, ["check", str(MODEL)])
    assert result.exit_code == 0, result.output
    assert "mass matrix 3x3" in result.stdout
    assert "100 variables, 200 constraint rows" in result.stdout
    printed = float(re.search(r"cond\(P\)\s+(\S+)", result.stdout).group(1))  # type: ignore[union-attr]
    assert printed > 1e30  # measured 2.3e35: e^(2 * 10.6 * 4 s) and more
    assert "formulation sparse (auto: cond(P) of the condensed QP" in result.stdout
    # N (nx + 2 nu) variables, N (nx + nu) dynamics equalities, N (ng + nb) rows
    assert "stage QP    800 variables" in result.stdout
    assert "700 dynamics equalities, 200 rows" in result.stdout
    assert "warning:" not in result.stderr, result.stderr
    forced = tmp_path / MODEL.name
    forced.write_text(MODEL.read_text(encoding="utf-8").replace(
        "  horizon: 100", "  formulation: condensed\n  horizon: 100", 1), encoding="utf-8")
    result = CliRunner().invoke(main, ["check", str(forced)])
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, result.stderr
    assert f"{forced}: mpc.horizon: the condensed QP's Hessian has the condition number" \
        in warnings[0]
    assert "formulation condensed (mpc.formulation or solver.backend" in result.stdout


def test_the_reference_is_what_make_references_writes(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    spec_ = importlib.util.spec_from_file_location("make_references",
                                                   EXAMPLES / "make_references.py")
    assert spec_ is not None and spec_.loader is not None
    module = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(module)
    monkeypatch.setattr(module, "HERE", tmp_path)
    module.double_pendulum()
    ours = (tmp_path / REFERENCE.name).read_text(encoding="utf-8")
    committed = REFERENCE.read_text(encoding="utf-8")
    assert csv_mismatch(ours, committed) is None, csv_mismatch(ours, committed)
    # two position moves while balancing: 0 -> +0.5 m (1 to 2.5 s) -> -0.5 m (5 to 7 s), 10 s
    data = np.loadtxt(REFERENCE, delimiter=",", skiprows=1)
    assert committed.splitlines()[0] == "t,x_ref,theta1_ref,theta2_ref"
    t, x = data[:, 0], data[:, 1]
    assert data.shape == (1001, 4) and t[-1] == 10.0
    np.testing.assert_array_equal(data[:, 2:], 0.0)
    np.testing.assert_array_equal(x[t <= 1.0], 0.0)
    np.testing.assert_array_equal(x[(t >= 2.5) & (t <= 5.0)], 0.5)
    np.testing.assert_array_equal(x[t >= 7.0], -0.5)
    assert x.max() == 0.5 and x.min() == -0.5
