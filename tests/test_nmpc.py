"""The NMPC baseline (CasADi + IPOPT) against independent references.

* its RK4 map against scipy's DOP853 at 1e-12;
* its solutions against cold/warm restarts and against the first-order optimality conditions
  of the same problem written again in numpy (single shooting through the sympy model, exact
  sensitivities of the same RK4 map from the sympy Jacobians, multipliers by NNLS);
* near an equilibrium, against the SLMPC reference, which solves the same problem up to the
  linearization error;
* the 16 s VSA closed loop against the reference controller's.
"""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import (
    EXAMPLES,
    VSA_COMPARISON_GROUP,
    example,
    random_points,
    reference_closed_loop,
    vsa_comparison,
)
from scipy.integrate import solve_ivp
from scipy.optimize import nnls

import slmpcgen.tools
from slmpcgen.arrays import Array
from slmpcgen.errors import SlmpcgenError
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.casadi_model import RK4_SUBSTEPS, NmpcUnavailableError, build_casadi
from slmpcgen.tools.nmpc import InitialGuess, NmpcController, NmpcStep
from slmpcgen.tools.simulate import Reference, initial_conditions, load_reference

pytest.importorskip("casadi")  # the optional extra slmpcgen[nmpc] (in the test extra too)

VSA = "vsa_reaction_wheel"
VSA_REFERENCE = "vsa_reference_16s.csv"
#: Recorded steps of the reference closed loop where the problem is informative: the actuator
#: speed limits are active (4 to 40 rows) at all of them, the wheel current limit too at 100,
#: 285 and 500 (the optimum's cost is 31, 111, 0.24 and 8e-4). Where the robot rests at the
#: reference the cost is ~1e-8 and a relative KKT residual means little.
RECORDED_STEPS = (100, 285, 500, 1100)


@pytest.fixture(scope="module")
def vsa() -> tuple[ModelSpec, NumericModel, NmpcController]:
    spec, model = example(VSA)
    return spec, model, NmpcController(spec)


@pytest.fixture(scope="module")
def vsa_reference() -> Reference:
    spec, _ = example(VSA)
    return load_reference(EXAMPLES / VSA_REFERENCE, spec, None)


# --- the integrator --------------------------------------------------------------------------


