"""How modes ltv and sqp discretize one interval of the horizon at its operating point
``(xbar, ubar)`` (``mpc.integrator``), the numpy reference of ``<p>_discretize`` and
``<p>_rk4`` in the generated C.

* ``exact``: the zero-order hold of the interval's linearization, the augmented matrix
  exponential (:func:`slmpcgen.formulations.condensed.discretize`). Its ``xbar_{i+1}`` is the
  exponential-Euler step of the nonlinear model: exact for a linear one, first order in the
  sample time otherwise.
* ``rk4``: ``M = mpc.rk4_steps`` classical RK4 steps of ``h = Ts / M`` of the nonlinear model
  ``phi(xbar, ubar)`` with their sensitivities (the derivative of each stage by the chain rule,
  "internal numerical differentiation" exactly):

      A_d = d phi / d x,  B_d = d phi / d u,  K_d = phi(xbar, ubar) - A_d xbar - B_d ubar,

  so that ``A_d x + B_d u + K_d`` is the first-order expansion of the RK4 map at the operating
  point, and ``xbar_{i+1} = phi(xbar_i, ubar_i)``. RK4 is fourth order in ``h`` against the
  nonlinear model, and its sensitivities are the exact derivatives of that map. It costs
  ``4 M`` evaluations of ``F`` and its Jacobian and ``4 M`` products of an ``n_x x n_x`` with an
  ``n_x x (n_x + n_u)`` matrix per interval, and no matrix exponential.
"""

from __future__ import annotations

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.stages import Discretization
from slmpcgen.model.numeric import NumericModel

#: The RK4 tableau's nodes (as multiples of h) and weights.
RK4_NODES = (0.0, 0.5, 0.5, 1.0)
RK4_WEIGHTS = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def rk4_discretize(model: NumericModel, x: Array, u: Array, sample_time: float,
                   steps: int) -> tuple[Discretization, Array]:
    """``steps`` RK4 steps from ``(x, u)`` over ``sample_time``: the affine expansion of the map
    and its value ``phi(x, u)``."""
    nx, nu = model.nx, model.nu
    h = sample_time / steps
    state = np.array(x, dtype=float)
    # sens = d state / d [x0; u]
    sens = np.hstack([np.eye(nx), np.zeros((nx, nu))])
    du = np.hstack([np.zeros((nu, nx)), np.eye(nu)])
    for _ in range(steps):
        k_prev = np.zeros(nx)
        dk_prev = np.zeros((nx, nx + nu))
        acc = np.zeros(nx)
        dacc = np.zeros((nx, nx + nu))
        for node, weight in zip(RK4_NODES, RK4_WEIGHTS):
            point = state + node * h * k_prev
            dpoint = sens + node * h * dk_prev
            lin = model.linearize_dynamics(point, u)
            k_prev = lin.value
            dk_prev = lin.jac_x @ dpoint + lin.jac_u @ du
            acc += weight * k_prev
            dacc += weight * dk_prev
        state = state + h * acc
        sens = sens + h * dacc
    a_d, b_d = sens[:, :nx], sens[:, nx:]
    return Discretization(A_d=a_d, B_d=b_d, K_d=state - a_d @ x - b_d @ u), state
