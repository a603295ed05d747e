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
import random
import signal
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import sympy as sp

from slmpcgen.errors import ModelFileError
from slmpcgen.limits import LIMITS
from slmpcgen.model import expr as ex
from slmpcgen.model.spec import ModelSpec

_FUNCTIONS: dict[str, sp.Function] = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "asin": sp.asin, "acos": sp.acos,
    "atan": sp.atan, "atan2": sp.atan2, "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt,
}
_DOUBLE_MAX = 1.7976931348623157e308
#: Exact constants (integers, numerator and denominator of fractions) stay below this many bits:
#: beyond it exact arithmetic gets slow and Python refuses to print them (4300 digits).
_MAX_CONSTANT_BITS = LIMITS.constant_bits
#: How much of a sympy expression a message quotes.
_QUOTED = 60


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
    p
        The runtime parameters' symbols.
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
    #: The runtime parameters' symbols (``spec.runtime_parameters``' order): arguments of every
    #: function, never constants; empty without runtime parameters.
    p: tuple[sp.Symbol, ...] = ()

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
        runtime = {r.name for r in spec.runtime_parameters}
        for name, value in spec.parameters:
            if name not in runtime:
                self.scope[name] = sp.Float(value)  # 53-bit: exactly the double the user wrote
        self.p = tuple(sp.Symbol(r.name, real=True) for r in spec.runtime_parameters)
        self.scope.update(zip((r.name for r in spec.runtime_parameters), self.p))
        self.x = tuple(sp.Symbol(s, real=True) for s in spec.states)
        self.u = tuple(sp.Symbol(s, real=True) for s in spec.inputs)
        self.scope.update(zip(spec.states, self.x))
        self.scope.update(zip(spec.inputs, self.u))
        #: The double value of every constant node built so far (None: not a constant).
        self.constants = DoubleEvaluator(strict=True)
        for name, tree in spec.definitions:
            self.scope[name] = self.build(tree, f"definitions.{name}")

    def build(self, tree: ex.Expr, key: str) -> sp.Expr:
        try:
            result = self._build(tree)
        except (OverflowError, ValueError, ZeroDivisionError) as exc:
            raise ModelFileError(self.spec.file, key, f"constant arithmetic fails: {exc}") \
                from None
        except _NotFinite as exc:
            raise ModelFileError(self.spec.file, key, str(exc)) from None
        self._check_finite(result, key)
        return result

    def _build(self, tree: ex.Expr) -> sp.Expr:
        return ex.fold(tree, self._leaf, self._neg, self._binop, self._call)

    def _checked(self, unevaluated: sp.Expr, make: Callable[[], sp.Expr]) -> sp.Expr:
        """``make()``, once the double value of the node as written (``unevaluated``, its
        operands already checked) and then of what sympy made of it are finite when they are
        constants: sympy never evaluates a constant that is not a finite double. Arithmetic on
        exact rationals is left to sympy (exact, its size bounded by the bits check), so an
        intermediate integer beyond the double range is fine when the result is not."""
        if not all(a.is_Rational for a in unevaluated.args):
            self.constants(unevaluated)
        result = make()
        self.constants(result)
        return result

    def _neg(self, a: sp.Expr) -> sp.Expr:
        return self._checked(sp.Mul(-1, a, evaluate=False), lambda: -a)

    def _call(self, func: str, args: list[sp.Expr]) -> sp.Expr:
        fn = _FUNCTIONS[func]
        return self._checked(fn(*args, evaluate=False), lambda: fn(*args))

    def _leaf(self, tree: ex.Num | ex.Name) -> sp.Expr:
        if isinstance(tree, ex.Name):
            return self.scope[tree.id]
        value = tree.value
        return sp.Integer(value) if isinstance(value, int) else sp.Float(value)

    def _binop(self, op: str, left: sp.Expr, right: sp.Expr) -> sp.Expr:
        if op == "+":
            return self._checked(sp.Add(left, right, evaluate=False), lambda: left + right)
        if op == "-":
            return self._checked(sp.Add(left, sp.Mul(-1, right, evaluate=False),
                                        evaluate=False), lambda: left - right)
        if op == "*":
            return self._checked(sp.Mul(left, right, evaluate=False), lambda: left * right)
        if op == "/":
            if right == 0:
                raise ZeroDivisionError("division by zero")
            return self._checked(sp.Mul(left, sp.Pow(right, -1, evaluate=False),
                                        evaluate=False), lambda: left / right)
        lv, rv = self.constants(left), self.constants(right)
        if lv is not None and rv is not None and not (right.is_Integer and left.is_Rational):
            # A constant power with a float part is evaluated in binary64, so a chain like
            # 10.0**(10**10) cannot make sympy compute with huge numbers.
            return sp.Float(math.pow(lv, rv))
        if left.is_Rational and right.is_Integer and abs(int(right)) * max(
                1, _bits(left)) > _MAX_CONSTANT_BITS:
            raise OverflowError("constant power is too large")
        if left.is_Rational and right.is_Integer:
            result = left**right
            self.constants(result)
            return result
        return self._checked(sp.Pow(left, right, evaluate=False), lambda: left**right)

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
            g_list.append(b.build(spec.output_expression(c.name), key))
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
    # what fails at every state is refused before the Jacobians are formed
    entries = [(f"dynamics.{s}", e) for s, e in zip(spec.states, f)]
    entries += [(f"outputs.{n}", e) for (n, _), e in zip(spec.outputs, y)]
    entries += [(f"constraints.{c.name}", e) for c, e in zip(spec.constraints, g_list)]
    if mass is not None:
        entries += [(f"mass_matrix.matrix[{i}][{j}]", mass[i, j])
                    for i in range(mass.rows) for j in range(mass.cols)]
    refuse_never_finite(spec, entries, mass, (*x, *u, *b.p))
    if spec.mass_matrix is not None and mass is not None:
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
        g_x=jac(g, xs), g_u=jac(g, us), mv_x=mv_x, mv_u=mv_u, p=b.p)


