"""Validated spec -> symbolic model: sympy expressions and their Jacobians.

The dynamics are ``M(x, u) * d/dt x_S = f_S(x, u)`` for the mass-matrix states ``S`` and
``d/dt x_i = f_i(x, u)`` for the others. We never form ``M^-1`` symbolically (it explodes for a
6x6 matrix); instead, with ``F_S = M^-1 f_S``, differentiating ``M F_S = f_S`` gives

    dF_S/dz = M^-1 (df_S/dz - d(M v)/dz |_{v = F_S}),   z = (x, u),

so the symbolic stage provides ``df/dz`` and ``d(M v)/dz`` with ``v`` a vector of placeholder
symbols, and the numeric stages (numpy here, C later) solve with one factorization of ``M``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import sympy as sp

from . import expr as ex
from .errors import ModelFileError
from .spec import ModelSpec

_FUNCTIONS: dict[str, sp.Function] = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "asin": sp.asin, "acos": sp.acos,
    "atan": sp.atan, "atan2": sp.atan2, "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt,
}
_DOUBLE_MAX = 1.7976931348623157e308
#: Exact constants (integers, numerator and denominator of fractions) stay below this many bits:
#: beyond it exact arithmetic gets slow and Python refuses to print them (4300 digits).
_MAX_CONSTANT_BITS = 4096


@dataclass(frozen=True)
class SymbolicModel:
    """Symbolic dynamics, outputs, constraint functions and their Jacobians.

    Attributes
    ----------
    x, u
        State and input symbols, in the spec's order.
    f
        Right-hand sides of the dynamics entries (``n_x``); for mass-matrix states this is the
        right-hand side ``f_S`` of ``M d/dt x_S = f_S``, not the derivative itself.
    mass, mass_index, v
        The mass matrix, the indices of its states in ``x``, and the placeholder symbols for
        ``d/dt x_S`` (empty when the model has no mass matrix).
    y, g
        Outputs and constraint functions (one per spec constraint).
    f_x, f_u, y_x, y_u, g_x, g_u
        Jacobians of ``f``, ``y`` and ``g`` with respect to ``x`` and ``u``.
    mv_x, mv_u
        Jacobians of ``M(x, u) v`` with respect to ``x`` and ``u`` (functions of ``x, u, v``).
    """

    spec: ModelSpec
    x: tuple[sp.Symbol, ...]
    u: tuple[sp.Symbol, ...]
    v: tuple[sp.Symbol, ...]
    f: sp.ImmutableMatrix
    mass: sp.ImmutableMatrix | None
    mass_index: tuple[int, ...]
    y: sp.ImmutableMatrix
    g: sp.ImmutableMatrix
    f_x: sp.ImmutableMatrix
    f_u: sp.ImmutableMatrix
    y_x: sp.ImmutableMatrix
    y_u: sp.ImmutableMatrix
    g_x: sp.ImmutableMatrix
    g_u: sp.ImmutableMatrix
    mv_x: sp.ImmutableMatrix | None
    mv_u: sp.ImmutableMatrix | None

    @property
    def nx(self) -> int:
        return len(self.x)

    @property
    def nu(self) -> int:
        return len(self.u)


class _Builder:
    """Turns expression trees into sympy with parameters as exact binary64 constants."""

    def __init__(self, spec: ModelSpec) -> None:
        self.spec = spec
        self.scope: dict[str, sp.Expr] = {"pi": sp.pi}
        for name, value in spec.parameters:
            self.scope[name] = sp.Float(value)  # 53-bit: exactly the double the user wrote
        self.x = tuple(sp.Symbol(s, real=True) for s in spec.states)
        self.u = tuple(sp.Symbol(s, real=True) for s in spec.inputs)
        self.scope.update(zip(spec.states, self.x))
        self.scope.update(zip(spec.inputs, self.u))
        for name, tree in spec.definitions:
            self.scope[name] = self.build(tree, f"definitions.{name}")

    def build(self, tree: ex.Expr, key: str) -> sp.Expr:
        try:
            result = self._build(tree)
        except (OverflowError, ValueError, ZeroDivisionError) as exc:
            raise ModelFileError(self.spec.file, key, f"constant arithmetic fails: {exc}") \
                from None
        self._check_finite(result, key)
        return result

    def _build(self, tree: ex.Expr) -> sp.Expr:
        return ex.fold(tree, self._leaf, lambda a: -a, self._binop,
                       lambda func, args: _FUNCTIONS[func](*args))

    def _leaf(self, tree: ex.Num | ex.Name) -> sp.Expr:
        if isinstance(tree, ex.Name):
            return self.scope[tree.id]
        value = tree.value
        return sp.Integer(value) if isinstance(value, int) else sp.Float(value)

    def _binop(self, op: str, left: sp.Expr, right: sp.Expr) -> sp.Expr:
        if op == "+":
            return left + right
        if op == "-":
            return left - right
        if op == "*":
            return left * right
        if op == "/":
            if right == 0:
                raise ZeroDivisionError("division by zero")
            return left / right
        if left.is_number and right.is_number and not (right.is_Integer and left.is_Rational):
            # A constant power with a float part is evaluated in binary64, so a chain like
            # 10.0**(10**10) cannot make sympy compute with huge numbers.
            return sp.Float(math.pow(float(left), float(right)))
        if left.is_Rational and right.is_Integer and abs(int(right)) * max(
                1, _bits(left)) > _MAX_CONSTANT_BITS:
            raise OverflowError("constant power is too large")
        return left**right

    def _check_finite(self, value: sp.Expr, key: str) -> None:
        for atom in value.atoms(sp.Number):
            if atom.is_Rational and _bits(atom) > _MAX_CONSTANT_BITS:
                raise ModelFileError(self.spec.file, key, "constant arithmetic gives a number "
                                     f"of more than {_MAX_CONSTANT_BITS} bits")
            if atom.is_Float or atom.is_Rational:
                magnitude = abs(float(atom)) if abs(atom) < 10**400 else math.inf
                if not magnitude <= _DOUBLE_MAX:
                    raise ModelFileError(self.spec.file, key,
                                         f"constant {sp.Float(atom, 4)} is not a finite double")
        if value.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
            raise ModelFileError(self.spec.file, key, "expression is infinite or undefined")
        # sqrt(-1) becomes I and log(-1) I*pi; acos(2) stays unevaluated but is not real either.
        if value.has(sp.I) or any(f.is_number and f.is_extended_real is False
                                  for f in value.atoms(sp.Function)):
            raise ModelFileError(self.spec.file, key, "expression has a constant that is not a "
                                 "real number (a function outside its domain)")


def _bits(value: sp.Rational) -> int:
    """Bits of the larger of the numerator and denominator of an exact constant."""
    return max(int(abs(value.p)).bit_length(), int(value.q).bit_length())


def build_symbolic(spec: ModelSpec) -> SymbolicModel:
    """Build the symbolic model of a validated spec (never mutates the spec)."""
    b = _Builder(spec)
    x, u = b.x, b.u
    f = sp.ImmutableMatrix([b.build(tree, f"dynamics.{s}")
                            for s, tree in zip(spec.states, spec.dynamics)])
    y = sp.ImmutableMatrix([b.build(tree, f"outputs.{n}") for n, tree in spec.outputs])
    g_list = []
    for c in spec.constraints:
        key = f"constraints.{c.name}"
        if c.kind == "output":
            tree = dict(spec.outputs)[c.name]
            g_list.append(b.build(tree, key))
        else:
            g_list.append(b.scope[c.name])
    g = sp.ImmutableMatrix(len(g_list), 1, g_list)

    xs, us = sp.Matrix(x), sp.Matrix(u)
    mass = None
    mass_index: tuple[int, ...] = ()
    v: tuple[sp.Symbol, ...] = ()
    mv_x = mv_u = None
    if spec.mass_matrix is not None:
        mm = spec.mass_matrix
        mass = sp.ImmutableMatrix([[b.build(e, f"mass_matrix.matrix[{i}][{j}]")
                                    for j, e in enumerate(row)]
                                   for i, row in enumerate(mm.matrix)])
        mass_index = tuple(spec.states.index(s) for s in mm.states)
        v = tuple(sp.Symbol(f"slmpc_v{i}", real=True) for i in range(len(mass_index)))
        mv = mass * sp.Matrix(v)
        mv_x = sp.ImmutableMatrix(mv.jacobian(xs))
        mv_u = sp.ImmutableMatrix(mv.jacobian(us))

    def jac(m: sp.ImmutableMatrix, wrt: sp.Matrix) -> sp.ImmutableMatrix:
        if m.rows == 0:
            return sp.ImmutableMatrix.zeros(0, wrt.rows)
        return sp.ImmutableMatrix(m.jacobian(wrt))

    return SymbolicModel(
        spec=spec, x=x, u=u, v=v, f=f, mass=mass, mass_index=mass_index, y=y, g=g,
        f_x=jac(f, xs), f_u=jac(f, us), y_x=jac(y, xs), y_u=jac(y, us),
        g_x=jac(g, xs), g_u=jac(g, us), mv_x=mv_x, mv_u=mv_u)
