"""Symbolic model -> C statements: sympy's C99 printer with common-subexpression elimination.

What we change in sympy's printer, and why:

* every floating constant is printed as the shortest literal that reads back as its value in
  the generated type (:func:`slmpcgen.codegen.creal.literal`: ``0.559``, not
  ``0.55900000000000005``;
  ``0.1f`` in the float build), and a non-finite constant is refused;
* in the float build every math call is its float form (``cosf``, ``sqrtf``): sympy's
  ``type_aliases`` setting, so no double routine is called;
* ``pi`` is printed as a number: ``M_PI`` is not C99;
* small integer powers become products (``x*x``, not ``pow(x, 2)``);
* no user name ever becomes a C identifier: states, inputs and placeholders are printed as
  ``x[i]``, ``u[i]``, ``v[i]`` and temporaries as ``slmpc_t<n>``, so no model can clash with C,
  its library or the generated code (the names appear in comments only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import sympy as sp
from sympy.codegen.ast import float32
from sympy.codegen.ast import real as sympy_real
from sympy.codegen.rewriting import create_expand_pow_optimization
from sympy.printing.c import C99CodePrinter

from slmpcgen.codegen.creal import Real, literal
from slmpcgen.errors import SlmpcgenError

#: Integer powers up to this become products of a symbol (its base is made a temporary first).
MAX_EXPANDED_POWER = 8
_EXPAND_POW = create_expand_pow_optimization(MAX_EXPANDED_POWER)


class CodegenError(SlmpcgenError):
    """The model cannot be printed as C (for example a non-finite constant)."""


class _Printer(C99CodePrinter):  # type: ignore[misc]
    """C99 printer with exact shortest constants and no ``M_PI``."""

    def __init__(self, real: Real) -> None:
        settings: dict[str, Any] = {"strict": True}
        if real == "float":
            settings["type_aliases"] = {sympy_real: float32}
        super().__init__(settings)
        self.real = real

    def _number(self, value: float) -> str:
        try:
            return literal(value, self.real)
        except ValueError as exc:
            raise CodegenError(str(exc)) from None

    def _print_Float(self, expr: Any) -> str:
        return self._number(float(expr))

    def _print_Pi(self, expr: Any) -> str:
        return self._number(math.pi)

    def _print_Exp1(self, expr: Any) -> str:
        return self._number(math.e)

    def _print_Rational(self, expr: Any) -> str:
        return self._number(float(expr))

    def _print_Integer(self, expr: Any) -> str:
        return self._number(float(expr))


@dataclass(frozen=True)
class CFunction:
    """One straight-line C function: temporaries then assignments to ``out[i]``."""

    name: str
    comment: str
    args: tuple[str, ...]  # e.g. ("x", "u"): each a const real* argument
    temporaries: tuple[tuple[str, str], ...]  # (name, C expression)
    assignments: tuple[tuple[int, str], ...]  # (index into out, C expression)
    size: int
    unused: tuple[str, ...]  # arguments the body does not read (cast to void in C)


def argument_symbols(names: Sequence[sp.Symbol], array: str) -> dict[sp.Symbol, sp.Symbol]:
    """Map each model symbol to a symbol printed as ``array[i]``."""
    return {s: sp.Symbol(f"{array}[{i}]", real=True) for i, s in enumerate(names)}


def straight_line(name: str, comment: str, args: tuple[str, ...],
                  exprs: Sequence[sp.Expr], rename: dict[sp.Symbol, sp.Symbol],
                  real: Real = "double") -> CFunction:
    """Print ``out[i] = exprs[i]`` for every entry with shared subexpressions hoisted once."""
    printer = _Printer(real)
    # pi as a binary64 constant lets products of constants fold into one literal.
    rename = {**rename, sp.pi: sp.Float(math.pi)}
    renamed = [sp.sympify(e).xreplace(rename) for e in exprs]
    names = sp.numbered_symbols("slmpc_t")
    temps, reduced = sp.cse(renamed, symbols=names, order="canonical")
    temps, reduced = _hoist_power_bases(temps, reduced, names)
    order = {sym: sp.Symbol(f"slmpc_t{k}", real=True) for k, (sym, _) in enumerate(temps)}
    temps = [(order[sym], value.xreplace(order)) for sym, value in temps]
    reduced = [e.xreplace(order) for e in reduced]
    temporaries = tuple((str(sym), printer.doprint(_EXPAND_POW(value))) for sym, value in temps)
    assignments = tuple((i, printer.doprint(_EXPAND_POW(e))) for i, e in enumerate(reduced))
    used = {sym.name.split("[")[0] for e in renamed for sym in e.free_symbols}
    unused = tuple(a for a in args if a not in used)
    return CFunction(name, comment, args, temporaries, assignments, len(exprs), unused)


def _hoist_power_bases(temps: list[tuple[sp.Symbol, sp.Expr]], reduced: list[sp.Expr],
                       names: Any) -> tuple[list[tuple[sp.Symbol, sp.Expr]], list[sp.Expr]]:
    """Give every compound base of a small integer power its own temporary, so that the power
    is printed as a product of that temporary (``t*t``) instead of ``pow(..., 2)``."""
    out: list[tuple[sp.Symbol, sp.Expr]] = []

    def hoist(e: sp.Expr) -> sp.Expr:
        def is_target(p: sp.Expr) -> bool:
            return (isinstance(p, sp.Pow) and p.exp.is_Integer and not p.base.is_Symbol
                    and 2 <= abs(int(p.exp)) <= MAX_EXPANDED_POWER)

        def replace(p: sp.Pow) -> sp.Expr:
            base = hoist(p.base)
            sym = next(names)
            out.append((sym, base))
            return sp.Pow(sym, p.exp)

        return e.replace(is_target, replace)

    for sym, value in temps:
        value = hoist(value)
        out.append((sym, value))
    reduced = [hoist(e) for e in reduced]
    return out, reduced
