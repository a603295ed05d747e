"""The workspace struct of a generated controller: its members, its scratch union, its size.

The members are the controller's own (linearization, discretization, condensing output and
the solution), then the backend's and the formulation's, grouped by type: reals first, ints
last (:func:`workspace_members`). The scratch union holds what only one stage uses: the
discretization's and the condensing's work, and the backend's opaque work.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from slmpcgen.codegen.creal import Real
from slmpcgen.formulations.layout import QpLayout


@dataclass(frozen=True)
class Member:
    """One array of the workspace struct."""

    ctype: str
    name: str
    size: int
    comment: str


def _arrays(ctype: str, rows: Sequence[tuple[str, int, str]]) -> tuple[Member, ...]:
    return tuple(Member(ctype, name, max(1, size), comment) for name, size, comment in rows)


def reals(prefix: str, rows: Sequence[tuple[str, int, str]]) -> tuple[Member, ...]:
    """``(name, size, comment)`` rows as arrays of ``<prefix>_real`` (sizes at least 1: C has
    no empty arrays)."""
    return _arrays(f"{prefix}_real", rows)


def ints(rows: Sequence[tuple[str, int, str]]) -> tuple[Member, ...]:
    """``(name, size, comment)`` rows as arrays of ``int`` (sizes at least 1)."""
    return _arrays("int", rows)


def runtime_members(prefix: str, layout: QpLayout, runtime: Sequence[str], n_params: int = 0
                    ) -> tuple[Member, ...]:
    """The runtime parameters, and the weights and bounds ``codegen.runtime`` keeps in the
    workspace (set to the model file's values by ``<name>_init``, changed by the setters)."""
    nu, ny, ng = layout.nu, layout.ny, layout.ng
    rows: list[tuple[str, int, str]] = []
    if n_params:
        rows.append(("p", n_params, "runtime parameters"))
    if "weights" in runtime:
        rows += [("q_weight", ny, "output weights Q"), ("r_weight", nu, "input-rate weights R")]
        if layout.terminal_weights is not None:
            rows.append(("qt_weight", ny, "terminal weights Q_T"))
        if layout.input_weights is not None:
            rows.append(("w_weight", nu, "input weights W"))
    if "bounds" in runtime:
        rows += [("u_lower", nu, "input lower bounds"), ("u_upper", nu, "input upper bounds"),
                 ("g_lower", ng, "constraint lower bounds"),
                 ("g_upper", ng, "constraint upper bounds")]
    return reals(prefix, rows)


def common_members(prefix: str, layout: QpLayout, blocks: int,
                   condensed: bool = True) -> tuple[Member, ...]:
    """The arrays every controller has; ``blocks`` output and constraint blocks (one per lag,
    or one per step and increment: the formulation's). The condensing's output (blocks, free
    responses, ``q``, ``l``, ``u``) only when ``condensed`` (the sparse formulation's stage
    data are its backend's)."""
    nx, nu, ny, ng, n = layout.nx, layout.nu, layout.ny, layout.ng, layout.horizon
    nz = nx + nu
    condensing = [
        ("ybl", blocks * ny * nu, "output blocks (see _condense.c)"),
        ("yerr", n * ny, "free output errors y_free - r"),
        ("gbl", blocks * ng * nu, "constraint blocks (see _condense.c)"),
        ("gfree", n * ng, "free constraint functions"),
        ("q", layout.n_var, "QP gradient"),
        ("l", layout.n_con, "QP lower bounds"),
        ("u", layout.n_con, "QP upper bounds"),
    ] if condensed else []
    return reals(prefix, [
        ("u_prev", nu, "input applied last (the linearization input)"),
        ("xdot", nx, "F(x, u_prev)"),
        ("jac", max(nx, ny, ng) * nz, "scratch: model Jacobians [J_x, J_u]"),
        ("A_c", nx * nx, "dF/dx, row-major"),
        ("B_c", nx * nu, "dF/du"),
        ("K_c", nx, "F - A_c x - B_c u"),
        ("C_c", ny * nx, "dy/dx"),
        ("D_c", ny * nu, "dy/du"),
        ("y_c", ny, "y - C_c x - D_c u"),
        ("G_c", ng * nx, "dg/dx"),
        ("H_c", ng * nu, "dg/du"),
        ("g_c", ng, "g - G_c x - H_c u"),
        ("A_d", nx * nx, "discrete dynamics"),
        ("B_d", nx * nu, "discrete input matrix"),
        ("K_d", nx, "discrete affine term"),
        *condensing,
        ("du", layout.n_var, "solution: input increments"),
    ])


def scratch_groups(prefix: str,
                   layout: QpLayout) -> tuple[tuple[str, tuple[Member, ...]], ...]:
    """The controller's own arrays that only one stage uses (the discretization's): they share
    memory (a union) with the formulation's and the backend's work."""
    nx, nu = layout.nx, layout.nu
    naug = nx + nu + 1
    t = f"{prefix}_real"
    return (
        ("discretize", (Member(t, "aug", naug * naug, "[[A_c, B_c, K_c], [0, 0, 0]] Ts"),
                        Member(t, "expm", naug * naug, "its exponential"),
                        Member(t, "expm_work", 7 * naug * naug, "expm work array"))),
    )


def struct_bytes(members: Sequence[Member], scratch: Sequence[int], real: Real) -> int:
    """sizeof the workspace struct: its arrays, two ints (``solver_status``, ``iterations``)
    and the scratch union (the largest of ``scratch``), padded to a real's alignment."""
    real_bytes = 8 if real == "double" else 4
    total = group_bytes(members, real) + 2 * 4 + max(scratch, default=0)
    return -(-total // real_bytes) * real_bytes


def group_bytes(members: Sequence[Member], real: Real) -> int:
    """Bytes of a group of members (one struct of the scratch union, unpadded)."""
    real_bytes = 8 if real == "double" else 4
    return sum(m.size * (4 if m.ctype == "int" else real_bytes) for m in members)