# -- double evaluation of sympy trees ---------------------------------------------------------
#
# The generated C computes every constant sub-expression sympy leaves (``sin(exp(700))``) in
# double at run time, and sympy itself evaluates constants with mpmath whenever it asks an
# assumption of them (is this zero? positive?) at a precision that grows with their magnitude:
# ``sin(exp(exp(100)))`` needs e^100 bits. So every constant node is evaluated here first, in
# Python's binary64 (bounded time whatever the value), and one that is not a finite double is
# refused before sympy ever sees it combined with anything else.


class _NotFinite(Exception):
    """A constant sub-expression is refused; the message is the reason."""


def _log(a: float) -> float:
    if a == 0.0:
        raise ZeroDivisionError("log(0)")
    return math.log(a)


def _cot(a: float) -> float:
    return 1.0 / math.tan(a)


_MATH: dict[type, Callable[..., float]] = {
    sp.sin: math.sin, sp.cos: math.cos, sp.tan: math.tan, sp.asin: math.asin,
    sp.acos: math.acos, sp.atan: math.atan, sp.atan2: math.atan2, sp.sinh: math.sinh,
    sp.cosh: math.cosh, sp.tanh: math.tanh, sp.exp: math.exp, sp.log: _log,
    # what sympy rewrites our functions into (tan(pi/2 - a) = cot(a), sqrt(a**2) = |a|, ...)
    sp.cot: _cot, sp.sec: lambda a: 1.0 / math.cos(a), sp.csc: lambda a: 1.0 / math.sin(a),
    sp.acot: lambda a: math.atan(1.0 / a), sp.coth: lambda a: 1.0 / math.tanh(a),
    sp.sech: lambda a: 1.0 / math.cosh(a), sp.csch: lambda a: 1.0 / math.sinh(a),
    sp.asinh: math.asinh, sp.acosh: math.acosh, sp.atanh: math.atanh, sp.Abs: abs,
    sp.sign: lambda a: math.copysign(1.0, a) if a else 0.0,
}


_INFINITIES = frozenset({sp.zoo, sp.oo, -sp.oo, sp.nan})


def _quote(e: sp.Basic) -> str:
    text = str(e)
    return text if len(text) <= _QUOTED else text[:_QUOTED] + "..."