def test_rk4_map_matches_dop853_over_one_sample() -> None:
    """Largest entry of ``Phi(x, u) - x(T_s)`` over 20 seeded points (states around the
    operating point, inputs across their bounds): measured 4.4e-9 with the default 20 substeps
    (1.1e-8 with 16, so 20 is the smallest round count inside the 1e-8 asked for)."""
    spec, model = example(VSA)
    fine, coarse = build_casadi(spec), build_casadi(spec, RK4_SUBSTEPS // 2)
    assert fine.substeps == RK4_SUBSTEPS == 20
    errors_fine, errors_coarse = [], []
    for x, u in random_points(VSA, 20, seed=0):
        np.testing.assert_allclose(np.asarray(fine.dynamics(x, u)).reshape(-1),
                                   model.dynamics(x, u), rtol=1e-13, atol=1e-12)
        exact = solve_ivp(lambda _, s, u=u: model.dynamics(s, u), (0.0, spec.mpc.sample_time),
                          x, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        errors_fine.append(np.abs(fine.simulate_step(x, u) - exact).max())
        errors_coarse.append(np.abs(coarse.simulate_step(x, u) - exact).max())
    worst = max(errors_fine)
    assert worst <= 1e-8, worst
    # fourth order: halving the substep divides the error by 16
    ratio = max(errors_coarse) / worst
    assert 12.0 < ratio < 20.0, ratio


# --- the optimum at recorded states ----------------------------------------------------------


@dataclass(frozen=True)
class Shooting:
    """The NMPC problem evaluated by single shooting in numpy, with exact first derivatives
    (with respect to the stacked increments ``du``, time-major)."""

    states: Array  # (N, nx): x_{k+1..k+N}
    cost: float
    grad: Array  # (N nu,)
    grad_outputs: Array  # the output-error part of ``grad`` (its scale)
    rows: Array  # g rows then input rows, in the order of slmpcgen.formulations.layout
    rows_jac: Array
    lower: Array
    upper: Array


def shoot(spec: ModelSpec, model: NumericModel, x0: Array, u_prev: Array, preview: Array,
          du: Array, substeps: int) -> Shooting:
    """RK4 with ``substeps`` substeps through the sympy model, the sensitivities propagated
    through each RK4 stage with the sympy Jacobians (the exact derivative of the RK4 map)."""
    n, nx, nu = spec.mpc.horizon, spec.nx, spec.nu
    nv = n * nu
    h = spec.mpc.sample_time / substeps
    q = np.array(spec.mpc.output_weights)
    r = np.tile(spec.mpc.input_rate_weights, n)
    bounded = list(spec.bounded_inputs)
    state, sens = np.array(x0, dtype=float), np.zeros((nx, nv))
    u = np.array(u_prev, dtype=float)
    su = np.zeros((nu, nv))
    states, cost, grad_y = [], 0.0, np.zeros(nv)
    rows, jac = [], []
    for i in range(n):
        u = u + du[i]
        su[:, i * nu:(i + 1) * nu] = np.eye(nu)

        def stage(s: Array, ds: Array, u: Array = u, su: Array = su) -> tuple[Array, Array]:
            lin = model.linearize_dynamics(s, u)
            return lin.value, lin.jac_x @ ds + lin.jac_u @ su

        for _ in range(substeps):
            k1, d1 = stage(state, sens)
            k2, d2 = stage(state + h / 2 * k1, sens + h / 2 * d1)
            k3, d3 = stage(state + h / 2 * k2, sens + h / 2 * d2)
            k4, d4 = stage(state + h * k3, sens + h * d3)
            state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            sens = sens + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
        states.append(state)
        out = model.linearize_outputs(state, u)
        e = out.value - preview[i]
        de = out.jac_x @ sens + out.jac_u @ su
        cost += 0.5 * float(e @ (q * e))
        grad_y += de.T @ (q * e)
        con = model.linearize_constraints(state, u)
        rows.append(con.value)
        jac.append(con.jac_x @ sens + con.jac_u @ su)
    flat = du.reshape(-1)
    cost += 0.5 * float(flat @ (r * flat))
    for i in range(n):  # input rows: u_{k+i} = u_prev + du_0 + ... + du_i
        cumulative = np.zeros((nu, nv))
        for j in range(i + 1):
            cumulative[:, j * nu:(j + 1) * nu] = np.eye(nu)
        rows.append(u_prev[bounded] + du[: i + 1].sum(axis=0)[bounded])
        jac.append(cumulative[bounded])
    inf = np.inf
    lower = np.concatenate([np.tile([-inf if c.bound.lower is None else c.bound.lower
                                     for c in spec.constraints], n),
                            np.tile([-inf if spec.input_bounds[b].lower is None
                                     else spec.input_bounds[b].lower for b in bounded], n)])
    upper = np.concatenate([np.tile([inf if c.bound.upper is None else c.bound.upper
                                     for c in spec.constraints], n),
                            np.tile([inf if spec.input_bounds[b].upper is None
                                     else spec.input_bounds[b].upper for b in bounded], n)])
    return Shooting(np.array(states), cost, grad_y + r * flat, grad_y, np.concatenate(rows),
                    np.vstack(jac), lower, upper)


def kkt_residual(sh: Shooting, active_tol: float) -> tuple[float, int, float]:
    """Stationarity ``grad J = sum mu_lo grad c - sum mu_up grad c`` with ``mu >= 0`` on the
    rows within ``active_tol`` of a bound, by NNLS: the relative residual, the number of active
    rows and the largest bound violation."""
    lo = np.nonzero(sh.rows - sh.lower <= active_tol)[0]
    up = np.nonzero(sh.upper - sh.rows <= active_tol)[0]
    normals = np.hstack([sh.rows_jac[lo].T, -sh.rows_jac[up].T])
    if normals.shape[1]:
        mu, _ = nnls(normals, sh.grad, maxiter=10 * normals.shape[1])
        residual = sh.grad - normals @ mu
    else:
        residual = sh.grad
    scale = max(np.abs(sh.grad_outputs).max(), np.abs(sh.grad - sh.grad_outputs).max())
    violation = max(float(np.max(sh.lower - sh.rows)), float(np.max(sh.rows - sh.upper)), 0.0)
    return float(np.abs(residual).max() / scale), len(lo) + len(up), violation


def perturbed(step: NmpcStep, rng: np.random.Generator) -> InitialGuess:
    """A previous solution slightly off: increments by 1e-3, states by 1e-4, multipliers by 10%."""
    return InitialGuess(
        du=step.du + 1e-3 * rng.standard_normal(step.du.shape),
        states=step.states + 1e-4 * rng.standard_normal(step.states.shape),
        lam_g=step.lam_g * (1 + 0.1 * rng.standard_normal(step.lam_g.shape)),
        lam_x=step.lam_x * (1 + 0.1 * rng.standard_normal(step.lam_x.shape)))


@pytest.mark.parametrize("k", RECORDED_STEPS)
def test_first_input_is_the_optimum_at_recorded_states(
        vsa: tuple[ModelSpec, NumericModel, NmpcController], vsa_reference: Reference,
        k: int) -> None:
    spec, model, controller = vsa
    loop = reference_closed_loop(VSA, VSA_REFERENCE)
    x, u_prev = loop.x[k], loop.u[k - 1]
    preview = vsa_reference.preview(k, spec.mpc.horizon)
    cold = controller.solve(x, preview, None, u_prev)
    warm = controller.solve(x, preview, perturbed(cold, np.random.default_rng(k)), u_prev)
    assert cold.status == warm.status == "solved", (cold.status, warm.status)
    # measured: at most 3.2e-9 A apart
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-6)

    sh = shoot(spec, model, x, u_prev, preview, cold.du, controller.model.substeps)
    # multiple shooting's states are single shooting's (measured <= 1.2e-12)
    np.testing.assert_allclose(cold.states, sh.states, rtol=0, atol=1e-9)
    assert abs(sh.cost - cold.objective) <= 1e-9 * max(1.0, abs(sh.cost))
    # Rows within 1e-6 of a bound count as active: an interior point stops with the active
    # rows 1e-10..1e-7 inside their bounds (slack ~ mu / multiplier).
    residual, active, violation = kkt_residual(sh, active_tol=1e-6)
    assert active >= 4, active
    # measured: residual <= 8e-8 relative (2e-12 where the cost is large), no violation
    assert residual <= 1e-6, residual
    assert violation <= 1e-10, violation


# --- near an equilibrium, the SLMPC's problem ------------------------------------------------


def test_first_input_matches_the_slmpc_near_an_equilibrium(
        vsa: tuple[ModelSpec, NumericModel, NmpcController]) -> None:
    """A tiny psi step from the static equilibrium: the SLMPC linearizes there, so both solve
    the same problem up to the linearization error, which is second order in the step: the
    first increments agree to a relative error proportional to the step (measured 1.0e-2 at
    1e-3 rad, 1.05e-3 at 1e-4 rad; no constraint is active, OSQP at eps 1e-5 is within 7e-7)."""
    spec, model, controller = vsa
    x0, u0 = initial_conditions(spec)
    gaps = []
    for step in (1e-3, 1e-4):
        preview = np.tile(model.outputs(x0, u0), (spec.mpc.horizon, 1))
        preview[:, 0] += step
        reference = ReferenceController(spec, model=model)
        reference.reset(u0)
        slmpc = reference.step(x0, preview)
        nmpc = controller.solve(x0, preview, None, u0)
        assert slmpc.status == nmpc.status == "solved"
        du_slmpc, du_nmpc = slmpc.u - u0, nmpc.u - u0
        gaps.append(float(np.abs(du_nmpc - du_slmpc).max() / np.abs(du_slmpc).max()))
    assert gaps[0] <= 2e-2, gaps
    assert gaps[1] <= 2e-3, gaps
    assert 7.0 < gaps[0] / gaps[1] < 13.0, gaps


# --- the closed loop -------------------------------------------------------------------------


@pytest.mark.xdist_group(VSA_COMPARISON_GROUP)
def test_vsa_closed_loop_beats_the_slmpc_reference() -> None:
    """The 16 s reference: NMPC psi RMSE 1.6951 deg against the SLMPC's 1.7509 deg (measured),
    every step solved (IPOPT's Solve_Succeeded: within its iteration limit), the plant's
    constraint violation far below the SLMPC's. On a shared 2-core machine IPOPT per step
    median 29 ms, p90 66 ms, max 257 ms and the loop 59 s (at load 2); 45 / 108 / 487 ms and
    99 s at load 4. Timings are printed, not asserted. The closed loop is the NMPC run of
    ``slmpcgen compare`` (conftest.vsa_comparison), run once for this test and
    tests/test_compare.py: the same controller, plant, reference and initial state."""
    ours = vsa_comparison().run("nmpc").result
    theirs = reference_closed_loop(VSA, VSA_REFERENCE)
    m = ours.metrics
    ours_deg, theirs_deg = np.degrees(m.rmse[0]), np.degrees(theirs.metrics.rmse[0])
    seconds = ours.step_seconds
    print(f"\nNMPC psi RMSE {ours_deg:.4f} deg (SLMPC {theirs_deg:.4f}); max violation "
          f"{dict(zip(m.constraint_names, m.max_violation))}; step median "
          f"{np.median(seconds) * 1e3:.1f} ms, p90 {np.percentile(seconds, 90) * 1e3:.1f} ms, "
          f"max {seconds.max() * 1e3:.1f} ms")
    assert len(ours.t) == 1601
    assert dict(m.status_counts) == {"solved": 1601}
    assert m.failures == 0
    assert ours_deg < theirs_deg - 0.03, (ours_deg, theirs_deg)
    assert 1.6 < ours_deg < 1.75, ours_deg
    # The prediction is the plant up to the RK4 error (<= 1e-8 per sample), so the constraints
    # hold on the plant to that error: measured <= 6.2e-10 (dth2); the SLMPC's linearized
    # prediction misses them by up to 1.7e-3 rad/s.
    assert max(m.max_violation) <= 1e-8, m.max_violation
    # exact on any CPU: the applied input is np.clip-ped to the bounds (nmpc.py)
    assert max(m.max_input_violation) == 0.0


# --- without CasADi --------------------------------------------------------------------------


def test_missing_casadi_is_a_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    spec, _ = example(VSA)
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes ``import casadi`` fail
    monkeypatch.setattr(slmpcgen.tools, "nmpc", sys.modules["slmpcgen.tools.nmpc"])  # restored
    monkeypatch.delitem(sys.modules, "slmpcgen.tools.nmpc")
    nmpc = importlib.import_module("slmpcgen.tools.nmpc")  # importing needs no CasADi
    with pytest.raises(NmpcUnavailableError) as info:
        nmpc.NmpcController(spec)
    assert isinstance(info.value, SlmpcgenError)
    message = str(info.value)
    assert "\n" not in message
    assert message == ("the NMPC baseline needs CasADi, which is not installed: "
                       "pip install 'slmpcgen[nmpc]'")
    with pytest.raises(NmpcUnavailableError):
        build_casadi(spec)
