"""A restricted expression language for model files, parsed without ever evaluating anything.

``sympy.sympify`` and ``parse_expr`` call ``eval`` on their input; a model file is data, so we
parse with :func:`ast.parse` (which only builds a syntax tree) and accept a whitelist of node
types, then build our own small immutable tree. The symbolic stage turns that tree into sympy.

Grammar: numbers, declared names, ``+ - * / **``, unary ``+``/``-``, parentheses, ``pi`` and the
functions in :data:`FUNCTIONS`. Everything else (attributes, subscripts, strings, lambdas,
comparisons, keyword arguments, other calls, ...) is rejected with a message saying what was seen.
"""

from __future__ import annotations

import ast
import math
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal, TypeVar

from slmpcgen.errors import ExpressionError
from slmpcgen.limits import LIMITS

#: Accepted functions and their number of arguments.
FUNCTIONS: dict[str, int] = {
    "sin": 1, "cos": 1, "tan": 1, "asin": 1, "acos": 1, "atan": 1, "atan2": 2,
    "sinh": 1, "cosh": 1, "tanh": 1, "exp": 1, "log": 1, "sqrt": 1,
}
#: Names with a fixed meaning inside expressions.
CONSTANTS: frozenset[str] = frozenset({"pi"})

#: Bounds that keep parsing and the symbolic stage fast whatever the input (all of them live
#: in slmpcgen/limits.py).
MAX_EXPRESSION_CHARS = LIMITS.expression_chars
MAX_NODES = LIMITS.expression_nodes
MAX_DEPTH = LIMITS.expression_depth
#: Flat chains of + - (or * /) at least this long are stored as balanced trees.
REBALANCE_CHAIN = 16
#: Terms of an expression once the definitions it uses are substituted (sympy works on the
#: substituted tree: ``d1: d0*cos(d0)``, ``d2: d1*cos(d1)``, ... doubles it at each step).
MAX_EXPANDED_NODES = LIMITS.expanded_nodes
#: How much of an expression an error message quotes.
MAX_QUOTED_CHARS = 60
#: An integer power larger than this is almost surely a typo and makes sympy expand huge terms.
MAX_INTEGER_EXPONENT = LIMITS.literal_exponent
#: Integer literals must be exactly representable as doubles.
MAX_INTEGER_LITERAL = 2**53

BinaryOp = Literal["+", "-", "*", "/", "**"]
T = TypeVar("T")


@dataclass(frozen=True)
class Num:
    """A finite numeric literal; ``exact`` integers stay integers for exact printing."""

    value: float | int


@dataclass(frozen=True)
class Name:
    """A reference to a declared name or ``pi``."""

    id: str


@dataclass(frozen=True)
class Neg:
    """Unary minus."""

    operand: Expr


@dataclass(frozen=True)
class BinOp:
    """A binary arithmetic operation."""

    op: BinaryOp
    left: Expr
    right: Expr


@dataclass(frozen=True)
class Call:
    """A call of one of :data:`FUNCTIONS`."""

    func: str
    args: tuple[Expr, ...]


Expr = Num | Name | Neg | BinOp | Call

_BINOPS: dict[type, BinaryOp] = {
    ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**",
}
_DESCRIBE: dict[type, str] = {
    ast.Attribute: "attribute access", ast.Subscript: "subscript", ast.Lambda: "lambda",
    ast.Compare: "comparison", ast.BoolOp: "boolean operator", ast.IfExp: "conditional",
    ast.List: "list", ast.Tuple: "tuple", ast.Dict: "dict", ast.Set: "set",
    ast.ListComp: "comprehension", ast.SetComp: "comprehension", ast.DictComp: "comprehension",
    ast.GeneratorExp: "comprehension", ast.Starred: "starred argument",
    ast.JoinedStr: "string literal", ast.NamedExpr: "assignment expression",
    ast.Await: "await", ast.Yield: "yield", ast.YieldFrom: "yield", ast.Slice: "slice",
}


