"""The expression parser's trees on valid input, and ``load_spec`` on small valid files."""

from __future__ import annotations

from pathlib import Path

import pytest
import sympy as sp

from slmpcgen.errors import ModelFileError
from slmpcgen.model import expr as ex
from slmpcgen.model.expr import BinOp, Call, Name, Neg, Num, parse
from slmpcgen.model.spec import Bound, Constraint, SimulationSettings, SolverSettings, load_spec
from slmpcgen.model.symbolic import build_symbolic

a, b, c, x, y = Name("a"), Name("b"), Name("c"), Name("x"), Name("y")


# -- numbers ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "value"), [
    ("0", 0), ("3", 3), ("2.5", 2.5), ("1e-3", 1e-3), ("1E3", 1000.0), (".5", 0.5),
    ("1_000", 1000), (str(2**53), 2**53), ("  7  ", 7),
])
def test_number_literals(text: str, value: float) -> None:
    tree = parse(text)
    assert tree == Num(value)
    assert isinstance(tree, Num)
    assert type(tree.value) is type(value)  # integers stay exact integers


@pytest.mark.parametrize("value", [0, 42, -3, 0.25, -1.5e-9, 1e300])
def test_yaml_numbers_are_numbers(value: float) -> None:
    tree = parse(value)
    assert tree == Num(value)
    assert isinstance(tree, Num) and type(tree.value) is type(value)


def test_float_literal_is_float() -> None:
    tree = parse("2.0")
    assert isinstance(tree, Num) and isinstance(tree.value, float)


# -- unary operators --------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "tree"), [
    ("-x", Neg(x)),
    ("-2", Neg(Num(2))),
    ("--x", Neg(Neg(x))),
    ("+x", x),
    ("-+x", Neg(x)),
    ("-(x + y)", Neg(BinOp("+", x, y))),
    ("a*-b", BinOp("*", a, Neg(b))),
    ("a - -b", BinOp("-", a, Neg(b))),
])
def test_unary(text: str, tree: ex.Expr) -> None:
    assert parse(text) == tree


# -- binary operators and precedence ----------------------------------------------------------

@pytest.mark.parametrize(("text", "tree"), [
    ("a + b", BinOp("+", a, b)),
    ("a - b", BinOp("-", a, b)),
    ("a * b", BinOp("*", a, b)),
    ("a / b", BinOp("/", a, b)),
    ("a ** b", BinOp("**", a, b)),
    ("a + b*c", BinOp("+", a, BinOp("*", b, c))),
    ("a*b + c", BinOp("+", BinOp("*", a, b), c)),
    ("(a + b)*c", BinOp("*", BinOp("+", a, b), c)),
    ("a - b - c", BinOp("-", BinOp("-", a, b), c)),  # left associative
    ("a/b/c", BinOp("/", BinOp("/", a, b), c)),
    ("a - (b - c)", BinOp("-", a, BinOp("-", b, c))),
    ("a**b**c", BinOp("**", a, BinOp("**", b, c))),  # right associative
    ("-a**2", Neg(BinOp("**", a, Num(2)))),  # ** binds tighter than unary minus
    ("(-a)**2", BinOp("**", Neg(a), Num(2))),
    ("a**-2", BinOp("**", a, Neg(Num(2)))),
    ("a*b**2", BinOp("*", a, BinOp("**", b, Num(2)))),
    ("a/b*c", BinOp("*", BinOp("/", a, b), c)),
    ("((a))", a),
    ("2*pi", BinOp("*", Num(2), Name("pi"))),
])
def test_binary_and_precedence(text: str, tree: ex.Expr) -> None:
    assert parse(text) == tree


@pytest.mark.parametrize("exponent", [64, -64, 0.5, -3])
def test_exponent_at_or_below_the_limit(exponent: float) -> None:
    tree = parse(f"x**{exponent}")
    assert isinstance(tree, BinOp) and tree.op == "**" and tree.left == x


# -- functions and constants ------------------------------------------------------------------

@pytest.mark.parametrize("func", sorted(ex.FUNCTIONS))
def test_every_listed_function_with_its_arity(func: str) -> None:
    arity = ex.FUNCTIONS[func]
    args = [Name(f"a{i}") for i in range(arity)]
    tree = parse(f"{func}({', '.join(arg.id for arg in args)})")
    assert tree == Call(func, tuple(args))


