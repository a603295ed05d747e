"""Symbolic model -> the straight-line C functions of ``<prefix>_model.c``.

One :class:`~slmpcgen.codegen.cprint.CFunction` per model quantity, all row-major:

========  ====================  =======================================================
name      size                  content
========  ====================  =======================================================
f         n_x                   right-hand sides of the dynamics entries
f_jac     n_x x (n_x + n_u)     [df/dx, df/du]
mass      n_s x n_s             mass matrix (models with ``mass_matrix`` only)
mv_jac    n_s x (n_x + n_u)     [d(M v)/dx, d(M v)/du] (mass-matrix models only)
y         n_y                   outputs
y_jac     n_y x (n_x + n_u)     [dy/dx, dy/du]
g         n_g                   constraint functions (models with constraints only)
g_jac     n_g x (n_x + n_u)     [dg/dx, dg/du]
========  ====================  =======================================================
"""

from __future__ import annotations

import sympy as sp

from slmpcgen.codegen.cprint import CFunction, argument_symbols, straight_line
from slmpcgen.codegen.creal import Real
from slmpcgen.model.symbolic import SymbolicModel


def model_functions(model: SymbolicModel, real: Real = "double") -> tuple[CFunction, ...]:
    """Every model function the controller calls, in a fixed order."""
    rename = {**argument_symbols(model.x, "x"), **argument_symbols(model.u, "u"),
              **argument_symbols(model.v, "v"), **argument_symbols(model.p, "p")}
    xu = ("x", "u", "p") if model.p else ("x", "u")

    def fn(name: str, comment: str, matrix: sp.ImmutableMatrix,
           args: tuple[str, ...] = xu) -> CFunction:
        return straight_line(name, comment, args, list(matrix), rename, real)

    def joined(jx: sp.ImmutableMatrix, ju: sp.ImmutableMatrix) -> sp.ImmutableMatrix:
        return sp.ImmutableMatrix.hstack(jx, ju)

    nz = model.nx + model.nu
    out = [fn("f", f"dynamics right-hand sides f(x, u), {model.nx}", model.f),
           fn("f_jac", f"[df/dx, df/du], {model.nx} x {nz}", joined(model.f_x, model.f_u))]
    if model.mass is not None:
        assert model.mv_x is not None and model.mv_u is not None
        ns = len(model.mass_index)
        out.append(fn("mass", f"mass matrix M(x, u), {ns} x {ns}", model.mass))
        out.append(fn("mv_jac", f"[d(M v)/dx, d(M v)/du], {ns} x {nz}",
                      joined(model.mv_x, model.mv_u), (*xu, "v")))
    out.append(fn("y", f"outputs y(x, u), {model.y.rows}", model.y))
    out.append(fn("y_jac", f"[dy/dx, dy/du], {model.y.rows} x {nz}",
                  joined(model.y_x, model.y_u)))
    if model.g.rows:
        out.append(fn("g", f"constraint functions g(x, u), {model.g.rows}", model.g))
        out.append(fn("g_jac", f"[dg/dx, dg/du], {model.g.rows} x {nz}",
                      joined(model.g_x, model.g_u)))
    return tuple(out)


def legend(model: SymbolicModel) -> tuple[str, ...]:
    """Comment lines naming each argument entry (user names appear in comments only)."""
    spec = model.spec
    unit = spec.units.unit

    def of(name: str) -> str:
        return f" [{unit(name)}]" if unit(name) else ""

    lines = [f"x[{i}] = {name}{of(name)}" for i, name in enumerate(spec.states)]
    lines += [f"u[{i}] = {name}{of(name)}" for i, name in enumerate(spec.inputs)]
    lines += [f"v[{i}] = d/dt {spec.states[k]}"
              + (f" [{unit(spec.states[k])}/{spec.units.time}]" if unit(spec.states[k]) else "")
              for i, k in enumerate(model.mass_index)]
    return tuple(lines)
