"""The stages of one control step as data: linearization, discretization, prediction and the
condensed QP. Every formulation's numpy reference returns them, the loaded C returns them too
(:mod:`slmpcgen.native.loader`), and tests compare the two field by field. Nothing here
computes: these are the types only, so the loader and the backends import no solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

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


@dataclass(frozen=True)
class StageQP:
    """The sparse (stage-wise) QP of one control step, in the augmented state
    ``z_i = [x_{k+i}; u_{k+i-1}]`` and the increments ``v_i = du_i``:

    ``min sum_{i=0}^{N-1} 1/2 v_i'R_i v_i + sum_{i=1}^{N} (1/2 z_i'Q_i z_i + q_i'z_i)``
    s.t. ``z_{i+1} = A_i z_i + B_i v_i + b_i`` (``z_0`` given) and ``lo_i <= D_i z_i <= hi_i``
    for ``i = 1..N`` (``+-inf`` where a side is absent). Index 0 of ``Q``, ``q``, ``D``, ``lo``
    and ``hi`` is unused (zeros), so stage ``i`` is index ``i`` everywhere.
    """

    z0: Array  # (nz,)
    A: Array  # (N, nz, nz)
    B: Array  # (N, nz, nv)
    b: Array  # (N, nz)
    Q: Array  # (N+1, nz, nz)
    q: Array  # (N+1, nz)
    R: Array  # (N, nv, nv)
    D: Array  # (N+1, m, nz)
    lo: Array  # (N+1, m)
    hi: Array  # (N+1, m)


@dataclass(frozen=True)
class StageSolution:
    """A stage-wise QP solver's answer: the increments ``v`` (``(N, nv)``), its status and
    iterations, whether ``v`` is to be applied (``usable``), and the stages."""

    v: Array
    status: str
    iterations: int
    usable: bool
    #: The stages ``z_0 .. z_N`` (``(N+1, nz)``) when the solver keeps them (the
    #: interior-point method; None: OSQP's increments only).
    z: Array | None = None


class StageSolver(Protocol):
    """The QP solver of the sparse formulation's numpy reference (the backend's: the
    interior-point twin, or OSQP's Python solver on the stacked QP)."""

    def reset(self) -> None:
        """Forget any warm start (a new closed loop)."""
        ...

    def solve(self, qp: StageQP) -> StageSolution:
        """Solve ``qp`` (warm-started from the previous solve when the solver keeps one)."""
        ...