def test_the_function_list() -> None:
    assert ex.FUNCTIONS == {
        "sin": 1, "cos": 1, "tan": 1, "asin": 1, "acos": 1, "atan": 1, "atan2": 2,
        "sinh": 1, "cosh": 1, "tanh": 1, "exp": 1, "log": 1, "sqrt": 1}


def test_nested_calls_and_arguments() -> None:
    assert parse("atan2(sin(x), 1 + cos(y))") == Call("atan2", (
        Call("sin", (x,)), BinOp("+", Num(1), Call("cos", (y,)))))


def test_pi() -> None:
    assert parse("pi") == Name("pi")
    assert parse("pi/2") == BinOp("/", Name("pi"), Num(2))
    assert "pi" in ex.CONSTANTS


def test_names() -> None:
    assert ex.names(parse("a*sin(b) + pi - c**2/3")) == {"a", "b", "c", "pi"}
    assert ex.names(parse("1 + 2")) == frozenset()


def test_trees_are_immutable_and_hashable() -> None:
    tree = parse("a + sin(b)")
    assert hash(tree) == hash(parse("a + sin(b)"))
    with pytest.raises(AttributeError):
        tree.op = "-"  # type: ignore[misc, union-attr]


def test_expanded_size_counts_definitions_as_their_trees() -> None:
    tree = parse("d*cos(d) + 1")  # BinOp(+, BinOp(*, d, Call(cos, d)), 1): 6 nodes
    assert ex.expanded_size(tree, {}) == 6
    assert ex.expanded_size(tree, {"d": 10}) == 4 + 2 * 10


# -- load_spec on valid files -----------------------------------------------------------------

BASE = """\
name: cart
parameters:
  m: 2.0
states: [x, v]
inputs: [f]
dynamics:
  x: v
  v: f/m
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "model.yaml"
    path.write_text(text)
    return path


def test_constraint_on_an_output(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + """\
outputs:
  tip: x + 0.5*v
constraints:
  tip: [-1, 1]
  v: [null, 2]
mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], input_rate_weights: [0.1]}
""")
    spec = load_spec(path)
    assert spec.constraints == (Constraint("tip", "output", Bound(-1.0, 1.0)),
                                Constraint("v", "state", Bound(None, 2.0)))
    assert spec.outputs == (("tip", BinOp("+", x, BinOp("*", Num(0.5), Name("v")))),)
    model = build_symbolic(spec)
    assert model.g_x.tolist() == [[1, sp.Float(0.5)], [0, 1]]


def test_constraint_on_a_definition(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("dynamics:", "definitions:\n  e: x - 1\ndynamics:") + """\
outputs:
  x: x
constraints:
  e: [-0.5, 0.5]
mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], input_rate_weights: [0.1]}
""")
    spec = load_spec(path)
    assert spec.definitions == (("e", BinOp("-", x, Num(1))),)
    assert spec.constraints == (Constraint("e", "definition", Bound(-0.5, 0.5)),)


def test_output_depending_on_an_input(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + """\
outputs:
  x: x
  acc: f/m
mpc: {sample_time: 0.1, horizon: 5, output_weights: [1, 0.5], input_rate_weights: [0.1]}
""")
    spec = load_spec(path)
    assert spec.output_names == ("x", "acc")
    assert spec.outputs[1] == ("acc", BinOp("/", Name("f"), Name("m")))
    model = build_symbolic(spec)
    assert model.y_u.tolist() == [[0], [sp.Float(0.5)]]


def test_model_without_constraints_or_input_bounds(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + """\
outputs:
  x: x
mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], input_rate_weights: [0.1]}
""")
    spec = load_spec(path)
    assert spec.constraints == ()
    assert spec.input_bounds == (Bound(None, None),)
    assert spec.bounded_inputs == ()
    assert spec.mass_matrix is None
    assert spec.solver == SolverSettings()
    assert spec.simulation == SimulationSettings((Num(0), Num(0)), (Num(0),))
    assert spec.description == ""


def test_yaml_12_floats_are_numbers(tmp_path: Path) -> None:
    path = write(tmp_path, """\