class DoubleEvaluator:
    """Evaluates sympy trees in binary64 as the generated C does, memoized per node.

    ``env`` gives the value of each symbol; a tree with a symbol not in it evaluates to
    ``None`` (not a constant). With ``strict``, a constant that is not a finite double raises
    :class:`_NotFinite` with the reason; otherwise it evaluates to ``inf`` or ``nan``.
    """

    def __init__(self, env: Mapping[sp.Symbol, float] | None = None,
                 strict: bool = False) -> None:
        self.env = dict(env or {})
        self.strict = strict
        self.memo: dict[sp.Basic, float | None] = {}

    def __call__(self, e: sp.Basic) -> float | None:
        memo = self.memo
        if e in memo:
            return memo[e]
        # children first, without recursion (a tree can be deep once definitions are inlined)
        stack = [e]
        while stack:
            node = stack[-1]
            if node in memo:
                stack.pop()
                continue
            pending = [a for a in node.args if a not in memo] if not node.is_Atom else []
            if pending:
                stack.extend(pending)
                continue
            stack.pop()
            memo[node] = self._node(node)
        return memo[e]

    def _bad(self, reason: str, value: float = math.nan) -> float:
        if self.strict:
            raise _NotFinite(reason)
        return value

    def _node(self, e: sp.Basic) -> float | None:
        if e.is_Symbol:
            return self.env.get(e)
        if e in _INFINITIES:
            return self._bad("expression is infinite or undefined")
        if e.is_Number:
            return self._number(e)
        if e is sp.pi:
            return math.pi
        if e is sp.E:
            return math.e
        if e is sp.I or e.is_NumberSymbol:
            return self._bad("expression has a constant that is not a real number (a function "
                             "outside its domain)") if e is sp.I else float(e)
        args = [self.memo[a] for a in e.args]
        if any(a is None for a in args):
            return None
        values: list[float] = args  # type: ignore[assignment]
        if self.strict:
            for a, value in zip(e.args, values):
                if not math.isfinite(value):  # an exact rational beyond the double range
                    return self._bad(f"constant {sp.Float(a, 4)} is not a finite double")
        try:
            if e.is_Add:
                result = math.fsum(values) if all(map(math.isfinite, values)) else sum(values)
            elif e.is_Mul:
                result = 1.0
                for a in values:
                    result *= a
            elif e.is_Pow:
                base, exponent = values
                result = _power(base, exponent)
            elif type(e) in _MATH:
                result = _MATH[type(e)](*values)
            elif isinstance(e, sp.Function) and self.strict:
                result = float(sp.Float(e.func(*[sp.Float(v) for v in values]), 17))
            else:
                return self._bad(f"cannot evaluate {type(e).__name__}") if self.strict else None
        except ValueError:
            return self._bad("expression has a constant that is not a real number (a function "
                             "outside its domain)")
        except ZeroDivisionError:
            return self._bad(f"expression is infinite or undefined: the constant {_quote(e)} "
                             "is infinite", math.inf)
        except (OverflowError, TypeError):
            return self._bad(f"the constant {_quote(e)} is not a finite double (it overflows)",
                             math.inf)
        if not math.isfinite(result):
            if any(not math.isfinite(v) for v in values):
                return self._bad("expression is infinite or undefined", result)
            return self._bad(f"the constant {_quote(e)} is not a finite double (it evaluates "
                             f"to {result!r} in double)", result)
        return result

    def _number(self, e: sp.Number) -> float:
        if e.is_Rational and _bits(e) > _MAX_CONSTANT_BITS:
            return self._bad(f"constant arithmetic gives a number of more than "
                             f"{_MAX_CONSTANT_BITS} bits", math.inf)
        if e.is_Float or e.is_Rational:
            magnitude = abs(float(e)) if abs(e) < 10**400 else math.inf
            if not magnitude <= _DOUBLE_MAX:
                if e.is_Rational and self.strict:
                    # exact: sympy folds it with the other rationals; refused where it is used
                    # in double, or where it is left in the final expression
                    return math.inf
                return self._bad(f"constant {sp.Float(e, 4)} is not a finite double", math.inf)
            return float(e)
        return self._bad("expression is infinite or undefined")  # zoo, oo, -oo, nan


