"""Hypothesis strategies that write random, well-posed model files.

:func:`random_models` draws a small plant (1-6 states, 1-3 inputs) and its MPC problem as the
plain data of a model file (``docs/model-file.md``) and its YAML text, valid by construction:
every drawn file must pass ``slmpcgen check`` (a rejection is a bug of this module or of the
validator, and the property tests fail on it).

What is drawn, and why it stays well-posed:

* names from :data:`NAME_POOL`: ordinary ones and names that look dangerous to a code generator
  without being refused (C's ``x``, ``u``, ``ws``, CSE's ``x0``, sympy's ``E``, ``I``, ``S``, ``N``,
  YAML 1.1's ``on``, the generated code's ``A_c``, ``du``, ``xdot``), and the model name (the C
  prefix) from :data:`MODEL_NAMES`, among them prefixes next to C library macros (``m``, ``fp``,
  ``flt``) and to OSQP's identifiers (``c``,
  drawn with the ``active_set`` backend only: ``osqp`` refuses it with its own error);
* dynamics: every state gets a damping term ``-d x_i`` (``0.2 <= d <= 3``) or is the integral of
  another state (a free integrator: singular ``A_c``), plus up to three terms from
  :data:`TERM_KINDS` (low-degree monomials, ``sin``/``cos`` of affine arguments, products of
  ``sin`` and a variable, ``tanh``, ``atan`` and a ratio over ``2 + cos``) in states, inputs,
  parameters and definitions, each coefficient at most 2 in magnitude (cubes at most 0.5).
  Variables stay in ``[-2, 2]`` at validate's points (states in their bounds or 0.6 around the
  initial state, inputs in bounds of magnitude at most 3), so ``||A_c||`` stays below about 50
  and ``||A_c|| T_s`` below about 5: moderate exponentials, no stiffness;
* an optional mass matrix on 1-3 states: diagonally dominant (diagonal ``1..3`` plus a
  ``0.2 cos`` of a state, off-diagonal entries at most ``0.25``, symmetric) or dominant along a
  permutation (constant, so that its LU must pivot); either is non-singular everywhere;
* 0-2 definitions, 1-3 outputs (a state, a definition or an expression, possibly with input
  feed-through), 0-3 constraints on states, definitions or outputs (two-sided, one-sided with
  ``null``, rarely an equality; a quarter of the others soft, linear 10-1000 and quadratic
  0.1-10), bounds on some inputs (some one-sided);
* ``mpc``: ``sample_time`` 0.005-0.1, ``horizon`` 2-8, output weights in ``{0, 0.1, 1, 10, 100}``,
  input-rate weights in ``{1e-3, 1e-2, 0.1, 1}``;
* an optional ``solver`` section (``backend`` ``active_set`` or ``osqp``, sometimes ``max_iter``
  as low as 3 so that the solvers stop early, sometimes ``eps_abs``/``eps_rel``) and an optional
  ``simulation`` section (initial state and input inside the bounds, one entry may be a
  parameter expression).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml
from hypothesis import strategies as st

#: Names for parameters, states, inputs, definitions and outputs (all valid; see the module
#: docstring for why these).
NAME_POOL: tuple[str, ...] = (
    "q", "dq", "theta", "dtheta", "p", "v", "w", "z", "alpha", "beta", "gamma", "zeta",
    "Fz", "tau", "x", "u", "y", "r", "t", "n", "i", "ws", "x0", "x1", "u0", "xdot", "A_c", "du",
    "status", "E", "I", "S", "N", "Q", "O", "Lambda", "lu", "tmp", "on", "No", "nan", "oo",
)
#: Model names (C prefixes).
#: (``math`` and the other header names are refused by the spec: the generated ``math.h``
#: would shadow the C library's; a known-invalid kind of test_properties checks that.)
MODEL_NAMES: tuple[str, ...] = ("plant", "m", "c", "fp", "flt", "qp", "rnd", "ws")
TERM_KINDS: tuple[str, ...] = ("linear", "product", "square", "cube", "sin", "cos", "sinprod",
                               "tanh", "atan", "ratio")
BACKENDS: tuple[str, ...] = ("active_set", "osqp", "ipm")
#: Model names the backend refuses with its own error (OSQP's functions ``c_*``).
OSQP_CLASHES: dict[str, tuple[str, ...]] = {"active_set": (), "osqp": ("c",), "ipm": ()}


@dataclass(frozen=True)
class RandomModel:
    """One drawn model file: its data, its YAML text, the backend it selects and labels of the
    features it exercises (for ``hypothesis.event`` statistics)."""

    data: dict[str, Any]
    text: str
    backend: str
    features: tuple[str, ...]


class _Dumper(yaml.SafeDumper):  # type: ignore[misc]
    """PyYAML's safe dumper without anchors and aliases (model files refuse them), mappings in
    block style and lists of scalars in flow style (``[a, b]``), as the examples are written."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flat = all(not isinstance(item, (list, dict)) for item in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flat)


