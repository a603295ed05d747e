"""``mpc.scaling``: the QP in scaled variables, the controller's interface in physical units.

Each state and input has a typical magnitude ``s`` (1 where the model file names none); the
QP's variables are the physical ones divided by it. Weights, bounds, references and the
model stay physical: the change of variables is applied to the QP the formulation built, so
the minimizer is the same point in physical units and only the numbers the solver sees change
(a rate weight of 5e-10 on an input of magnitude 1e4 becomes 0.05).

Condensed formulation (variables ``du = S_u du_hat``, ``S_u`` the input scales per step):
``P_hat = S_u P S_u``, ``q_hat = S_u q``, the constraint columns scaled by ``S_u``, and each
input-bound row divided by its input's scale, so its entries stay 1 and its bounds are in
scaled units (the generated C's solvers use that structure). The states are eliminated, so
their scales change nothing here.

Sparse formulation (``z = S_z z_hat``, ``S_z = diag(S_x, S_u)``, ``v = S_u v_hat``):
``A_hat = S_z^-1 A S_z``, ``B_hat = S_z^-1 B S_u``, ``b_hat = S_z^-1 b``, ``z0_hat = S_z^-1 z0``,
``Q_hat = S_z Q S_z``, ``q_hat = S_z q``, ``R_hat = S_u R S_u`` and the rows ``D S_z`` with the
same bounds.

The slacks of soft constraints keep their scale (1).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.stages import CondensedQP, StageQP


def _scales(written: tuple[float, ...] | None, count: int) -> Array:
    """The written scales, or ones without ``mpc.scaling``."""
    return np.ones(count) if written is None else np.asarray(written, dtype=float)


def variable_scales(layout: QpLayout) -> Array:
    """The scale of each condensed QP variable: the input scales per step, 1 for the slacks."""
    inputs = _scales(layout.input_scales, layout.nu)
    return np.concatenate([np.tile(inputs, layout.horizon), np.ones(layout.n_soft)])


def input_row_scales(layout: QpLayout) -> Array:
    """The scale of each input-bound row of the condensed QP (its input's)."""
    inputs = _scales(layout.input_scales, layout.nu)
    return np.tile(inputs[list(layout.bounded_inputs)], layout.horizon)


def scale_condensed(layout: QpLayout, qp: CondensedQP) -> CondensedQP:
    """The condensed QP in ``du_hat`` (module docstring); unchanged without ``mpc.scaling``."""
    if layout.input_scales is None:
        return qp
    s = variable_scales(layout)
    rows = np.ones(layout.n_con)
    first = layout.n_g_rows
    rows[first:first + layout.n_u_rows] = input_row_scales(layout)
    return CondensedQP(P=s[:, None] * qp.P * s[None, :], q=s * qp.q,
                       A=qp.A * s[None, :] / rows[:, None], l=qp.l / rows, u=qp.u / rows)


def physical_increments(layout: QpLayout, solution: Array) -> Array:
    """``du = S_u du_hat`` (and the slacks as they are) of a solution of the scaled QP."""
    if layout.input_scales is None:
        return solution
    return np.asarray(solution, dtype=float) * variable_scales(layout)[: len(solution)]


def stage_scales(layout: QpLayout) -> tuple[Array, Array]:
    """``S_z`` and ``S_u`` of the sparse formulation (ones without ``mpc.scaling``)."""
    inputs = _scales(layout.input_scales, layout.nu)
    return np.concatenate([_scales(layout.state_scales, layout.nx), inputs]), inputs


def scale_stage_qp(layout: QpLayout, qp: StageQP) -> StageQP:
    """The stage-wise QP in ``z_hat, v_hat`` (module docstring); unchanged without scaling."""
    if layout.input_scales is None:
        return qp
    sz, su = stage_scales(layout)
    return replace(
        qp, z0=qp.z0 / sz, A=qp.A * sz[None, None, :] / sz[None, :, None],
        B=qp.B * su[None, None, :] / sz[None, :, None], b=qp.b / sz[None, :],
        Q=qp.Q * sz[None, :, None] * sz[None, None, :], q=qp.q * sz[None, :],
        R=qp.R * su[None, :, None] * su[None, None, :], D=qp.D * sz[None, None, :])
