"""The condensed QP's layout: sizes, row order, bounds, weights and structural sparsity.

Decision variables are the input increments ``du = [du_0; ...; du_{N-1}]`` (``N`` = horizon,
``u_i = u_{k-1} + du_0 + ... + du_i``), then one slack ``s_k >= 0`` per soft constraint: the
largest violation of that constraint over the horizon, penalized by
``linear_k s_k + quadratic_k / 2 s_k^2`` (an exact penalty: with ``linear_k`` above the
constraint's multipliers, the slack is zero whenever the hard problem is feasible). Constraint
rows come in four time-major groups:

1. ``g`` rows: for predicted step ``i = 1..N`` and each spec constraint ``c``, row
   ``(i-1)*n_g + c`` bounds ``g_c(x_{k+i}, u_{k+i-1})``; for a soft constraint this row is its
   lower side only, ``g_c + s_k >= lower``;
2. input rows: for step ``i = 0..N-1`` and each bounded input ``b``, row
   ``N*n_g + i*n_b + b`` bounds ``u_{k+i}[b]``;
3. soft upper rows: for step ``i = 1..N`` and soft constraint ``k``, row
   ``N*n_g + N*n_b + (i-1)*n_s + k`` is ``g_c - s_k <= upper``;
4. slack rows: row ``N*n_g + N*n_b + N*n_s + k`` is ``s_k >= 0``.

Without soft constraints groups 3 and 4 are empty and the QP is the plain one.

A function of the state and the input at predicted step ``i`` is evaluated with the input that
acted over the interval ending there, ``u_{k+i-1}`` (its left limit at ``t_{k+i}`` under
zero-order hold). So every input of the horizon, ``u_k`` included, enters the constraint rows,
and no input beyond the horizon is needed. Outputs follow the same convention.

The structural pattern is what the generated solver is built from: it must contain every entry
that can ever be non-zero, whatever the linearization point (a pattern read off one numerical
linearization loses entries).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from slmpcgen.arrays import Mask
from slmpcgen.model.spec import Integrator, ModelSpec

if TYPE_CHECKING:
    from slmpcgen.formulations.terminal import TerminalCost
    from slmpcgen.model.numeric import NumericModel


@dataclass(frozen=True)
class QpLayout:
    """Everything about the QP that does not change from step to step."""

    horizon: int
    nx: int
    nu: int
    ny: int
    ng: int
    sample_time: float
    output_weights: tuple[float, ...]
    input_rate_weights: tuple[float, ...]
    g_lower: tuple[float, ...]  # -inf where unbounded
    g_upper: tuple[float, ...]
    u_lower: tuple[float, ...]
    u_upper: tuple[float, ...]
    bounded_inputs: tuple[int, ...]
    soft: tuple[int, ...] = ()  # indices of the soft constraints, ascending
    soft_linear: tuple[float, ...] = ()  # their penalty weights
    soft_quadratic: tuple[float, ...] = ()
    #: Extra weights on the outputs at ``k+N`` (None: no terminal term).
    terminal_weights: tuple[float, ...] | None = None
    #: Weights on ``u_{k+i} - u_ref_i`` (None: no input cost, no input references in ``r``).
    input_weights: tuple[float, ...] | None = None
    #: ``mpc.scaling``: the typical magnitudes of the states and the inputs; the QP's variables
    #: are the physical ones divided by them (None: not written, the QP in physical units).
    state_scales: tuple[float, ...] | None = None
    input_scales: tuple[float, ...] | None = None
    #: ``mpc.terminal: lqr``: the LQR terminal cost's constants (None: no such term).
    terminal_cost: TerminalCost | None = field(default=None, compare=False)
    #: Along a plan (modes ltv, sqp): how an interval is discretized at its operating point
    #: (``mpc.integrator``), and the RK4 steps per interval.
    integrator: Integrator = "exact"
    rk4_steps: int = 1
    #: ``codegen.runtime: bounds``: the bounds are set at run time (any row may be made an
    #: equality there).
    runtime_bounds: bool = False

    @property
    def nr(self) -> int:
        """Columns of a reference row: the outputs, then the inputs when they have weights."""
        return self.ny + (self.nu if self.input_weights is not None else 0)

    @property
    def equalities(self) -> bool:
        """A stage row may be an equality (``lower == upper``): a hard constraint or an input
        bound of the model file is one, or the bounds are set at run time (a soft
        constraint's rows are one-sided)."""
        hard = [(lo, hi) for i, (lo, hi) in enumerate(zip(self.g_lower, self.g_upper))
                if i not in self.soft]
        return self.runtime_bounds or any(
            lo == hi for lo, hi in (*hard, *zip(self.u_lower, self.u_upper)))

    @property
    def n_soft(self) -> int:
        return len(self.soft)

    @property
    def n_du(self) -> int:
        """The input increments (the first variables)."""
        return self.horizon * self.nu

    @property
    def n_var(self) -> int:
        return self.n_du + self.n_soft

    @property
    def n_g_rows(self) -> int:
        return self.horizon * self.ng

    @property
    def n_u_rows(self) -> int:
        return self.horizon * len(self.bounded_inputs)

    @property
    def stage_rows(self) -> int:
        """The rows of one stage of the sparse formulation: the constraint functions, then the
        bounded inputs, then per soft constraint its upper side and ``s_k >= 0`` (see
        :func:`slmpcgen.formulations.sparse.stage_rows`)."""
        return self.ng + len(self.bounded_inputs) + 2 * self.n_soft

    @property
    def stage_size(self) -> int:
        """The sparse formulation's stage ``z_i = [x; u; s]``: the slacks of the soft
        constraints are constant states (see :mod:`slmpcgen.formulations.sparse`)."""
        return self.nx + self.nu + self.n_soft

    @property
    def stage_inputs(self) -> int:
        """The sparse formulation's ``v_i = [du_i; e_i]``: ``e_0`` sets the slacks."""
        return self.nu + self.n_soft

    @property
    def soft_rows(self) -> int:
        """First row of group 3 (the soft constraints' upper sides)."""
        return self.n_g_rows + self.n_u_rows

    @property
    def slack_rows(self) -> int:
        """First row of group 4 (``s_k >= 0``)."""
        return self.soft_rows + self.horizon * self.n_soft

    @property
    def n_con(self) -> int:
        return self.slack_rows + self.n_soft

    def p_pattern(self) -> Mask:
        """Upper triangle of the (dense) condensed Hessian."""
        return np.triu(np.ones((self.n_var, self.n_var), dtype=bool))

    def a_pattern(self) -> Mask:
        """Structural non-zeros of the constraint matrix (block lower triangular)."""
        n, nu = self.horizon, self.nu
        mask = np.zeros((self.n_con, self.n_var), dtype=bool)
        for i in range(1, n + 1):
            # x_{k+i} and u_{k+i-1} depend on du_0 .. du_{i-1}
            mask[(i - 1) * self.ng : i * self.ng, : i * nu] = True
        nb = len(self.bounded_inputs)
        for i in range(n):
            for b, inp in enumerate(self.bounded_inputs):
                row = self.n_g_rows + i * nb + b
                mask[row, inp : (i + 1) * nu : nu] = True
        for k, c in enumerate(self.soft):
            column = self.n_du + k
            for i in range(1, n + 1):
                mask[(i - 1) * self.ng + c, column] = True
                upper = self.soft_rows + (i - 1) * self.n_soft + k
                mask[upper, : i * nu] = True
                mask[upper, column] = True
            mask[self.slack_rows + k, column] = True
        return mask


def make_layout(spec: ModelSpec, model: NumericModel | None = None, *,
                sizes_only: bool = False) -> QpLayout:
    """QP layout of a spec. With ``mpc.terminal: lqr`` the terminal cost is designed from
    ``model`` (built from the spec when not given), unless only the sizes are wanted."""
    inf = float("inf")
    terminal_cost = None
    if spec.mpc.terminal is not None and not sizes_only:
        from slmpcgen.formulations.terminal import design  # it imports the formulations
        from slmpcgen.model.numeric import NumericModel
        from slmpcgen.model.symbolic import build_symbolic

        terminal_cost = design(spec, model if model is not None else
                               NumericModel(build_symbolic(spec)))

    def side(value: float | None, default: float) -> float:
        return default if value is None else value

    return QpLayout(
        horizon=spec.mpc.horizon, nx=spec.nx, nu=spec.nu, ny=spec.ny, ng=len(spec.constraints),
        sample_time=spec.mpc.sample_time,
        output_weights=spec.mpc.output_weights, input_rate_weights=spec.mpc.input_rate_weights,
        g_lower=tuple(side(c.bound.lower, -inf) for c in spec.constraints),
        g_upper=tuple(side(c.bound.upper, inf) for c in spec.constraints),
        u_lower=tuple(side(b.lower, -inf) for b in spec.input_bounds),
        u_upper=tuple(side(b.upper, inf) for b in spec.input_bounds),
        bounded_inputs=spec.bounded_inputs,
        soft=tuple(i for i, c in enumerate(spec.constraints) if c.soft is not None),
        soft_linear=tuple(c.soft.linear for c in spec.constraints if c.soft is not None),
        soft_quadratic=tuple(c.soft.quadratic for c in spec.constraints if c.soft is not None),
        terminal_weights=spec.mpc.terminal_weights, input_weights=spec.mpc.input_weights,
        state_scales=None if spec.mpc.scaling is None else spec.mpc.scaling.states,
        input_scales=None if spec.mpc.scaling is None else spec.mpc.scaling.inputs,
        terminal_cost=terminal_cost,
        integrator=spec.mpc.integrator, rk4_steps=spec.mpc.rk4_steps,
        runtime_bounds="bounds" in spec.codegen.runtime,
    )