_Dumper.add_representer(list, _represent_list)


def model_text(data: dict[str, Any]) -> str:
    """The YAML text of a model file's data, keys in the order given."""
    return str(yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False,
                         width=100))


def _number(draw: st.DrawFn, low: int, high: int, scale: float = 10.0,
            nonzero: bool = True) -> float:
    """A short decimal ``k / scale`` with ``low <= k <= high`` (readable in the file)."""
    k = draw(st.sampled_from([v for v in range(low, high + 1) if v != 0 or not nonzero]))
    return k / scale


def _coefficient(draw: st.DrawFn, parameters: list[str], limit: int = 20) -> str:
    """A coefficient of magnitude at most ``limit / 10``, or a parameter (values in 0.1-2)."""
    if parameters and draw(st.integers(0, 4)) == 0:
        return draw(st.sampled_from(parameters))
    return repr(_number(draw, -limit, limit))


def _term(draw: st.DrawFn, variables: list[str], parameters: list[str]) -> tuple[str, str]:
    """One term of an expression in ``variables``: ``(kind, text)``."""
    kind = draw(st.sampled_from(TERM_KINDS))
    a, b = draw(st.sampled_from(variables)), draw(st.sampled_from(variables))
    cube = kind == "cube"  # a cube's coefficient is at most 0.5: never a parameter (up to 2)
    c = _coefficient(draw, [] if cube else parameters, limit=5 if cube else 20)
    phase = _number(draw, -10, 10, nonzero=False)
    text = {
        "linear": f"{c}*{a}",
        "product": f"{c}*{a}*{b}",
        "square": f"{c}*{a}**2",
        "cube": f"{c}*{a}**3",
        "sin": f"{c}*sin({_number(draw, -15, 15)!r}*{a} + {phase!r})",
        "cos": f"{c}*cos({a})",
        "sinprod": f"{c}*sin({a})*{b}",
        "tanh": f"{c}*tanh({a})",
        "atan": f"{c}*atan({a}*{b})",
        "ratio": f"{c}*{a}/(2 + cos({b}))",
    }[kind]
    return kind, text


def _sum(draw: st.DrawFn, variables: list[str], parameters: list[str], low: int, high: int,
         kinds: list[str]) -> str:
    terms = []
    for _ in range(draw(st.integers(low, high))):
        kind, text = _term(draw, variables, parameters)
        kinds.append(kind)
        terms.append(text)
    return " + ".join(terms)


def _bound(draw: st.DrawFn, magnitude: int, features: list[str],
           equality: bool = True) -> list[float | None]:
    """``[lo, hi]`` around 0 (``lo <= -0.3``, ``hi >= 0.3``), a side sometimes null, rarely an
    equality at 0."""
    kind = draw(st.sampled_from(("two", "two", "two", "lower", "upper", *(("equal",)
                                                                          if equality else ()))))
    lo = -_number(draw, 3, magnitude)
    hi = _number(draw, 3, magnitude)
    features.append(f"bound:{kind}")
    if kind == "lower":
        return [lo, None]
    if kind == "upper":
        return [None, hi]
    if kind == "equal":
        return [0.0, 0.0]
    return [lo, hi]