def _power(base: float, exponent: float) -> float:
    """``base**exponent`` as the C prints it: a reciprocal, ``sqrt`` or ``pow``."""
    if base == 0.0 and exponent < 0.0:
        raise ZeroDivisionError("division by zero")
    if exponent == -1.0:
        return 1.0 / base
    if exponent == 0.5:
        return math.sqrt(base)
    return math.pow(base, exponent)


# -- what can never work: proved cheaply, before the Jacobians ---------------------------------

#: Points at which a suspicion (a denominator or a mass matrix that vanishes) is tested before
#: anything symbolic is tried; the generator is seeded, so ``check`` is deterministic.
_PROBE_POINTS = 4
#: A suspicion is only tried symbolically on expressions this small (sympy's count_ops) ...
_PROOF_MAX_OPS = 150
#: ... a mass matrix up to this order (its determinant by Berkowitz' method) ...
_PROOF_MAX_ORDER = 4
#: ... and for at most this long (where a timer is available: the main thread).
_PROOF_SECONDS = 2.0


class _Timeout(Exception):
    pass


@contextmanager
def _time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`_Timeout` in the block after ``seconds`` (only on the main thread with no
    SIGALRM handler of anyone else's; elsewhere the size guards alone bound the work)."""
    usable = (hasattr(signal, "setitimer")
              and threading.current_thread() is threading.main_thread()
              and signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, None))
    if not usable:
        yield
        return

    def expire(*_: object) -> None:
        raise _Timeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _simplifies_to_zero(e: sp.Expr) -> bool:
    """True only when sympy proves ``e`` identically zero within the guards (binary64
    parameters made exact rationals first, so the proof is exact)."""
    if sp.count_ops(e) > _PROOF_MAX_OPS:
        return False
    exact = e.xreplace({f: sp.Rational(f) for f in e.atoms(sp.Float)})
    try:
        with _time_limit(_PROOF_SECONDS):
            return bool(sp.simplify(exact) == 0)
    except (_Timeout, RecursionError):
        return False


def _probes(symbols: Sequence[sp.Symbol]) -> list[DoubleEvaluator]:
    rng = random.Random(0)
    return [DoubleEvaluator({s: rng.uniform(-1.7, 1.9) for s in symbols})
            for _ in range(_PROBE_POINTS)]


def _vanishes(e: sp.Expr, probes: Sequence[DoubleEvaluator]) -> bool:
    """``e`` is zero to rounding at every probe point (a suspicion, not a proof)."""
    terms = e.args if e.is_Add else (e,)
    for probe in probes:
        value = probe(e)
        if value is None or not math.isfinite(value):
            return False
        scale = 0.0
        for t in terms:
            tv = probe(t)
            if tv is None or not math.isfinite(tv):
                return False
            scale += abs(tv)
        if abs(value) > 1e-9 * (1.0 + scale):
            return False
    return True


def refuse_never_finite(spec: ModelSpec, entries: Sequence[tuple[str, sp.Expr]],
                        mass: sp.ImmutableMatrix | None,
                        symbols: Sequence[sp.Symbol]) -> None:
    """Refuse what provably fails at every state: a denominator or logarithm argument that
    simplifies to zero, and a mass matrix singular everywhere (no non-zero diagonal under
    any permutation, or a determinant that simplifies to zero).

    Only suspicions (zero to rounding at every probe point) are tried symbolically, within the
    guards above, so a model that could work is never refused and the proof stays cheap."""
    probes = _probes(symbols)
    seen: set[sp.Expr] = set()
    for key, e in entries:
        for node in e.atoms(sp.Pow, sp.log):
            if isinstance(node, sp.log):
                inner, what = node.args[0], "the logarithm's argument"
            elif node.exp.is_Number and node.exp < 0:
                inner, what = node.base, "the denominator"
            else:
                continue
            if inner in seen or not inner.free_symbols:
                continue
            seen.add(inner)
            if _vanishes(inner, probes) and _simplifies_to_zero(inner):
                raise ModelFileError(spec.file, key, f"{what} {_quote(inner)} simplifies to 0: "
                                     "the expression is not finite at any state")
    if mass is not None:
        _refuse_singular_mass(spec, mass, probes)


