"""The LQR terminal cost (``mpc.terminal: lqr``): the infinite-horizon cost-to-go of the
linearization, designed when the controller is built (``lqr_at_build``).

The cost of every formulation, written on the augmented stage state ``z = [x; u_prev]`` and the
increment ``v = du`` (see :mod:`slmpcgen.formulations.sparse`), is

``sum_{i=1..N} L(z_i) + sum_{i=0..N-1} 1/2 v_i' R v_i``,  ``z_{i+1} = A_z z_i + B_z v_i + b_z``,

``L(z) = 1/2 (C_z z + y_c - r)' Q (C_z z + y_c - r) + 1/2 (u - u_ref)' W (u - u_ref)``.

The terminal cost replaces what the horizon leaves out, the steps ``i > N`` with the last
reference ``r_N`` held. For the linear model it is exactly computable: the discrete algebraic
Riccati equation of ``(A_z, B_z, Q_z, R)``, ``Q_z = C_z' Q C_z + blkdiag(0, W)``, gives ``Pi``
and the stabilizing gain; ``L(z_N)`` plus the cost of the steps after ``N`` under that gain is,
up to a constant, the quadratic ``1/2 d' Pi d + s' d`` in ``d = z_N - zbar`` about a point
``zbar`` of the current linearization. Its linear part solves the Bellman equation's linear
terms, ``s = (I - A_cl')^-1 (g0 + A_cl' Pi w)``, where ``A_cl`` is the closed loop,
``g0 = grad L(zbar)`` and ``w = A_z zbar + b_z - zbar`` is the model's drift at ``zbar``
(zero at an equilibrium). This is the average-cost (relative value) form: it needs no
steady-state target, so it is defined when the references cannot be held exactly (more outputs
than inputs), and for a reachable ``r_N`` it is the usual LQR cost about the target.

What is added to the QP at stage ``N``, beyond ``L(z_N)`` that the stage cost already holds:

``1/2 z_N' H z_N + h' z_N``, ``H = Pi - Q_z``, ``h = (T - I) g0 + E w - H zbar``,

with the constants ``T = (I - A_cl')^-1`` and ``E = T A_cl' Pi``. ``Pi``, ``T`` and ``E`` are
computed here once, from the linearization at the simulation's initial state and input (the
design point; the model file's parameters and weights). ``g0``, ``w`` and ``zbar`` come from
each step's own linearization (mode slmpc: the measured state and the held input; mode ltv: the
plan's last point), so the term follows the operating point while its curvature stays the
design point's. Away from the design point it is an approximation, like every fixed terminal
weight; in C it costs three ``NZ x NZ`` products per step, no Riccati iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from slmpcgen.arrays import Array
from slmpcgen.errors import ModelFileError
from slmpcgen.formulations.stages import Discretization, Linearization
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import ModelSpec

#: The closed loop of the designed gain must contract at least this much per step (spectral
#: radius below 1 - 1e-9): ``I - A_cl'`` is then invertible with a bounded inverse.
RADIUS_LIMIT = 1.0 - 1e-9
#: Relative residual of the Riccati equation above which the design is refused (scipy solves it
#: by a Schur method; a residual this large means the pair is at the edge of stabilizability).
RESIDUAL_LIMIT = 1e-6


@dataclass(frozen=True)
class TerminalCost:
    """The terminal cost's constants (module docstring), all ``NZ x NZ``, row-major in C."""

    hessian: Array  # H = Pi - Q_z, added to the Hessian of z_N
    on_gradient: Array  # T - I, on g0
    on_drift: Array  # E = T A_cl' Pi, on the drift w
    riccati: Array  # Pi, the Riccati solution (for the docs and tests)
    gain: Array  # the LQR gain K: v = -K z (NU x NZ)
    radius: float  # spectral radius of A_cl = A_z - B_z K
    x_design: Array
    u_design: Array


def augmented(disc: Discretization) -> tuple[Array, Array, Array]:
    """``A_z, B_z, b_z`` of ``z_{i+1} = A_z z_i + B_z v_i + b_z``."""
    nx, nu = disc.B_d.shape
    a = np.zeros((nx + nu, nx + nu))
    a[:nx, :nx], a[:nx, nx:], a[nx:, nx:] = disc.A_d, disc.B_d, np.eye(nu)
    return a, np.vstack([disc.B_d, np.eye(nu)]), np.concatenate([disc.K_d, np.zeros(nu)])


def stage_hessian(lin: Linearization, output_weights: Array,
                  input_weights: Array | tuple[float, ...] | None
                  ) -> Array:
    """``Q_z = C_z' Q C_z + blkdiag(0, W)`` of ``L``."""
    cz = np.hstack([lin.C_c, lin.D_c])
    qz = cz.T @ (np.asarray(output_weights, dtype=float)[:, None] * cz)
    if input_weights is not None:
        nx = lin.C_c.shape[1]
        qz[nx:, nx:] += np.diag(np.asarray(input_weights, dtype=float))
    return qz