def _constraint(draw: st.DrawFn, features: list[str],
                equality: bool) -> list[float | None] | dict[str, Any]:
    """A constraint's bounds (:func:`_bound`); one in four of those that are not an equality
    soft, with an exact penalty (``quadratic > 0``: every backend takes it)."""
    bound = _bound(draw, 20, features, equality=equality)
    if bound[0] == bound[1] or draw(st.integers(0, 3)) != 0:
        return bound
    features.append("constraint:soft")
    return {"bounds": bound, "soft": {"linear": draw(st.sampled_from((10.0, 100.0, 1000.0))),
                                      "quadratic": draw(st.sampled_from((0.1, 1.0, 10.0)))}}


@st.composite
def random_models(draw: st.DrawFn) -> RandomModel:
    """A valid, well-posed random model file (see the module docstring)."""
    features: list[str] = []
    backend = draw(st.sampled_from(BACKENDS))
    # OSQP's sources define c_strcpy &c.: `build --backend osqp` refuses the prefix c (cleanly)
    model = draw(st.sampled_from([n for n in MODEL_NAMES if n not in OSQP_CLASHES[backend]]))
    pool = [n for n in NAME_POOL if not n.lower().startswith(model + "_")]
    nx, nu = draw(st.integers(1, 6)), draw(st.integers(1, 3))
    n_par, n_def = draw(st.integers(0, 2)), draw(st.integers(0, 2))
    names = draw(st.permutations(pool))[: nx + nu + n_par + n_def + 3]
    states, inputs = list(names[:nx]), list(names[nx:nx + nu])
    params = list(names[nx + nu:nx + nu + n_par])
    defs = list(names[nx + nu + n_par:nx + nu + n_par + n_def])
    spare = list(names[nx + nu + n_par + n_def:])  # output names that are declared nowhere
    features += [f"nx={nx}", f"nu={nu}"]
    kinds: list[str] = []

    data: dict[str, Any] = {"name": model, "description": "A random model of slmpcgen's "
                            "property tests."}
    if params:
        data["parameters"] = {p: _number(draw, 1, 20) for p in params}
    data["states"], data["inputs"] = states, inputs

    definitions: dict[str, str] = {}
    for k, d in enumerate(defs):
        definitions[d] = _sum(draw, states + inputs + defs[:k], params, 1, 2, kinds)
    if definitions:
        data["definitions"] = definitions
        features.append(f"definitions={len(definitions)}")

    variables = states + inputs + defs
    dynamics: dict[str, str] = {}
    for i, s in enumerate(states):
        if nx > 1 and draw(st.integers(0, 3)) == 0:  # d/dt s = another state: a free integrator
            dynamics[s] = states[(i + 1) % nx]
            features.append("integrator")
            continue
        damping = f"-{_number(draw, 2, 30)!r}*{s}"
        rest = _sum(draw, variables, params, 0, 3, kinds)
        coupling = f"{_number(draw, -20, 20)!r}*{draw(st.sampled_from(inputs))}"
        dynamics[s] = " + ".join(t for t in (damping, rest, coupling) if t)
    data["dynamics"] = dynamics

    if draw(st.integers(0, 2)) == 0:
        n = draw(st.integers(1, min(3, nx)))
        chosen = draw(st.permutations(states))[:n]
        pivoting = n > 1 and draw(st.booleans())
        matrix: list[list[str | float]] = [[0.0] * n for _ in range(n)]
        if pivoting:  # dominant along a cyclic permutation: LU must exchange rows
            for r in range(n):
                for col in range(n):
                    matrix[r][col] = (_number(draw, 10, 30) if col == (r + 1) % n
                                      else _number(draw, -2, 2, nonzero=False))
        else:
            for r in range(n):
                matrix[r][r] = (f"{_number(draw, 10, 30)!r} + 0.2*cos("
                                f"{draw(st.sampled_from(states))})")
                for col in range(r + 1, n):
                    matrix[r][col] = matrix[col][r] = _number(draw, -25, 25, 100.0, False)
        data["mass_matrix"] = {"states": chosen, "matrix": matrix}
        features.append(f"mass:{'pivoting' if pivoting else 'dominant'}:{n}")

    outputs: dict[str, str] = {}
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(("state", "state", "definition", "expression")))
        if kind == "definition" and defs:
            name = draw(st.sampled_from(defs))
            outputs.setdefault(name, name)
        elif kind == "expression" and spare:
            feedthrough = draw(st.booleans())
            scope = states + defs + (inputs if feedthrough else [])
            outputs[spare.pop()] = _sum(draw, scope, params, 1, 2, kinds)
            features.append("output:feedthrough" if feedthrough else "output:expression")
        else:
            name = draw(st.sampled_from(states))
            outputs.setdefault(name, name)
    data["outputs"] = outputs
    features.append(f"ny={len(outputs)}")

    keys = list(dict.fromkeys([*states, *defs, *outputs]))
    constrained = draw(st.lists(st.sampled_from(keys), max_size=3, unique=True))
    if constrained:
        data["constraints"] = {k: _constraint(draw, features, equality=True)
                               for k in constrained}
    features.append(f"ng={len(constrained)}")
    bounded = draw(st.lists(st.sampled_from(inputs), max_size=nu, unique=True))
    if bounded:
        data["input_bounds"] = {j: _bound(draw, 30, features, equality=False) for j in bounded}
    features.append(f"bounded_inputs={len(bounded)}")

    horizon = draw(st.integers(2, 8))
    data["mpc"] = {
        "sample_time": draw(st.sampled_from((0.005, 0.01, 0.02, 0.025, 0.05, 0.08, 0.1))),
        "horizon": horizon,
        "output_weights": [draw(st.sampled_from((0.0, 0.1, 1.0, 10.0, 100.0)))
                           for _ in outputs],
        "input_rate_weights": [draw(st.sampled_from((1.0e-3, 1.0e-2, 0.1, 1.0)))
                               for _ in inputs],
    }
    features.append(f"horizon={horizon}")

    solver: dict[str, Any] = {}
    if backend != "active_set" or draw(st.booleans()):
        solver["backend"] = backend
    if draw(st.integers(0, 5)) == 0:
        solver["max_iter"] = draw(st.sampled_from((3, 50, 10_000)))
        features.append(f"max_iter={solver['max_iter']}")
    if backend == "osqp" and draw(st.integers(0, 3)) == 0:
        solver["eps_abs"] = solver["eps_rel"] = draw(st.sampled_from((1.0e-6, 1.0e-4)))
    if solver:
        data["solver"] = solver
    features.append(f"backend={backend}")

    if draw(st.integers(0, 2)) == 0:
        state = [_number(draw, -2, 2, nonzero=False) for _ in states]
        for key, written in data.get("constraints", {}).items():
            lo, hi = written["bounds"] if isinstance(written, dict) else written
            if key in states and lo == hi == 0.0:
                state[states.index(key)] = 0.0  # an equality constraint holds initially
        initial: list[float | str] = list(state)
        if draw(st.booleans()) and params:
            initial[0] = f"{params[0]}/20"  # a parameter expression: at most 0.1
        data["simulation"] = {"initial_state": initial,
                              "initial_input": [_number(draw, -3, 3, nonzero=False)
                                                for _ in inputs]}
        features.append("simulation")
    features += [f"term:{k}" for k in sorted(set(kinds))]
    return RandomModel(data, model_text(data), backend, tuple(features))