name: cart
parameters:
  m: 1e-3
  k: 2E+2
  d: -5e-1
  h: .5
states: [x, v]
inputs: [f]
dynamics:
  x: v
  v: (f - k*x - d*v)/m + 1e-3
outputs:
  x: x
mpc:
  sample_time: 1e-3
  horizon: 5
  output_weights: [1e2]
  input_rate_weights: [1e-2]
solver:
  eps_abs: 1e-6
""")
    spec = load_spec(path)
    assert spec.parameters == (("m", 1e-3), ("k", 200.0), ("d", -0.5), ("h", 0.5))
    assert all(isinstance(v, float) for _, v in spec.parameters)
    assert spec.mpc.sample_time == 1e-3
    assert spec.mpc.output_weights == (100.0,)
    assert spec.mpc.input_rate_weights == (1e-2,)
    assert spec.solver.eps_abs == 1e-6
    v_dynamics = spec.dynamics[1]
    assert isinstance(v_dynamics, BinOp) and v_dynamics.right == Num(1e-3)


def test_dynamics_follow_the_order_of_states(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("  x: v\n  v: f/m\n", "  v: f/m\n  x: v\n") + """\
outputs:
  x: x
mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], input_rate_weights: [0.1]}
""")
    spec = load_spec(path)
    assert spec.states == ("x", "v")
    assert spec.dynamics == (Name("v"), BinOp("/", Name("f"), Name("m")))


def test_example_model_loads() -> None:
    spec = load_spec(Path(__file__).resolve().parent.parent / "examples"
                     / "vsa_reaction_wheel.yaml")
    assert spec.name == "vsa_reaction_wheel"
    assert (spec.nx, spec.nu, spec.ny) == (7, 3, 2)
    assert spec.mass_matrix is not None and spec.mass_matrix.states == ("dpsi", "dzeta")


def test_a_long_flat_sum_is_one_level_and_builds(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """An expanded inertia term is a long flat sum, not deep nesting: 400 terms parse into a
    balanced tree and the symbolic stage builds it."""
    from slmpcgen.model.symbolic import build_symbolic

    terms = " - ".join(f"{i + 1}*x*f" for i in range(400))
    path = tmp_path / "flat.yaml"
    path.write_text("name: flat\nstates: [x]\ninputs: [f]\n"
                    f"dynamics:\n  x: {terms}\noutputs: {{x: x}}\n"
                    "mpc: {sample_time: 0.1, horizon: 5, output_weights: [1], "
                    "input_rate_weights: [1]}\n")
    model = build_symbolic(load_spec(path))
    expected = (1 - sum(range(2, 401))) * model.x[0] * model.u[0]
    assert sp.simplify(model.f[0] - expected) == 0


def test_yaml_11_and_12_differences_are_refused_not_guessed(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """010 (8 in YAML 1.1, 10 in 1.2) and an unquoted 'no' (False in 1.1, text in 1.2) are
    refused naming the key, since a file written for either reader would silently mean
    something else in the other; quoted or written unambiguously they are read as 1.2 reads
    them (docs/model-file.md, "The YAML itself")."""
    body = ("name: m\nparameters: {{k: {k}}}\nstates: [{s}]\ninputs: [f]\n"
            "dynamics: {{{s}: k*f}}\noutputs: {{{s}: {s}}}\n"
            "mpc: {{sample_time: 0.1, horizon: 5, output_weights: [1], "
            "input_rate_weights: [1]}}\n")
    path = tmp_path / "m.yaml"
    path.write_text(body.format(k="010", s="x"))
    with pytest.raises(ModelFileError, match=r"parameters\.k: line 2: '010' is 8 in YAML 1\.1 "
                       r"but 10 in YAML 1\.2"):
        load_spec(path)
    path.write_text(body.format(k="10", s="no"))
    with pytest.raises(ModelFileError, match=r"states\[0\]: line 3: 'no' is a boolean in YAML "
                       r"1\.1 but text in YAML 1\.2: quote it"):
        load_spec(path)
    path.write_text(body.format(k="10", s="'no'"))
    spec = load_spec(path)
    assert spec.parameters == (("k", 10.0),)
    assert spec.states == ("no",)