def design(spec: ModelSpec, model: NumericModel) -> TerminalCost:
    """Solve the Riccati equation at the simulation's initial state and input; a model it
    cannot serve is a :class:`ModelFileError` naming ``mpc.terminal``."""

    def refuse(reason: str) -> ModelFileError:
        return ModelFileError(spec.file, "mpc.terminal", f"lqr: {reason}")

    from slmpcgen.formulations.condensed import discretize, linearize  # it imports layout

    x0, u0 = initial_conditions(spec)
    with np.errstate(all="ignore"):
        lin = linearize(model, x0, u0)
        disc = discretize(lin, spec.mpc.sample_time)
    a, b, _ = augmented(disc)
    qz = stage_hessian(lin, np.asarray(spec.mpc.output_weights), spec.mpc.input_weights)
    r = np.diag(np.asarray(spec.mpc.input_rate_weights, dtype=float))
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(qz))):
        raise refuse("the model's linearization at the simulation's initial state "
                                  "and input is not finite")
    try:
        pi = scipy.linalg.solve_discrete_are(a, b, qz, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise refuse(
            "the discrete Riccati equation of the linearization at the simulation's initial "
            "state has no stabilizing solution (an unstable mode the input cannot move, or one "
            f"the output weights do not see): {exc}") from None
    pi = 0.5 * (pi + pi.T)
    m = r + b.T @ pi @ b
    gain = np.linalg.solve(m, b.T @ pi @ a)
    residual = a.T @ pi @ a - pi - a.T @ pi @ b @ gain + qz
    scale = max(1.0, float(np.max(np.abs(pi))))
    closed = a - b @ gain
    radius = float(np.max(np.abs(np.linalg.eigvals(closed))))
    if not np.all(np.isfinite(pi)) or float(np.max(np.abs(residual))) > RESIDUAL_LIMIT * scale:
        raise refuse("the discrete Riccati equation of the linearization at the "
                                  "simulation's initial state has no accurate solution")
    if radius > RADIUS_LIMIT:
        raise refuse(
            f"the LQR closed loop at the simulation's initial state is not stable (spectral "
            f"radius {radius:.12g}): a mode the output weights do not see cannot be steered")
    nz = a.shape[0]
    t = np.linalg.inv(np.eye(nz) - closed.T)
    return TerminalCost(hessian=pi - qz, on_gradient=t - np.eye(nz), on_drift=t @ closed.T @ pi,
                        riccati=pi, gain=gain, radius=radius, x_design=x0, u_design=u0)


def terminal_terms(cost: TerminalCost, lin: Linearization, disc: Discretization,
                   output_weights: Array, input_weights: Array | None, r_last: Array,
                   zbar: Array) -> tuple[Array, Array]:
    """``H`` and ``h`` of the module docstring at the point ``zbar = [xbar; ubar]`` of the
    linearization ``lin, disc``, with the last reference row ``r_last`` (outputs, then input
    references when the inputs are weighted)."""
    nx = lin.C_c.shape[1]
    ny = lin.C_c.shape[0]
    xbar, ubar = zbar[:nx], zbar[nx:]
    cz = np.hstack([lin.C_c, lin.D_c])
    ybar = cz @ zbar + lin.y_c
    g0 = cz.T @ (np.asarray(output_weights, dtype=float) * (ybar - r_last[:ny]))
    if input_weights is not None:
        g0[nx:] += np.asarray(input_weights, dtype=float) * (ubar - r_last[ny:])
    drift = np.zeros_like(zbar)
    drift[:nx] = disc.A_d @ xbar + disc.B_d @ ubar + disc.K_d - xbar
    h = cost.on_gradient @ g0 + cost.on_drift @ drift - cost.hessian @ zbar
    return cost.hessian, h


def condensed_terms(terms: tuple[Array, Array], sens_x: Array, x_free: Array, u_prev: Array
                    ) -> tuple[Array, Array]:
    """The terminal term in the increments: with ``z_N = zf + S du``, ``S = [S_x; I .. I]``
    (``u_{k+N-1} = u_prev + sum du``) and ``zf = [x_free; u_prev]``, it adds ``S' H S`` to
    ``P`` and ``S' (H zf + h)`` to ``q`` (``sens_x``: ``NX x N NU``)."""
    hessian, h = terms
    nu = len(u_prev)
    s = np.vstack([sens_x, np.tile(np.eye(nu), sens_x.shape[1] // nu)])
    zf = np.concatenate([x_free, u_prev])
    return s.T @ hessian @ s, s.T @ (hessian @ zf + h)
