"""Symbolic model -> numpy functions: dynamics, outputs, constraints and their Jacobians.

The functions are made with ``sympy.lambdify`` from our own sympy trees (the user's text never
reaches it: it was parsed into a whitelisted tree first). Arguments are dummified so no user
name can shadow anything inside the generated function. The mass-matrix system is solved
numerically with LAPACK's LU (``numpy.linalg.solve``), as the C code will do with its own LU.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy as sp

from slmpcgen.arrays import Array
from slmpcgen.model import expr as ex
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import SymbolicModel

_Fn = Callable[..., object]


def _lambdify(args: list[sp.Symbol], expr: sp.ImmutableMatrix) -> _Fn:
    fn: _Fn = sp.lambdify(args, expr, modules="numpy", dummify=True, cse=True)
    return fn


@dataclass(frozen=True)
class Linear:
    """A Jacobian linearization ``h(x, u) ~ h0 + J_x (x - x_op) + J_u (u - u_op)``."""

    value: Array
    jac_x: Array
    jac_u: Array


class NumericModel:
    """Numeric evaluation of a :class:`SymbolicModel` (vectors in, numpy arrays out)."""

    def __init__(self, model: SymbolicModel) -> None:
        self.model = model
        self.nx, self.nu = model.nx, model.nu
        self.ny, self.ng = model.y.rows, model.g.rows
        args = [*model.x, *model.u, *model.p]
        #: The runtime parameters' values (the model file's until :meth:`with_parameters`).
        self.p = np.array([r.value for r in model.spec.runtime_parameters], dtype=float)
        self._f = _lambdify(args, model.f)
        self._fj = _lambdify(args, sp.ImmutableMatrix.hstack(model.f_x, model.f_u))
        self._y = _lambdify(args, model.y)
        self._yj = _lambdify(args, sp.ImmutableMatrix.hstack(model.y_x, model.y_u))
        self._g = _lambdify(args, model.g)
        self._gj = _lambdify(args, sp.ImmutableMatrix.hstack(model.g_x, model.g_u))
        self._index = np.array(model.mass_index, dtype=int)
        self._mass: _Fn | None = None
        self._mvj: _Fn | None = None
        if model.mass is not None:
            assert model.mv_x is not None and model.mv_u is not None
            self._mass = _lambdify(args, model.mass)
            self._mvj = _lambdify([*args, *model.v],
                                  sp.ImmutableMatrix.hstack(model.mv_x, model.mv_u))

    def _eval(self, fn: _Fn, rows: int, cols: int, *values: float) -> Array:
        return np.asarray(fn(*values), dtype=float).reshape(rows, cols)

    def _z(self, x: Array, u: Array) -> tuple[float, ...]:
        return (*x, *u, *self.p)

    def with_parameters(self, values: Array) -> NumericModel:
        """This model with the runtime parameters set to ``values`` (declared order); the
        compiled functions are shared."""
        values = np.asarray(values, dtype=float).reshape(-1)
        if values.shape != self.p.shape:
            raise ValueError(f"expected {self.p.size} runtime parameters, got {values.size}")
        other = copy.copy(self)
        other.p = values.copy()
        return other

    def dynamics(self, x: Array, u: Array) -> Array:
        """``d/dt x = F(x, u)`` with the mass-matrix rows solved."""
        z = self._z(x, u)
        xdot = self._eval(self._f, self.nx, 1, *z)[:, 0]
        if self._mass is not None:
            m = self._eval(self._mass, len(self._index), len(self._index), *z)
            xdot[self._index] = np.linalg.solve(m, xdot[self._index])
        return xdot

    def linearize_dynamics(self, x: Array, u: Array) -> Linear:
        """``F(x, u)``, ``A_c = dF/dx`` and ``B_c = dF/du`` at one point."""
        z = self._z(x, u)
        nx = self.nx
        f = self._eval(self._f, nx, 1, *z)[:, 0]
        jac = self._eval(self._fj, nx, nx + self.nu, *z)
        if self._mass is not None:
            assert self._mvj is not None
            idx = self._index
            m = self._eval(self._mass, len(idx), len(idx), *z)
            f[idx] = np.linalg.solve(m, f[idx])
            mvj = self._eval(self._mvj, len(idx), nx + self.nu, *z, *f[idx])
            jac[idx] = np.linalg.solve(m, jac[idx] - mvj)
        return Linear(f, jac[:, :nx], jac[:, nx:])

    def outputs(self, x: Array, u: Array) -> Array:
        return self._eval(self._y, self.ny, 1, *self._z(x, u))[:, 0]

    def linearize_outputs(self, x: Array, u: Array) -> Linear:
        z = self._z(x, u)
        jac = self._eval(self._yj, self.ny, self.nx + self.nu, *z)
        return Linear(self.outputs(x, u), jac[:, :self.nx], jac[:, self.nx:])

    def constraints(self, x: Array, u: Array) -> Array:
        if self.ng == 0:
            return np.zeros(0)
        return self._eval(self._g, self.ng, 1, *self._z(x, u))[:, 0]

    def linearize_constraints(self, x: Array, u: Array) -> Linear:
        if self.ng == 0:
            return Linear(np.zeros(0), np.zeros((0, self.nx)), np.zeros((0, self.nu)))
        jac = self._eval(self._gj, self.ng, self.nx + self.nu, *self._z(x, u))
        return Linear(self.constraints(x, u), jac[:, :self.nx], jac[:, self.nx:])


def initial_conditions(spec: ModelSpec) -> tuple[Array, Array]:
    """The spec's ``simulation`` initial state and input, evaluated (they use parameters only)."""
    scope = dict(spec.parameters)
    return (np.array([ex.evaluate(e, scope) for e in spec.simulation.initial_state]),
            np.array([ex.evaluate(e, scope) for e in spec.simulation.initial_input]))
