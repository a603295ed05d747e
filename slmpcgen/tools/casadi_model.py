"""Validated spec -> CasADi model: dynamics, outputs, constraint functions and an RK4 map.

The NMPC baseline (:mod:`slmpcgen.tools.nmpc`) needs the model as CasADi ``SX`` expressions so that
IPOPT gets exact first and second derivatives. They are built from the spec's own expression
trees with :func:`slmpcgen.model.expr.fold`, as :mod:`slmpcgen.model.symbolic` builds the sympy
model: the
user's text never reaches ``eval`` or a string-to-expression parser. Parameters are the exact
binary64 values of the file, ``pi`` is ``math.pi``; a subexpression with no state or input in it
is computed in binary64 right away (as :func:`slmpcgen.model.expr.evaluate` would), everything else
becomes a CasADi node. The mass-matrix rows ``M(x, u) d/dt x_S = f_S`` are solved with
``casadi.solve`` (a symbolic QR of the small matrix ``M``), never with an explicit inverse.

CasADi is an optional extra (``slmpcgen[nmpc]``): it is imported only when a model is built, and
its absence is a :class:`NmpcUnavailableError` telling the user what to install.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import ModelFileError, SlmpcgenError
from slmpcgen.model import expr as ex
from slmpcgen.model.spec import ModelSpec

#: RK4 substeps per sample of :attr:`CasadiModel.step`. Measured on the VSA example
#: (``tests/test_nmpc.py``): over one 10 ms sample from 20 seeded points (states around the
#: operating point, inputs across their bounds), the largest entry of ``step(x, u) - x(T_s)``
#: against ``solve_ivp`` DOP853 at rtol = atol = 1e-12 is 1.7e-7 with 8 substeps, 3.3e-8 with
#: 12, 1.1e-8 with 16, 4.4e-9 with 20 and 2.1e-9 with 24 (fourth order; the error is in the
#: actuator rates, whose spring-motor modes are the fastest). 20 is the smallest round count
#: within the 1e-8 asked of the NMPC's prediction model. The NLP's derivative evaluations, most
#: of IPOPT's time, grow linearly with the count: pass fewer substeps for a faster, less exact
#: baseline.
RK4_SUBSTEPS = 20

_CASADI_FUNCTIONS = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
                     "tanh", "exp", "log", "sqrt")
_FLOAT_FUNCTIONS: dict[str, Callable[..., float]] = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "asin": math.asin, "acos": math.acos,
    "atan": math.atan, "atan2": math.atan2, "sinh": math.sinh, "cosh": math.cosh,
    "tanh": math.tanh, "exp": math.exp, "log": math.log, "sqrt": math.sqrt,
}
INSTALL_HINT = "pip install 'slmpcgen[nmpc]'"


class NmpcUnavailableError(SlmpcgenError):
    """CasADi (the NMPC baseline's optional dependency) is not installed."""


def import_casadi() -> Any:
    """The ``casadi`` module, or :class:`NmpcUnavailableError` with the install command."""
    try:
        return importlib.import_module("casadi")
    except ImportError:
        raise NmpcUnavailableError(
            f"the NMPC baseline needs CasADi, which is not installed: {INSTALL_HINT}") from None


@dataclass(frozen=True)
class CasadiModel:
    """The model as CasADi functions of ``(x, u)`` (column vectors in the spec's order).

    Attributes
    ----------
    spec
        The validated model.
    dynamics
        ``casadi.Function`` ``(x, u) -> d/dt x`` with the mass-matrix rows solved.
    outputs, constraints
        ``casadi.Function`` ``(x, u) -> y`` and ``(x, u) -> g`` (one entry per spec constraint).
    step
        ``casadi.Function`` ``(x, u) -> x(T_s)``: explicit RK4 over one sample with ``substeps``
        equal substeps under a constant input.
    substeps
        RK4 substeps per sample.
    """

    spec: ModelSpec
    dynamics: Any
    outputs: Any
    constraints: Any
    step: Any
    substeps: int

    def simulate_step(self, x: Array, u: Array) -> Array:
        """One sample of :attr:`step` on numbers."""
        return np.asarray(self.step(x, u), dtype=float).reshape(-1)


class _Builder:
    """Expression trees -> CasADi ``SX`` (or ``float`` where no state or input is involved)."""

    def __init__(self, ca: Any, spec: ModelSpec, x: Any, u: Any) -> None:
        self.ca = ca
        self.spec = spec
        self.scope: dict[str, Any] = {"pi": math.pi}
        self.scope.update((name, float(value)) for name, value in spec.parameters)
        self.scope.update((name, x[i]) for i, name in enumerate(spec.states))
        self.scope.update((name, u[i]) for i, name in enumerate(spec.inputs))
        for name, tree in spec.definitions:
            self.scope[name] = self.build(tree, f"definitions.{name}")

    def build(self, tree: ex.Expr, key: str) -> Any:
        try:
            return ex.fold(tree, self._leaf, lambda a: -a, self._binop, self._call)
        except (OverflowError, ValueError, ZeroDivisionError) as exc:
            raise ModelFileError(self.spec.file, key, f"constant arithmetic fails: {exc}") \
                from None

    def _leaf(self, tree: ex.Num | ex.Name) -> Any:
        if isinstance(tree, ex.Name):
            return self.scope[tree.id]
        return float(tree.value)

    def _binop(self, op: str, left: Any, right: Any) -> Any:
        constant = isinstance(left, float) and isinstance(right, float)
        if op == "+":
            return left + right
        if op == "-":
            return left - right
        if op == "*":
            return left * right
        if op == "/":
            if constant and right == 0.0:
                raise ZeroDivisionError("division by zero")
            return left / right
        if constant:
            return math.pow(left, right)  # ValueError where the real power is undefined
        return self.ca.power(left, right)

    def _call(self, func: str, args: list[Any]) -> Any:
        if all(isinstance(a, float) for a in args):
            return _FLOAT_FUNCTIONS[func](*args)
        return getattr(self.ca, func)(*args)


def build_casadi(spec: ModelSpec, substeps: int = RK4_SUBSTEPS) -> CasadiModel:
    """Build the CasADi model of a validated spec (never mutates the spec).

    Raises
    ------
    NmpcUnavailableError
        If CasADi is not installed.
    ModelFileError
        If constant arithmetic in the file fails (as the sympy stage reports it).
    """
    if substeps < 1:
        raise ValueError("substeps must be at least 1")
    ca = import_casadi()
    x = ca.SX.sym("x", spec.nx)
    u = ca.SX.sym("u", spec.nu)
    b = _Builder(ca, spec, x, u)

    def column(values: list[Any]) -> Any:
        return ca.vertcat(*[ca.SX(v) if isinstance(v, float) else v for v in values]) \
            if values else ca.SX(0, 1)

    rows = [b.build(tree, f"dynamics.{s}") for s, tree in zip(spec.states, spec.dynamics)]
    if spec.mass_matrix is not None:
        mm = spec.mass_matrix
        index = [spec.states.index(s) for s in mm.states]
        mass = ca.vertcat(*[ca.horzcat(*[ca.SX(e) if isinstance(e, float) else e for e in
                                         [b.build(entry, f"mass_matrix.matrix[{i}][{j}]")
                                          for j, entry in enumerate(row)]])
                            for i, row in enumerate(mm.matrix)])
        solved = ca.solve(mass, column([rows[i] for i in index]))
        for k, i in enumerate(index):
            rows[i] = solved[k]
    xdot = column(rows)
    y = column([b.build(tree, f"outputs.{name}") for name, tree in spec.outputs])
    g = column([b.build(spec.output_expression(c.name), f"constraints.{c.name}")
                if c.kind == "output"
                else b.scope[c.name] for c in spec.constraints])

    dynamics = ca.Function("dynamics", [x, u], [xdot], ["x", "u"], ["xdot"])
    h = spec.mpc.sample_time / substeps
    state = x
    for _ in range(substeps):
        k1 = dynamics(state, u)
        k2 = dynamics(state + (h / 2) * k1, u)
        k3 = dynamics(state + (h / 2) * k2, u)
        k4 = dynamics(state + h * k3, u)
        state = state + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return CasadiModel(
        spec=spec, dynamics=dynamics,
        outputs=ca.Function("outputs", [x, u], [y], ["x", "u"], ["y"]),
        constraints=ca.Function("constraints", [x, u], [g], ["x", "u"], ["g"]),
        step=ca.Function("step", [x, u], [state], ["x", "u"], ["x_next"]),
        substeps=substeps)
