"""Size bounds of a model file, in one place, checked before any heavy work.

Every bound here is checked by :mod:`slmpcgen.model.spec` while the file is validated (``check``,
``build`` and every other command load a file through it), from the parsed trees and the sizes
alone: nothing symbolic has been built, no array allocated, when a file is refused. A refusal is
one :class:`~slmpcgen.errors.ModelFileError` naming the key and the bound.

The examples' values (``examples/*.yaml``; the largest over them, vsa_chain3's for most) are
written next to each bound; the models of
``tests/`` are smaller still (hypothesis draws 1-6 states, 1-3 inputs, horizons 2-8).

Models at the bounds, measured on one core of a loaded 2-core machine: 62 states sharing one
product of 62 factors (Jacobian work 484,538 of 500,000) check in 9.6 s and build in 36 s
(18.6 s generating, 14 s cross-compiling for the Cortex-M4F; 135 MB peak, a 124 KB
``_model.c``); 200 inputs at horizon 5 (1000 QP variables, 7.6 MiB of dense arrays, 11.6 MiB of
workspace) check in 5.2 s and build in 12 s with ``active_set``; with ``osqp`` its generated
data is 69 MB of C (16 s generating, 71 s cross-compiling, 0.7 GB peak). Before these bounds,
200 states sharing a product of 200 factors took 146 s to check and 500 s to generate, and 1000
steps x 200 inputs raised MemoryError (37 GiB).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # expr reads its bounds from here
    from slmpcgen.model import expr as ex


@dataclass(frozen=True)
class Limits:
    """The bounds (see the module docstring; the examples' largest value after each)."""

    #: Characters of one expression (examples: 372).
    expression_chars: int = 20_000
    #: Syntax nodes of one expression as written (examples: 141).
    expression_nodes: int = 5_000
    #: Nesting of operators and calls (examples: 12).
    expression_depth: int = 60
    #: Nodes of one expression with the definitions it uses substituted (examples: 232).
    expanded_nodes: int = 20_000
    #: Magnitude of a literal exponent (``x**65`` is refused).
    literal_exponent: int = 64
    #: Bits of an exact constant (an integer, or a fraction's numerator or denominator).
    constant_bits: int = 4096
    #: States, and inputs, each (examples: 21 states, 9 inputs).
    states: int = 200
    inputs: int = 200
    #: Prediction horizon in steps (examples: 40).
    horizon: int = 1000
    #: Nodes of all expressions together with the definitions substituted: dynamics, outputs,
    #: constraint functions and mass-matrix entries (examples: 1,466, vsa_chain3).
    total_nodes: int = 50_000
    #: The Jacobians' work estimate, summed over those expressions: their nodes plus the
    #: chain rule's upper estimate of their derivatives' nodes (:func:`tree_size`)
    #: (examples: 4,449, vsa_chain3).
    jacobian_work: int = 500_000
    #: Entries of the Jacobians (rows: dynamics, outputs, constraints, mass-matrix rows;
    #: columns: states and inputs), each printed as one C statement (examples: 1,440).
    jacobian_entries: int = 40_000
    #: Bytes of the condensed QP's dense arrays in double, ``8 (n_var^2 + n_con n_var)``, the
    #: Hessian and the constraint matrix the reference controller and the generator build
    #: (examples: 950,400 B = 0.91 MiB, vsa_chain3: 180 variables, 480 rows).
    qp_dense_bytes: int = 8 * 2**20
    #: The generated workspace (static RAM) in double, the largest over both backends and both
    #: modes (what ``slmpcgen.codegen.emit.workspace_bytes`` computes; examples: 835,144 B = 0.80
    #: MiB,
    #: vsa_chain3 in LTV mode).
    workspace_bytes: int = 16 * 2**20


LIMITS = Limits()


def mib(value: int) -> str:
    """Bytes for a message: ``8 MiB``, ``37.25 GiB``."""
    if value >= 2**30:
        return f"{value / 2**30:.4g} GiB"
    return f"{value / 2**20:.4g} MiB"


@dataclass(frozen=True)
class TreeSize:
    """An expression's expanded size, the occurrences of states and inputs in it, and an
    upper estimate of the size of all its partial derivatives together."""

    nodes: int
    variables: int
    derivatives: int

    @property
    def jacobian_work(self) -> int:
        """What the symbolic stage builds for it: the expression and its derivatives."""
        return self.nodes + self.derivatives


def tree_size(tree: ex.Expr, definitions: Mapping[str, TreeSize],
              variables: frozenset[str]) -> TreeSize:
    """:class:`TreeSize` of ``tree`` with each definition counted as its own expanded size.

    The derivative estimate follows the chain rule: a sum's derivatives are its terms', while
    a product, a quotient, a power or a function call copies its other operand (or its
    argument) once into the derivative by each variable occurring in it, so a product of 200
    variables has derivatives of about 200 x 400 nodes and a sum of 200 of them about 200.
    """
    from slmpcgen.model import expr as ex

    def leaf(e: ex.Num | ex.Name) -> TreeSize:
        if isinstance(e, ex.Name):
            if e.id in definitions:
                return definitions[e.id]
            if e.id in variables:
                return TreeSize(1, 1, 1)
        return TreeSize(1, 0, 0)

    def neg(a: TreeSize) -> TreeSize:
        return TreeSize(1 + a.nodes, a.variables, a.derivatives + a.variables)

    def binop(op: str, a: TreeSize, b: TreeSize) -> TreeSize:
        nodes, occurrences = 1 + a.nodes + b.nodes, a.variables + b.variables
        inner = a.derivatives + b.derivatives
        if op in ("+", "-"):
            copies = 0
        elif op == "*":  # a'b + ab'
            copies = a.variables * b.nodes + b.variables * a.nodes
        elif op == "/":  # a'/b - a b'/b^2
            copies = a.variables * b.nodes + b.variables * (a.nodes + 2 * b.nodes)
        else:  # b a^(b-1) a' + log(a) a^b b'
            copies = a.variables * (a.nodes + b.nodes) + b.variables * (2 * a.nodes + b.nodes)
        return TreeSize(nodes, occurrences, inner + copies + occurrences)

    def call(_: str, args: list[TreeSize]) -> TreeSize:
        nodes = 1 + sum(a.nodes for a in args)
        occurrences = sum(a.variables for a in args)
        # f'(a) a': the derivative holds the arguments (atan2: both, squared) once per variable
        copies = occurrences * 3 * (nodes - 1)
        return TreeSize(nodes, occurrences,
                        sum(a.derivatives for a in args) + copies + occurrences)

    return ex.fold(tree, leaf, neg, binop, call)


#: The largest file of a generated folder that slmpcgen reads back (``validate --generated``,
#: ``bench --generated``, the loader, the manifest): OSQP's generated data of a model at the
#: bounds above is 69 MB of C (measured: 200 inputs, horizon 5, backend osqp); a larger file is
#: not ours, and reading it whole could exhaust memory (a sparse file of 3 GB did).
MAX_GENERATED_FILE_BYTES = 256 * 2**20
