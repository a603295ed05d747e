"""The stages of one control step as data: linearization, discretization, prediction and the
condensed QP. Every formulation's numpy reference returns them, the loaded C returns them too
(:mod:`slmpcgen.native.loader`), and tests compare the two field by field. Nothing here
computes: these are the types only, so the loader and the backends import no solver.
"""

from __future__ import annotations

from dataclasses import dataclass

from slmpcgen.arrays import Array


@dataclass(frozen=True)
class Linearization:
    """Affine models at one operating point: dynamics, outputs and constraint functions."""

    x_op: Array
    u_op: Array
    xdot: Array  # F(x_op, u_op)
    A_c: Array
    B_c: Array
    K_c: Array
    C_c: Array
    D_c: Array
    y_c: Array  # y ~ C_c x + D_c u + y_c
    G_c: Array
    H_c: Array
    g_c: Array  # g ~ G_c x + H_c u + g_c


@dataclass(frozen=True)
class Discretization:
    """``x_{i+1} = A_d x_i + B_d u_i + K_d`` under zero-order hold."""

    A_d: Array
    B_d: Array
    K_d: Array


@dataclass(frozen=True)
class Prediction:
    """Predicted states, outputs and constraint functions at ``k+1..k+N`` (stacked, time-major)
    as ``free + S @ du``."""

    Sx: Array
    x_free: Array
    Sy: Array
    y_free: Array
    Sg: Array
    g_free: Array


@dataclass(frozen=True)
class CondensedQP:
    """``min 1/2 du'P du + q'du  s.t.  l <= A du <= u`` (dense; ``+-inf`` where unbounded)."""

    P: Array
    q: Array
    A: Array
    l: Array
    u: Array