def parse(text: object) -> Expr:
    """Parse one expression of the model language.

    Parameters
    ----------
    text
        The expression as read from YAML: a string, or an int/float (a bare number).

    Raises
    ------
    ExpressionError
        If the text is not an expression of the accepted grammar.
    """
    if isinstance(text, bool) or text is None:
        raise ExpressionError(f"expected an expression, got {_yaml_kind(text)}")
    if isinstance(text, (int, float)):
        return _number(text)
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression, got {_yaml_kind(text)}")
    if len(text) > MAX_EXPRESSION_CHARS:
        raise ExpressionError(f"expression is longer than {MAX_EXPRESSION_CHARS} characters")
    if not text.isascii():
        bad = next(c for c in text if not c.isascii())
        raise ExpressionError(f"non-ASCII character {bad!r} (U+{ord(bad):04X}) in expression")
    if not text.strip():
        raise ExpressionError("empty expression")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"syntax error in expression {_excerpt(text)}: {exc.msg}") \
            from None
    except (RecursionError, MemoryError, ValueError):
        raise ExpressionError("expression is too long or nested too deeply for the parser") \
            from None
    count = sum(1 for n in ast.walk(tree) if isinstance(n, ast.expr))
    if count > MAX_NODES:
        raise ExpressionError(f"expression has more than {MAX_NODES} terms")
    return _convert(tree.body, 0)


def _excerpt(text: str) -> str:
    if len(text) <= MAX_QUOTED_CHARS:
        return repr(text)
    return f"{text[:MAX_QUOTED_CHARS]!r}... ({len(text)} characters)"


