"""NMPC baseline: the reference SLMPC's optimal control problem on the nonlinear model, by IPOPT.

A baseline and a test oracle, not a product path. The problem at step ``k`` is the one
:mod:`slmpcgen.formulations.condensed` condenses into a QP (see
:mod:`slmpcgen.formulations.layout`), with the true
nonlinear dynamics instead of the linearization at the measured state:

    min   1/2 (sum_{i=1..N} e_i' Q e_i + sum_{i=0..N-1} du_i' R du_i),
          e_i = y(x_{k+i}, u_{k+i-1}) - r_{k+i},   u_{k+i} = u_{k-1} + du_0 + ... + du_i
    s.t.  x_{k+i+1} = Phi(x_{k+i}, u_{k+i})                       i = 0..N-1 (x_k measured)
          g_lo <= g(x_{k+i}, u_{k+i-1}) <= g_up                    i = 1..N
          u_lo <= u_{k+i} <= u_up    (bounded inputs only)         i = 0..N-1

Multiple shooting: the decision variables are the increments ``du_0..du_{N-1}``, the inputs
``u_k..u_{k+N-1}`` and the states ``x_{k+1}..x_{k+N}``; the inputs are lifted (variables tied to
the increments by the linear rows ``u_{k+i} - u_{k+i-1} - du_i = 0``) so that each interval's
nonlinear functions depend on ``(x_{k+i}, u_{k+i})`` only. Written with the cumulative sums
instead, every interval depends on all earlier increments, and CasADi's constraint Jacobian and
Hessian of the Lagrangian take 3-4x as long to evaluate (measured on the VSA example); the
problem and its optimum are the same. The input bounds are bounds on the lifted inputs. ``Phi``
is :attr:`slmpcgen.tools.casadi_model.CasadiModel.step`, explicit RK4 with
:data:`~slmpcgen.tools.casadi_model.RK4_SUBSTEPS` substeps per sample (within 1e-8 of a DOP853
solution at 1e-12 on the VSA example, measured in ``tests/test_nmpc.py``). NLP rows:
continuity (``N n_x``), lifting (``N n_u``), then the ``g`` rows in the order of
:mod:`slmpcgen.formulations.layout`; variables: ``du``, ``u``, ``x``, each time-major.

IPOPT (MUMPS, exact Hessian of the Lagrangian from CasADi's ``SX`` graph) runs to ``tol``
:data:`IPOPT_TOL` with no bound relaxation, so that the NMPC is an oracle to 1e-6 on its first
input. Warm start: the previous solution shifted one step (increments ``du_1..du_{N-1}, 0``,
i.e. the last input held; states ``x_2..x_N`` and one more RK4 sample of the last state under
the last input) and, by default, the multipliers shifted the same way, with IPOPT's
warm-start options (:data:`WARM_START_OPTIONS`; a second IPOPT instance sharing the derivative
functions). Cold start (first step, after a failure, or on request): zero
increments and the states of the held previous input simulated with ``Phi``.

The applied input is clipped to the input bounds like the reference's. A solve that IPOPT does
not report as ``Solve_Succeeded`` or ``Solved_To_Acceptable_Level`` (with a finite iterate)
holds the previous input and drops the warm start; the step's status is then IPOPT's return
status, which :func:`slmpcgen.tools.simulate.measure` counts as a failure (as it does
``Solved_To_Acceptable_Level``: only ``"solved"`` is a success).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.condensed import discretize, linearize, terminal_at
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.casadi_model import RK4_SUBSTEPS, CasadiModel, build_casadi, import_casadi

#: IPOPT's tolerance on its (scaled) KKT error. IPOPT's error is absolute, and on this problem
#: the cost and its gradient shrink to 1e-4..1e-8 when the robot tracks well or rests, so 1e-10
#: left first-order residuals of 1e-5 relative at such states; 1e-12 costs 0-3 more iterations
#: and gives 1e-7 (``tests/test_nmpc.py``).
IPOPT_TOL = 1.0e-12
#: IPOPT iteration limit; the 16 s VSA closed loop needs at most 43 (``tests/test_nmpc.py``).
IPOPT_MAX_ITER = 500
#: IPOPT options of a warm start from shifted multipliers (``warm_start_multipliers``).
WARM_START_OPTIONS: dict[str, Any] = {
    "warm_start_init_point": "yes", "mu_strategy": "adaptive", "mu_init": 1e-6,
    "warm_start_bound_push": 1e-9,
    "warm_start_mult_bound_push": 1e-9, "warm_start_slack_bound_push": 1e-9,
}
#: IPOPT return statuses whose iterate is applied.
USABLE = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


@dataclass(frozen=True)
class InitialGuess:
    """A starting point of the NLP: increments, states and (optionally) multipliers.

    ``du`` is ``(N, n_u)`` (the lifted inputs follow from it and the previous input),
    ``states`` ``(N, n_x)`` (``x_{k+1}..x_{k+N}``); ``lam_g`` and ``lam_x`` are the multipliers
    of the NLP's rows and variable bounds in its order (see the module docstring), or None for a
    primal-only start.
    """

    du: Array
    states: Array
    lam_g: Array | None = None
    lam_x: Array | None = None


@dataclass(frozen=True)
class NmpcStep:
    """One NMPC step.

    Attributes
    ----------
    u
        The input to apply, clipped to the input bounds.
    du
        The increments used, ``(N, n_u)`` (zeros when the solve failed and the input is held).
    states
        The predicted states ``x_{k+1}..x_{k+N}``, ``(N, n_x)`` (IPOPT's iterate).
    status
        ``"solved"`` for ``Solve_Succeeded``, otherwise IPOPT's return status.
    iterations
        IPOPT iterations.
    objective
        The cost at the returned iterate.
    lam_g, lam_x
        IPOPT's multipliers of the rows (continuity, lifting, ``g``) and of the variable bounds
        (``du``, ``u``, ``x``).
    solve_seconds
        Wall time of the IPOPT call (CasADi's evaluations included).
    """

    u: Array
    du: Array
    states: Array
    status: str
    iterations: int
    objective: float
    lam_g: Array
    lam_x: Array
    solve_seconds: float = field(compare=False)


class NmpcController:
    """Stateful NMPC controller (the :class:`slmpcgen.tools.simulate.Controller` protocol).

    Construction builds the NLP once, with the measured state, the previous input and the
    preview as its parameters; CasADi's generation of the exact derivatives takes a few seconds
    on the VSA example (2.5-4 s measured), each step then only calls IPOPT.

    Parameters
    ----------
    spec
        The validated model.
    model
        Its CasADi model; built from ``spec`` with ``substeps`` when omitted.
    substeps
        RK4 substeps per sample when ``model`` is built here.
    warm_start_multipliers
        Also start IPOPT from the shifted multipliers (``warm_start_init_point``): on the VSA
        closed loop median 4 iterations per step instead of 19 with the shifted primal only
        (measured over its first 2 s).
    tol, max_iter
        IPOPT's ``tol`` and ``max_iter``.
    ipopt_options
        Further IPOPT options, applied last (they override the above).

    Raises
    ------
    NmpcUnavailableError
        If CasADi is not installed (``pip install 'slmpcgen[nmpc]'``).
    """

    def __init__(self, spec: ModelSpec, model: CasadiModel | None = None, *,
                 substeps: int = RK4_SUBSTEPS, warm_start_multipliers: bool = True,
                 tol: float = IPOPT_TOL, max_iter: int = IPOPT_MAX_ITER,
                 ipopt_options: Mapping[str, Any] | None = None) -> None:
        self.spec = spec
        self.model = model if model is not None else build_casadi(spec, substeps)
        #: With ``mpc.terminal: lqr``: the numpy model its terminal term is linearized with.
        self._numeric = NumericModel(build_symbolic(spec)) if spec.mpc.terminal else None
        self.layout = make_layout(spec, self._numeric)
        self.warm_start_multipliers = warm_start_multipliers
        self.u_lower = np.asarray(self.layout.u_lower)
        self.u_upper = np.asarray(self.layout.u_upper)
        self.u_prev = np.zeros(spec.nu)
        self._guess: InitialGuess | None = None
        self._ca = import_casadi()
        # bound_relax_factor 0: IPOPT otherwise relaxes every bound by 1e-8 of its size (5e-8
        # on the 5 rad/s speed limits, 2.6e-6 on the 260 rad/s wheel) and its solutions sit
        # that far outside the model's constraints.
        options: dict[str, Any] = {"print_level": 0, "sb": "yes", "tol": tol,
                                   "max_iter": max_iter, "hessian_approximation": "exact",
                                   "bound_relax_factor": 0.0}
        nlp, self._lbx, self._ubx, self._lbg, self._ubg = self._problem()
        ca = self._ca
        self._cold = ca.nlpsol("nmpc_cold", "ipopt", nlp, {
            "print_time": False, "error_on_fail": False,
            "ipopt": {**options, **(ipopt_options or {})}})
        self._warm: Any = None
        if warm_start_multipliers:
            # The same derivative functions: generating them is most of the set-up time.
            shared = {name: self._cold.get_function(f"nlp_{name}")
                      for name in ("grad_f", "jac_g", "hess_l")}
            self._warm = ca.nlpsol("nmpc_warm", "ipopt", nlp, {
                "print_time": False, "error_on_fail": False, "grad_f": shared["grad_f"],
                "jac_g": shared["jac_g"], "hess_lag": shared["hess_l"],
                "ipopt": {**options, **WARM_START_OPTIONS, **(ipopt_options or {})}})

    def _problem(self) -> tuple[dict[str, Any], Array, Array, Array, Array]:
        ca, lay, model = self._ca, self.layout, self.model
        n, nx, nu, ny = lay.horizon, lay.nx, lay.nu, lay.ny
        du = ca.SX.sym("du", nu, n)
        us = ca.SX.sym("u", nu, n)
        xs = ca.SX.sym("x", nx, n)
        x0 = ca.SX.sym("x0", nx)
        u_prev = ca.SX.sym("u_prev", nu)
        ref = ca.SX.sym("r", lay.nr, n)  # the outputs' references, then the inputs' (if weighted)
        nz = nx + nu if lay.terminal_cost is not None else 0
        h_terminal = ca.SX.sym("h", nz)  # the LQR terminal term's gradient (empty without it)
        q = ca.DM(lay.output_weights)
        r = ca.DM(lay.input_rate_weights)
        qt = None if lay.terminal_weights is None else ca.DM(lay.terminal_weights)
        w = None if lay.input_weights is None else ca.DM(lay.input_weights)
        cost = ca.SX(0)
        continuity, lifting, g_rows = [], [], []
        u, state = u_prev, x0
        for i in range(n):
            lifting.append(us[:, i] - u - du[:, i])
            u = us[:, i]
            continuity.append(xs[:, i] - model.step(state, u))
            e = model.outputs(xs[:, i], u) - ref[:ny, i]
            cost += 0.5 * (ca.dot(q * e, e) + ca.dot(r * du[:, i], du[:, i]))
            if qt is not None and i == n - 1:
                cost += 0.5 * ca.dot(qt * e, e)
            if w is not None:
                eu = u - ref[ny:, i]
                cost += 0.5 * ca.dot(w * eu, eu)
            g_rows.append(model.constraints(xs[:, i], u))
            state = xs[:, i]
        if lay.terminal_cost is not None:  # the QP's LQR terminal term on z_N, the same H, h
            z_n = ca.vertcat(xs[:, n - 1], us[:, n - 1])
            cost += 0.5 * ca.dot(z_n, ca.mtimes(ca.DM(lay.terminal_cost.hessian), z_n)) \
                + ca.dot(h_terminal, z_n)
        nlp = {"x": ca.vertcat(ca.vec(du), ca.vec(us), ca.vec(xs)),
               "p": ca.vertcat(x0, u_prev, ca.vec(ref), h_terminal),
               "f": cost, "g": ca.vertcat(*continuity, *lifting, *g_rows)}
        free_u, free_x = np.full(n * nu, np.inf), np.full(n * nx, np.inf)
        lbx = np.concatenate([-free_u, np.tile(lay.u_lower, n), -free_x])
        ubx = np.concatenate([free_u, np.tile(lay.u_upper, n), free_x])
        lbg = np.concatenate([np.zeros(n * (nx + nu)), np.tile(lay.g_lower, n)])
        ubg = np.concatenate([np.zeros(n * (nx + nu)), np.tile(lay.g_upper, n)])
        return nlp, lbx, ubx, lbg, ubg

    def reset(self, u_prev: Array) -> None:
        """Forget the warm start and set the previously applied input."""
        self._guess = None
        self.u_prev = np.array(u_prev, dtype=float)

    def cold_guess(self, x: Array, u_prev: Array | None = None) -> InitialGuess:
        """Zero increments and the states of the held input ``u_prev`` (default: the stored
        previous input) simulated with ``Phi`` from ``x``."""
        u = self.u_prev if u_prev is None else np.asarray(u_prev, dtype=float)
        states = np.zeros((self.layout.horizon, self.layout.nx))
        state = np.asarray(x, dtype=float)
        for i in range(self.layout.horizon):
            state = self.model.simulate_step(state, u)
            states[i] = state
        return InitialGuess(np.zeros((self.layout.horizon, self.layout.nu)), states)

    def solve(self, x: Array, preview: Array, guess: InitialGuess | None = None,
              u_prev: Array | None = None) -> NmpcStep:
        """Solve the NLP at the measured state ``x`` with the references ``preview`` at
        ``k+1..k+N`` (N x n_y), from ``guess`` (cold when None) and the previous input
        ``u_prev`` (default: the stored one). Changes nothing in the controller."""
        lay = self.layout
        n, nx, nu = lay.horizon, lay.nx, lay.nu
        x = np.asarray(x, dtype=float)
        preview = np.asarray(preview, dtype=float)
        up = self.u_prev if u_prev is None else np.asarray(u_prev, dtype=float)
        if preview.shape != (n, lay.nr):
            raise ValueError(f"preview must be {n} x {lay.nr}")
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(preview)):
            raise SimulationError("the measured state or the reference is not finite")
        if guess is None:
            guess = self.cold_guess(x, up)
        inputs = up + np.cumsum(guess.du, axis=0)
        args: dict[str, Any] = {
            "x0": np.concatenate([guess.du.reshape(-1), inputs.reshape(-1),
                                  guess.states.reshape(-1)]),
            "p": np.concatenate([x, up, preview.reshape(-1), self._terminal_gradient(x, up,
                                                                                     preview)]),
            "lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg, "ubg": self._ubg,
        }
        solver = self._cold
        if guess.lam_g is not None and guess.lam_x is not None and self._warm is not None:
            solver = self._warm
            args["lam_g0"] = guess.lam_g
            args["lam_x0"] = guess.lam_x
        start = time.perf_counter()
        sol = solver(**args)
        elapsed = time.perf_counter() - start
        stats = solver.stats()
        ipopt_status = str(stats["return_status"])
        w = np.asarray(sol["x"], dtype=float).reshape(-1)
        du = w[: n * nu].reshape(n, nu)
        states = w[2 * n * nu:].reshape(n, nx)
        usable = ipopt_status in USABLE and bool(np.all(np.isfinite(w)))
        applied = du if usable else np.zeros((n, nu))
        u = np.clip(up + applied[0], self.u_lower, self.u_upper)
        status = "solved" if ipopt_status == "Solve_Succeeded" else ipopt_status
        return NmpcStep(u=u, du=applied, states=states, status=status,
                        iterations=int(stats["iter_count"]), objective=float(sol["f"]),
                        lam_g=np.asarray(sol["lam_g"], dtype=float).reshape(-1),
                        lam_x=np.asarray(sol["lam_x"], dtype=float).reshape(-1),
                        solve_seconds=elapsed)

    def _terminal_gradient(self, x: Array, up: Array, preview: Array) -> Array:
        """``h`` of the LQR terminal term about ``(x, u_prev)``, as the SLMPC QP has it (empty
        without ``mpc.terminal``)."""
        if self._numeric is None:
            return np.zeros(0)
        lin = linearize(self._numeric, x, up)
        terms = terminal_at(self.layout, lin, discretize(lin, self.layout.sample_time), preview,
                            np.concatenate([x, up]))
        assert terms is not None  # the layout has the terminal cost
        return terms[1]

    def step(self, x: Array, preview: Array) -> NmpcStep:
        """One control step from the shifted previous solution (cold on the first step and
        after a failed solve); remembers the applied input and the next warm start."""
        result = self.solve(x, preview, self._guess)
        usable = result.status == "solved" or result.status in USABLE
        self._guess = self._shift(result) if usable else None
        self.u_prev = result.u.copy()
        return result

    def _shift(self, result: NmpcStep) -> InitialGuess:
        """The previous solution one step later: last increment zero (the last input held),
        one more RK4 sample of the last state, and each multiplier block shifted the same way
        (its last step repeated)."""
        lay = self.layout
        n = lay.horizon
        u_last = self.u_prev + result.du.sum(axis=0)
        du = np.vstack([result.du[1:], np.zeros((1, lay.nu))])
        last = self.model.simulate_step(result.states[-1], u_last)
        states = np.vstack([result.states[1:], last[None, :]])
        if not self.warm_start_multipliers:
            return InitialGuess(du, states)

        def shifted(values: Array, sizes: tuple[int, ...]) -> Array:
            parts, offset = [], 0
            for size in sizes:
                block = values[offset: offset + n * size].reshape(n, size)
                parts.append(np.vstack([block[1:], block[-1:]]).reshape(-1))
                offset += n * size
            return np.concatenate(parts)

        return InitialGuess(du, states, shifted(result.lam_g, (lay.nx, lay.nu, lay.ng)),
                            shifted(result.lam_x, (lay.nu, lay.nu, lay.nx)))