def _refuse_singular_mass(spec: ModelSpec, mass: sp.ImmutableMatrix,
                          probes: Sequence[DoubleEvaluator]) -> None:
    n = mass.rows
    nonzero = [[j for j in range(n) if mass[i, j] != 0] for i in range(n)]
    if _matching(nonzero, n) < n:
        raise ModelFileError(spec.file, "mass_matrix.matrix", "the mass matrix is singular at "
                             "every state: its non-zero entries cover no diagonal of any row "
                             "permutation (its determinant is 0)")
    if n > _PROOF_MAX_ORDER:
        return
    for probe in probes:
        values = [probe(mass[i, j]) for i in range(n) for j in range(n)]
        if any(v is None or not math.isfinite(v) for v in values):
            return
        sv = np.linalg.svd(np.array(values, dtype=float).reshape(n, n), compute_uv=False)
        if sv[-1] > 1e-12 * sv[0]:
            return
    if _simplifies_to_zero(mass.det(method="berkowitz")):
        raise ModelFileError(spec.file, "mass_matrix.matrix", "the mass matrix is singular at "
                             "every state: its determinant simplifies to 0")


def _matching(rows: list[list[int]], n: int) -> int:
    """Size of a maximum matching of rows to columns (augmenting paths; n is at most 200)."""
    owner = [-1] * n

    def augment(i: int, visited: list[bool]) -> bool:
        for j in rows[i]:
            if not visited[j]:
                visited[j] = True
                if owner[j] < 0 or augment(owner[j], visited):
                    owner[j] = i
                    return True
        return False

    return sum(augment(i, [False] * n) for i in range(n))


def initial_state_warnings(model: SymbolicModel, x0: Iterable[float],
                           u0: Iterable[float]) -> tuple[str, ...]:
    """``FILE: KEY: reason`` for each model quantity that is not finite, and a mass matrix that
    is singular, at the simulation's initial state and input: the C step linearizes there, so
    its first step (and every step from there) returns an error."""
    spec = model.spec
    env = {**dict(zip(model.x, map(float, x0))), **dict(zip(model.u, map(float, u0)))}
    ev = DoubleEvaluator(env)
    where = "at the simulation's initial state"
    out: list[str] = []

    def finite(e: sp.Expr, probe: DoubleEvaluator = ev) -> bool:
        value = probe(e)
        return value is None or math.isfinite(value)

    def rows(key: str, values: sp.ImmutableMatrix, jx: sp.ImmutableMatrix,
             ju: sp.ImmutableMatrix, i: int) -> None:
        if not finite(values[i]):
            out.append(f"{spec.file}: {key}: not finite {where} ({ev(values[i])!r}): the "
                       "C step returns an error there")
        elif not all(finite(e) for e in (*jx.row(i), *ju.row(i))):
            out.append(f"{spec.file}: {key}: its derivatives are not finite {where}: the C "
                       "step returns an error there")

    for i, s in enumerate(spec.states):
        rows(f"dynamics.{s}", model.f, model.f_x, model.f_u, i)
    for i, name in enumerate(spec.output_names):
        rows(f"outputs.{name}", model.y, model.y_x, model.y_u, i)
    for i, c in enumerate(spec.constraints):
        rows(f"constraints.{c.name}", model.g, model.g_x, model.g_u, i)
    if model.mass is not None:
        n = model.mass.rows
        values = [ev(model.mass[i, j]) for i in range(n) for j in range(n)]
        if not all(v is None or math.isfinite(v) for v in values):
            out.append(f"{spec.file}: mass_matrix.matrix: not finite {where}: the C step "
                       "returns an error there")
        elif all(v is not None for v in values):
            m = np.array(values, dtype=float).reshape(n, n)
            if np.linalg.cond(m) >= 1.0 / np.finfo(float).eps:
                out.append(f"{spec.file}: mass_matrix.matrix: singular {where} (condition "
                           f"number {np.linalg.cond(m):.3g}): the C step returns an error "
                           "or a meaningless input there")
    return tuple(out)