def _yaml_kind(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _number(value: int | float) -> Num:
    if isinstance(value, int):
        if abs(value) > MAX_INTEGER_LITERAL:
            raise ExpressionError(f"integer literal {value} is not exactly representable")
        return Num(value)
    if not math.isfinite(value):
        raise ExpressionError(f"non-finite number {value!r}")
    return Num(float(value))


#: How the operators an expression may not use are written, for the message.
_OPERATOR_SIGNS: dict[type[ast.operator], str] = {
    ast.Mod: "'%'", ast.FloorDiv: "'//'", ast.MatMult: "'@'", ast.BitAnd: "'&'",
    ast.BitOr: "'|'", ast.LShift: "'<<'", ast.RShift: "'>>'"}


def _convert(node: ast.AST, depth: int) -> Expr:
    if depth > MAX_DEPTH:
        raise ExpressionError(f"expression is nested more than {MAX_DEPTH} levels deep")
    if isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            kind = "string literal" if isinstance(value, (str, bytes)) else repr(value)
            raise ExpressionError(f"{kind} is not allowed in an expression")
        return _number(value)
    if isinstance(node, ast.Name):
        return Name(node.id)
    if isinstance(node, ast.UnaryOp):
        operand = _convert(node.operand, depth + 1)
        if isinstance(node.op, ast.USub):
            return Neg(operand)
        if isinstance(node.op, ast.UAdd):
            return operand
        raise ExpressionError(f"operator {type(node.op).__name__} is not allowed")
    if isinstance(node, ast.BinOp):
        op = _BINOPS.get(type(node.op))
        if isinstance(node.op, ast.BitXor):  # the power of other languages, XOR in Python's
            raise ExpressionError("'^' is not a power here: write x**2 for x squared "
                                  "(operators: + - * / **)")
        if op is None:
            raise ExpressionError(
                f"operator {_OPERATOR_SIGNS.get(type(node.op), type(node.op).__name__)} is not "
                "allowed (use + - * / **)")
        if op != "**":
            return _chain(node, depth)
        left = _convert(node.left, depth + 1)
        right = _convert(node.right, depth + 1)
        _check_exponent(right)
        return BinOp(op, left, right)
    if isinstance(node, ast.Call):
        return _call(node, depth)
    kind = _DESCRIBE.get(type(node), type(node).__name__)
    raise ExpressionError(f"{kind} is not allowed in an expression")


def _chain(node: ast.BinOp, depth: int) -> Expr:
    """A left-associative chain ``a + b - c + ...`` (or of ``*`` and ``/``) as one level.

    Python parses it as a left spine as deep as the chain is long; a long flat sum (an expanded
    inertia term) is not deep nesting, so its operands count one level deeper than the chain, and
    a chain longer than :data:`REBALANCE_CHAIN` is rebuilt as a balanced tree (``a - b`` as
    ``a + (-b)``, ``a / b`` as ``a * (1 / b)``) so that no later stage recurses along it.
    """
    family = ("+", "-") if _BINOPS[type(node.op)] in ("+", "-") else ("*", "/")
    spine: list[tuple[BinaryOp, ast.AST]] = []
    current: ast.AST = node
    while isinstance(current, ast.BinOp) and _BINOPS.get(type(current.op)) in family:
        spine.append((_BINOPS[type(current.op)], current.right))
        current = current.left
    result = _convert(current, depth + 1)
    operands = [(op, _convert(right, depth + 1)) for op, right in reversed(spine)]
    if len(operands) < REBALANCE_CHAIN:
        for op, right in operands:
            result = BinOp(op, result, right)
        return result
    terms = [result] + [
        right if op in ("+", "*") else Neg(right) if op == "-" else BinOp("/", Num(1), right)
        for op, right in operands]
    joiner: BinaryOp = "+" if family[0] == "+" else "*"
    while len(terms) > 1:
        paired = [BinOp(joiner, terms[i], terms[i + 1]) for i in range(0, len(terms) - 1, 2)]
        terms = paired + ([terms[-1]] if len(terms) % 2 else [])
    return terms[0]


def _call(node: ast.Call, depth: int) -> Call:
    if not isinstance(node.func, ast.Name):
        raise ExpressionError("only calls of the listed functions by name are allowed")
    func = node.func.id
    if func not in FUNCTIONS:
        allowed = ", ".join(sorted(FUNCTIONS))
        raise ExpressionError(f"unknown function {func!r} (allowed: {allowed})")
    if node.keywords:
        raise ExpressionError(f"keyword arguments are not allowed in a call of {func}")
    if len(node.args) != FUNCTIONS[func]:
        raise ExpressionError(
            f"{func} takes {FUNCTIONS[func]} argument(s), got {len(node.args)}")
    return Call(func, tuple(_convert(a, depth + 1) for a in node.args))


def _check_exponent(exponent: Expr) -> None:
    value: float | int | None = None
    if isinstance(exponent, Num):
        value = exponent.value
    elif isinstance(exponent, Neg) and isinstance(exponent.operand, Num):
        value = -exponent.operand.value
    if value is not None and abs(value) > MAX_INTEGER_EXPONENT:
        raise ExpressionError(
            f"exponent {value} is larger than {MAX_INTEGER_EXPONENT} in magnitude")


def fold(tree: Expr, leaf: Callable[[Num | Name], T], neg: Callable[[T], T],
         binop: Callable[[BinaryOp, T, T], T], call: Callable[[str, list[T]], T]) -> T:
    """Evaluate ``tree`` bottom-up with one function per node kind (the one tree walker that
    names, sizes, float evaluation and the sympy conversion share)."""
    if isinstance(tree, (Num, Name)):
        return leaf(tree)
    if isinstance(tree, Neg):
        return neg(fold(tree.operand, leaf, neg, binop, call))
    if isinstance(tree, BinOp):
        return binop(tree.op, fold(tree.left, leaf, neg, binop, call),
                     fold(tree.right, leaf, neg, binop, call))
    return call(tree.func, [fold(a, leaf, neg, binop, call) for a in tree.args])


def names(expr: Expr) -> frozenset[str]:
    """Every name an expression refers to (``pi`` included)."""
    return fold(expr, lambda e: frozenset({e.id}) if isinstance(e, Name) else frozenset(),
                lambda a: a, lambda _, a, b: a | b, lambda _, args: frozenset().union(*args))


def expanded_size(expr: Expr, sizes: Mapping[str, int]) -> int:
    """Number of nodes of ``expr`` with each name in ``sizes`` counted as that many nodes.

    With ``sizes`` the expanded sizes of the definitions, this is the size of the tree the
    symbolic stage builds, computed without building it.
    """
    return fold(expr, lambda e: sizes.get(e.id, 1) if isinstance(e, Name) else 1,
                lambda a: 1 + a, lambda _, a, b: 1 + a + b, lambda _, args: 1 + sum(args))


_MATH: dict[str, Callable[..., float]] = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "asin": math.asin, "acos": math.acos,
    "atan": math.atan, "atan2": math.atan2, "sinh": math.sinh, "cosh": math.cosh,
    "tanh": math.tanh, "exp": math.exp, "log": math.log, "sqrt": math.sqrt,
}


_FLOAT_OPS: dict[str, Callable[[float, float], float]] = {
    "+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv,
    "**": math.pow,
}


def evaluate(tree: Expr, scope: Mapping[str, float]) -> float:
    """Evaluate a constant expression tree in binary64 (our tree, never Python ``eval``).

    Raises ``ValueError``, ``ZeroDivisionError`` or ``OverflowError`` where ``math`` does.
    """

    def leaf(e: Num | Name) -> float:
        if isinstance(e, Num):
            return float(e.value)
        return math.pi if e.id == "pi" else scope[e.id]

    def neg(a: float) -> float:
        return -a

    return fold(tree, leaf, neg, lambda op, a, b: _FLOAT_OPS[op](a, b),
                lambda func, args: _MATH[func](*args))
