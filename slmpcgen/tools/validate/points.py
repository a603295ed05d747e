"""The seeded points a stage is checked at: the two classes (``box``, the model's box, and
``near``, the operating region), drawing them, pulling one towards the initial condition, and
the feasibility margin of a point's QP by which HiGHS certifies it for the solver stage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.condensed import OSQP_INFTY
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.validate.tolerance import ValidationUsageError

POINT_CLASSES: tuple[str, ...] = ("box", "near")
#: Points per class and seed when nothing is asked for.
DEFAULT_POINTS = 20
DEFAULT_SEED = 0

#: Seeded points drawn per feasible point wanted at most (the solver stage's bounded search).
MAX_DRAWS_PER_POINT = 10
#: Times a solver-stage point whose QP is not certified feasible is pulled halfway towards the
#: initial condition before it is left out (to 1/64 of its distance at most).
MAX_PULLS = 6


@dataclass(frozen=True)
class Point:
    """One point a stage is checked at: the state, the input applied last (the linearization
    input) and the references at ``k+1..k+N`` (``N x n_y``)."""

    index: int
    x: Array
    u: Array
    preview: Array
    scale: float = 1.0  # solver stage: pulled to this fraction of its distance from (x0, u0)


@dataclass(frozen=True)
class Box:
    """Where ``box`` points are drawn: ``x_lower <= x <= x_upper``, ``u_lower <= u <= u_upper``."""

    x_lower: Array
    x_upper: Array
    u_lower: Array
    u_upper: Array


def _interval(centre: float, lower: float | None, upper: float | None,
              half_width: float) -> tuple[float, float]:
    """``[lower, upper]``; a missing side ``half_width`` from ``centre`` (clipped inside)."""
    c = min(max(centre, -np.inf if lower is None else lower), np.inf if upper is None else upper)
    return (c - half_width if lower is None else lower,
            c + half_width if upper is None else upper)


def model_box(spec: ModelSpec) -> Box:
    """The box of the ``box`` points (the rule is in :func:`sample_points`)."""
    x0, u0 = initial_conditions(spec)
    bounds = {c.name: c.bound for c in spec.constraints if c.kind == "state"}
    xs = [_interval(float(x0[i]), b.lower if b else None, b.upper if b else None,
                    0.6 + 0.2 * abs(float(x0[i])))
          for i, b in enumerate(bounds.get(name) for name in spec.states)]
    us = [_interval(float(u0[j]), b.lower, b.upper, 1.0 + 0.1 * abs(float(u0[j])))
          for j, b in enumerate(spec.input_bounds)]
    return Box(np.array([lo for lo, _ in xs]), np.array([hi for _, hi in xs]),
               np.array([lo for lo, _ in us]), np.array([hi for _, hi in us]))


def sample_points(spec: ModelSpec, model: NumericModel, count: int, seed: int,
                  point_class: str) -> tuple[Point, ...]:
    """``count`` seeded points of one class, ``box`` or ``near``.

    Each class is drawn from its own stream seeded by ``(seed, class)``, so point ``i`` is the
    same whatever the number of points:

    ``box``
        States uniform in a box around the ``simulation`` initial state ``x0``: a state with a
        bound in ``constraints`` is drawn inside that bound (on the sides it has); any other
        side lies ``0.6 + 0.2 |x0_i|`` from ``x0_i`` (the central 95 % of the earlier test
        rule, normal perturbations of standard deviation ``0.3 + 0.1 |x0_i|``). Inputs are
        uniform inside their ``input_bounds``; an unbounded side lies ``1 + 0.1 |u0_j|`` from
        the initial input. The references are the outputs at the point plus normal noise of
        standard deviation 0.1.
    ``near``
        The operating region: the same draws pulled to 2 % of their distance from
        ``(x0, u0)``, the references being the outputs at ``(x0, u0)`` plus noise of 0.05:
        realistic QPs.
    """
    if point_class not in POINT_CLASSES:
        raise ValidationUsageError(f"unknown point class {point_class!r} "
                                   f"(classes: {', '.join(POINT_CLASSES)})")
    if count < 1:
        raise ValidationUsageError(f"the number of points must be at least 1, got {count}")
    box = model_box(spec)
    x0, u0 = initial_conditions(spec)
    y0 = model.outputs(x0, u0)
    n, ny = spec.mpc.horizon, spec.ny
    rng = np.random.default_rng([seed, POINT_CLASSES.index(point_class)])
    points = []
    for i in range(count):
        x = rng.uniform(box.x_lower, box.x_upper)
        u = rng.uniform(box.u_lower, box.u_upper)
        noise = rng.normal(size=(n, ny))
        if point_class == "near":
            x, u = x0 + 0.02 * (x - x0), u0 + 0.02 * (u - u0)
            preview = np.tile(y0, (n, 1)) + 0.05 * noise
        else:
            preview = np.tile(model.outputs(x, u), (n, 1)) + 0.1 * noise
        if spec.mpc.input_weights is not None:  # input references around the point's input
            spread = 0.05 if point_class == "near" else 0.1
            preview = np.hstack([preview, np.tile(u, (n, 1))
                                 + spread * rng.normal(size=(n, spec.nu))])
        points.append(Point(i, x, u, preview))
    return tuple(points)


def pulled_point(model: NumericModel, p: Point, x0: Array, u0: Array, scale: float) -> Point:
    """``p`` pulled to ``scale`` of its distance from ``(x0, u0)``; the references move with the
    outputs of ``model`` there (the noise drawn for ``p`` is kept)."""
    if scale == 1.0:
        return p
    x, u = x0 + scale * (p.x - x0), u0 + scale * (p.u - u0)
    shift = model.outputs(x, u) - model.outputs(p.x, p.u)
    if p.preview.shape[1] > len(shift):  # the input references move with the input
        shift = np.concatenate([shift, u - p.u])
    return Point(p.index, x, u, p.preview + shift, scale)


def feasibility_margin(qp: CondensedQP) -> float:
    """The largest ``t <= 1`` for which some ``du`` satisfies every row of ``qp`` with the slack
    ``t max(1, |bound|)`` on each finite side (an equality row exactly), by the LP
    ``max t`` solved with HiGHS (scipy's ``linprog``). Negative: no ``du`` satisfies the rows
    (it takes loosening every side by ``|t| max(1, |bound|)``); ``-inf`` when the equality rows
    are inconsistent or HiGHS does not finish (nothing is certified then)."""
    from scipy.optimize import linprog

    A = np.asarray(qp.A, dtype=float)
    l, u = np.asarray(qp.l, dtype=float), np.asarray(qp.u, dtype=float)
    m, n = A.shape
    if m == 0:
        return 1.0
    has_l, has_u = np.abs(l) < OSQP_INFTY, np.abs(u) < OSQP_INFTY
    equal = has_l & has_u & (l == u)
    lower, upper = has_l & ~equal, has_u & ~equal
    w_l = np.maximum(1.0, np.abs(l))[lower]
    w_u = np.maximum(1.0, np.abs(u))[upper]
    a_ub = np.vstack([np.hstack([-A[lower], w_l[:, None]]), np.hstack([A[upper], w_u[:, None]])])
    b_ub = np.concatenate([-l[lower], u[upper]])
    a_eq = np.hstack([A[equal], np.zeros((int(equal.sum()), 1))]) if equal.any() else None
    b_eq = l[equal] if equal.any() else None
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    found = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq,
                    bounds=[(None, None)] * n + [(None, 1.0)], method="highs")
    if found.status != 0:
        return -float("inf")
    return float(found.x[-1])
