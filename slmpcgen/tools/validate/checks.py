"""The stage checks: each compares one stage of the C (dynamics, linearization, discretization,
qp, solver) with the reference at given points, keeping the worst error over arrays and points
(:class:`_Worst`, the measure of error shared by every stage) and judging it against the stage's
tolerance into a :class:`StageCheck`; :func:`run_check` and :func:`run_all` draw the seeded
points and run them."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, TypeVar

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.backends.base import ConstraintAccess
from slmpcgen.backends.ipm import qp_scale, solve_stage_qp
from slmpcgen.backends.registry import backend_for
from slmpcgen.backends.riccati_ipm import TOLERANCE, ipm_settings
from slmpcgen.formulations.condensed import (
    OSQP_INFTY,
    discretize,
    linearize,
    output_weight_diagonal,
)
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.scaling import (
    input_row_scales,
    physical_increments,
    stage_scales,
    variable_scales,
)
from slmpcgen.formulations.sparse import stacked_rows, stage_objective
from slmpcgen.formulations.stages import CondensedQP, Discretization, StageQP
from slmpcgen.model.numeric import initial_conditions
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.validate import solvers
from slmpcgen.tools.validate.points import (
    DEFAULT_POINTS,
    DEFAULT_SEED,
    MAX_DRAWS_PER_POINT,
    MAX_PULLS,
    POINT_CLASSES,
    Point,
    feasibility_margin,
    pulled_point,
    sample_points,
)
from slmpcgen.tools.validate.subject import Subject
from slmpcgen.tools.validate.tolerance import (
    FEASIBILITY_MARGIN,
    FLOAT_UNIT_ROUNDOFF,
    STAGES,
    ValidationUsageError,
    stage_tolerances,
    tolerances,
)

LINEARIZATION_FIELDS = ("xdot", "A_c", "B_c", "K_c", "C_c", "D_c", "y_c", "G_c", "H_c", "g_c")
DISCRETIZATION_FIELDS = ("A_d", "B_d", "K_d")
QP_FIELDS = ("P", "q", "A", "l", "u")

#: Said of a C error on a certified-feasible QP where the reference solver of the same algorithm
#: fails the same way: the C is its algorithm, the QP is degenerate for it (e.g. an equality
#: constraint whose gradient vanishes at the point). Still a failure of the solver stage: the
#: controller does not solve there.
SAME_ALGORITHM_FAILS = "the same algorithm fails there too: the QP is degenerate for it"


#: Said when fewer solver-stage points than asked have a feasible QP: the model's QPs are
#: infeasible around its operating point (a failure: the controller cannot solve there).
TOO_FEW_FEASIBLE = "have a QP HiGHS certifies feasible"


@dataclass(frozen=True)
class StageCheck:
    """One stage checked at one class of points.

    ``max_abs`` is the largest absolute difference of any entry, ``max_rel`` the largest error
    as defined by :class:`_Worst` (the quantity judged against ``tolerance``);
    ``worst_point`` (the point's index, -1 when nothing was compared) and ``worst_entry`` (the
    array and entry, e.g. ``A_c[dpsi, psi]``) locate the largest ``max_rel``. ``problems`` lists
    what is wrong other than a number (a C stage that returned an error, a solver status or
    iteration count that differs); any problem fails the check. ``statuses`` holds the status of
    the C step per point (solver stage only). ``skipped`` says why nothing was checked (the
    solver stage of a backend without a reference solver here); a skipped check has not
    passed (``passed`` is False), but it has not failed either: :attr:`result` tells the three
    apart. ``drawn`` (solver stage) is how many seeded points were drawn to find the
    ``points`` whose QP HiGHS certifies feasible (0: the points given were taken as they are).
    """

    stage: str
    point_class: str
    points: int
    max_abs: float
    max_rel: float
    tolerance: float
    passed: bool
    worst_point: int
    worst_entry: str
    problems: tuple[str, ...] = ()
    statuses: tuple[str, ...] = ()
    skipped: str = ""
    drawn: int = 0
    pulled: int = 0
    #: Which set of runtime parameters the C and the reference had (0: the model file's;
    #: see :func:`~slmpcgen.tools.validate.report.parameter_sets`).
    parameters: int = 0

    def __post_init__(self) -> None:
        if self.skipped and self.passed:
            raise ValueError("a skipped check has not passed")

    @property
    def result(self) -> str:
        """``pass``, ``FAIL`` or ``skip`` (nothing checked: neither passed nor failed)."""
        return "skip" if self.skipped else "pass" if self.passed else "FAIL"

    @property
    def failed(self) -> bool:
        return not self.passed and not self.skipped

    @property
    def where(self) -> str:
        """``point 3, A_c[dpsi, psi]``, or ``-`` when nothing was compared."""
        if self.worst_point < 0:
            return "-"
        return f"point {self.worst_point}, {self.worst_entry}"


# --------------------------------------------------------------------------- comparisons


Labels = Callable[[tuple[int, ...]], str]
T = TypeVar("T")


def _labeller(*axes: Sequence[str]) -> Labels:
    def label(index: tuple[int, ...]) -> str:
        return ", ".join(axis[i] for axis, i in zip(axes, index))
    return label


def entry_labels(spec: ModelSpec, layout: QpLayout) -> dict[str, Labels]:
    """How entries are named: by state, input, output and constraint names; a QP variable as
    ``7 (du_2.F)``, a QP row as ``41 (dp@k+21)`` (the constraint or the input it bounds, and
    the predicted step)."""
    xs, us, ys = spec.states, spec.inputs, spec.output_names
    gs = tuple(c.name for c in spec.constraints)
    nu, ng, nb, ns = layout.nu, layout.ng, len(layout.bounded_inputs), layout.n_soft
    soft = tuple(gs[c] for c in layout.soft)
    variables = tuple(f"{i} (du_{i // nu}.{us[i % nu]})" if i < layout.n_du else
                      f"{i} (slack.{soft[i - layout.n_du]})" for i in range(layout.n_var))

    def row(r: int) -> str:
        if r < layout.n_g_rows:
            return f"{r} ({gs[r % ng]}@k+{r // ng + 1})"
        if r < layout.soft_rows:
            s = r - layout.n_g_rows
            return f"{r} ({us[layout.bounded_inputs[s % nb]]}@k+{s // nb})"
        if r < layout.slack_rows:
            s = r - layout.soft_rows
            return f"{r} ({soft[s % ns]} upper@k+{s // ns + 1})"
        return f"{r} (slack.{soft[r - layout.slack_rows]} >= 0)"

    rows = tuple(row(r) for r in range(layout.n_con))
    return {
        "xdot": _labeller(xs), "A_c": _labeller(xs, xs), "B_c": _labeller(xs, us),
        "K_c": _labeller(xs), "C_c": _labeller(ys, xs), "D_c": _labeller(ys, us),
        "y_c": _labeller(ys), "G_c": _labeller(gs, xs), "H_c": _labeller(gs, us),
        "g_c": _labeller(gs), "A_d": _labeller(xs, xs), "B_d": _labeller(xs, us),
        "K_d": _labeller(xs), "P": _labeller(variables, variables), "q": _labeller(variables),
        "A": _labeller(rows, variables), "A_product": _labeller(rows, variables),
        "l": _labeller(rows), "u": _labeller(rows),
        "u_k": _labeller(us),
        **stage_labels(spec, layout),
    }


def stage_labels(spec: ModelSpec, layout: QpLayout) -> dict[str, Labels]:
    """How the sparse formulation's stage data are named: ``z`` entries by state, then
    ``<input>(prev)``, then ``s(<constraint>)`` (the slacks of the soft ones); ``v`` entries
    by input, then ``e(<constraint>)``; a stage row by constraint, then ``<input> bound``,
    ``<constraint> upper`` and ``s(<constraint>) >= 0``; stages from 1."""
    soft = tuple(spec.constraints[c].name for c in layout.soft)
    us = (*spec.inputs, *(f"e({c})" for c in soft))
    zs = (*spec.states, *(f"{u}(prev)" for u in spec.inputs), *(f"s({c})" for c in soft))
    rows = (*(c.name for c in spec.constraints),
            *(f"{spec.inputs[b]} bound" for b in layout.bounded_inputs),
            *(f"{c} upper" for c in soft), *(f"s({c}) >= 0" for c in soft))
    stages = tuple(f"stage {i + 1}" for i in range(layout.horizon))
    return {"Az": _labeller(zs, zs), "Bz": _labeller(zs, us), "Bz_0": _labeller(zs, us),
            "R": _labeller(us, us), "R_0": _labeller(us, us), "bz": _labeller(zs),
            "z0": _labeller(zs), "Q": _labeller(zs, zs), "Q_N": _labeller(zs, zs),
            "q_stages": _labeller(stages, zs), "D": _labeller(rows, zs), "lo": _labeller(rows),
            "hi": _labeller(rows), "solution": _labeller(SOLUTION_MEASURES)}


#: What a float sparse build's solution is judged by (:func:`check_float_stage_solver`).
SOLUTION_MEASURES = ("objective gap", "dynamics residual", "row violation")


@dataclass
class _Worst:
    """The running maxima of one check, and what its error is.

    The error of an array is ``||c - r|| / ||r||`` (Frobenius norms; ``c`` the C's array, ``r``
    the reference's); a stage passes when its worst error over arrays and points is at most its
    tolerance (:data:`~slmpcgen.tools.validate.tolerance.TOLERANCES` gives each value's reason)
    and nothing else went wrong. Two refinements keep that meaningful:

    * an array computed as a difference is measured relative to the largest norm of it and of
      the terms it is the difference of, the size of what rounding acts on: the affine
      constants ``K_c, y_c, g_c = h - J_x x - J_u u`` (and ``K_d`` of ``A_d x + B_d u + K_d``),
      which cancel at an equilibrium or for a linear function (a linear constraint has
      ``g_c = 0`` exactly, and both sides round to a few 1e-17), ``q = Sy'Q y_free - Sy'Q r``
      (the references near the predicted outputs) and ``l, u = bounds - (g_free; u_prev)``
      (an active constraint). ``own_norms=True`` measures them against their own norms alone:
      stricter, and spurious wherever the terms cancel;
    * in ``l`` and ``u`` the infinite bounds (``+-1e30``, OSQP's infinity) must be equal
      exactly, and the norms are those of the finite bounds, so 1e30 cannot hide an error.

    The solver stage compares each entry of the first input relative to ``max(|u|, 1)``.

    An entry that is NaN in one array only counts as an infinite error; a C stage returning an
    error code, or a solver status or iteration count that differs, fails the check.
    """

    stage: str
    point_class: str
    tolerance: float
    labels: Mapping[str, Labels]
    points: int = 0
    max_abs: float = 0.0
    max_rel: float = 0.0
    worst_point: int = -1
    worst_entry: str = ""
    problems: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)

    def _record(self, point: int, worst_abs: float, rel: float, entry: str) -> None:
        self.max_abs = max(self.max_abs, worst_abs)
        if self.worst_point < 0 or rel > self.max_rel:
            self.max_rel, self.worst_point, self.worst_entry = rel, point, entry

    def _entry(self, name: str, flat: int, shape: tuple[int, ...]) -> str:
        index = tuple(int(i) for i in np.unravel_index(flat, shape))
        return f"{name}[{self.labels[name](index)}]"

    def array(self, point: int, name: str, ours: Any, expected: Any,
              terms: Sequence[Array] = (), infinite_bounds: bool = False) -> None:
        """Compare one array of the C (``ours``) with the reference's: ``||c - r||`` relative
        to the largest norm of ``r`` and ``terms``; with ``infinite_bounds``, entries at
        ``+-1e30`` must be equal and are left out of the norm."""
        c, e = np.asarray(ours, dtype=float), np.asarray(expected, dtype=float)
        if c.shape != e.shape:
            self.problems.append(f"point {point}: {name} has the shape {c.shape}, the "
                                 f"reference's {e.shape}")
            self._record(point, float("inf"), float("inf"), name)
            return
        if e.size == 0:
            return
        same = (c == e) | (np.isnan(c) & np.isnan(e))
        diff = np.where(same, 0.0, np.abs(c - e))
        diff = np.where(np.isnan(diff), np.inf, diff)
        counted = np.abs(e) < OSQP_INFTY if infinite_bounds else np.isfinite(e)
        scale = max(float(np.linalg.norm(np.where(counted, t, 0.0))) for t in (e, *terms))
        norm = float(np.linalg.norm(diff)) if np.all(np.isfinite(diff)) else float("inf")
        rel = 0.0 if norm == 0.0 else norm / max(scale, 1e-300)
        flat = int(np.argmax(diff))
        self._record(point, float(diff.reshape(-1)[flat]), rel,
                     self._entry(name, flat, e.shape))

    def entrywise(self, point: int, name: str, ours: Array, expected: Array,
                  width: Array) -> None:
        """Compare a vector entry by entry, each relative to its ``width``."""
        diff = np.abs(np.asarray(ours, dtype=float) - expected)
        diff = np.where(np.isnan(diff), np.inf, diff)
        rel = diff / width
        k = int(np.argmax(rel))
        self._record(point, float(np.max(diff)), float(rel[k]), self._entry(name, k, rel.shape))

    def c_call(self, point: Point, action: Callable[..., T], *args: Any) -> T | None:
        """``action(*args)`` on the C; an error code returned is a problem (``None`` returned)."""
        try:
            return action(*args)
        except RuntimeError as exc:
            self.problems.append(f"point {point.index}: {exc}")
            self._record(point.index, float("inf"), float("inf"), "C error")
            return None

    def reference_call(self, point: Point, action: Callable[..., T], *args: Any) -> T | None:
        """``action(*args)`` on the reference; a singular mass matrix is a problem."""
        try:
            return action(*args)
        except np.linalg.LinAlgError:
            self.problems.append(f"point {point.index}: the reference cannot evaluate the "
                                 "model there (singular mass matrix)")
            return None

    def result(self) -> StageCheck:
        passed = self.max_rel <= self.tolerance and not self.problems
        return StageCheck(self.stage, self.point_class, self.points, self.max_abs,
                          self.max_rel, self.tolerance, passed, self.worst_point,
                          self.worst_entry, tuple(self.problems), tuple(self.statuses))


def _start(subject: Subject, stage: str, tolerance: float | None, point_class: str) -> _Worst:
    value = stage_tolerances(subject.real)[stage].value if tolerance is None else tolerance
    return _Worst(stage, point_class, value, entry_labels(subject.spec, subject.layout))


# --------------------------------------------------------------------------- the checks


def check_dynamics(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
                   point_class: str = "given") -> StageCheck:
    """``<name>_dynamics`` against the reference ``F(x, u)``."""
    worst = _start(subject, "dynamics", tolerance, point_class)
    for p in points:
        expected = worst.reference_call(p, subject.model.dynamics, p.x, p.u)
        ours = worst.c_call(p, subject.c.dynamics, p.x, p.u)
        if expected is not None and ours is not None:
            worst.points += 1
            worst.array(p.index, "xdot", ours, expected)
    return worst.result()


def _affine_terms(name: str, ref: Any, x: Array, u: Array) -> tuple[Array, ...]:
    """``h, J_x x, J_u u`` of the affine constant ``name`` (``K_c``, ``y_c``, ``g_c``, ``K_d``)
    of the reference's ``ref`` at ``(x, u)``."""
    jx, ju, c = {"K_c": ("A_c", "B_c", "K_c"), "y_c": ("C_c", "D_c", "y_c"),
                 "g_c": ("G_c", "H_c", "g_c"), "K_d": ("A_d", "B_d", "K_d")}[name]
    tx, tu = getattr(ref, jx) @ x, getattr(ref, ju) @ u
    return tx + tu + getattr(ref, c), tx, tu


def check_linearization(subject: Subject, points: Sequence[Point],
                        tolerance: float | None = None, point_class: str = "given",
                        own_norms: bool = False) -> StageCheck:
    """``<name>_linearize`` at ``(x, u)`` against :func:`~slmpcgen.formulations.condensed.linearize`
    (the affine constants relative to their terms too unless ``own_norms``)."""
    worst = _start(subject, "linearization", tolerance, point_class)
    for p in points:
        expected = worst.reference_call(p, linearize, subject.model, p.x, p.u)
        ours = worst.c_call(p, subject.c.linearize, p.x, p.u)
        if expected is None or ours is None:
            continue
        worst.points += 1
        for name in LINEARIZATION_FIELDS:
            terms = () if own_norms or name not in ("K_c", "y_c", "g_c") else \
                _affine_terms(name, expected, p.x, p.u)
            worst.array(p.index, name, getattr(ours, name), getattr(expected, name), terms)
    return worst.result()


def check_discretization(subject: Subject, points: Sequence[Point],
                         tolerance: float | None = None, point_class: str = "given",
                         own_norms: bool = False) -> StageCheck:
    """``<name>_discretize`` of the C linearization at ``(x, u)`` against
    :func:`~slmpcgen.formulations.condensed.discretize` of the reference's."""
    worst = _start(subject, "discretization", tolerance, point_class)
    ts = subject.spec.mpc.sample_time

    def reference_of(p: Point) -> Discretization:
        return discretize(linearize(subject.model, p.x, p.u), ts)

    def ours_of(p: Point) -> Discretization:
        subject.c.linearize(p.x, p.u)
        return subject.c.discretize()

    for p in points:
        expected = worst.reference_call(p, reference_of, p)
        ours = worst.c_call(p, ours_of, p)
        if expected is None or ours is None:
            continue
        worst.points += 1
        for name in DISCRETIZATION_FIELDS:
            terms = () if own_norms or name != "K_d" else \
                _affine_terms(name, expected, p.x, p.u)
            worst.array(p.index, name, getattr(ours, name), getattr(expected, name), terms)
    return worst.result()


def _c_qp(subject: Subject, p: Point) -> CondensedQP:
    """The C's QP at the point: linearize, discretize and condense, as the step does, with A
    read from the C (:meth:`~slmpcgen.native.loader.GeneratedController.constraint_matrix`).
    When reading A runs the C's solve (``CSC_AFTER_SOLVE``: ``osqp``), the backend's reference
    solver (:func:`~slmpcgen.tools.validate.solvers.reference_solver`) follows the same QP."""
    subject.c.linearize(p.x, p.u)
    subject.c.discretize()
    qp = subject.c.condense(p.x, p.preview, subject.p_mask, subject.a_mask)
    if subject.c.constraint_access is ConstraintAccess.CSC_AFTER_SOLVE \
            and subject.real == "double" \
            and all(np.all(np.isfinite(getattr(qp, k))) for k in QP_FIELDS):
        follower = solvers.reference_solver(subject)
        if follower is not None:
            follower.follow(qp)
    return qp


def _qp_terms(subject: Subject, p: Point) -> tuple[CondensedQP, dict[str, tuple[Array, ...]]]:
    """The reference's QP at the point and the terms ``q``, ``l`` and ``u`` are differences of:
    ``q = Sy' Q y_free - Sy' Q r``, ``l = lower - (g_free; u_prev)``, ``u = upper - (...)``."""
    layout = subject.layout
    subject.reference.reset(p.u)
    _, _, pred, qp = subject.reference.build_qp(p.x, p.preview)
    if pred is None or not isinstance(qp, CondensedQP):  # a condensed build's reference
        raise TypeError(f"{subject.spec.name}: the condensed qp stage of a stage-wise QP")
    weights = output_weight_diagonal(layout)
    references = p.preview[:, :layout.ny].reshape(-1)
    bounded = list(layout.bounded_inputs)
    soft_free = [pred.g_free[i * layout.ng + c] for i in range(layout.horizon)
                 for c in layout.soft]
    taken = np.concatenate([pred.g_free, np.tile(p.u[bounded], layout.horizon), soft_free,
                            np.zeros(layout.n_soft)])
    slack_zeros = np.zeros(layout.n_soft)
    tracking = pred.Sy.T @ (weights * pred.y_free)
    wanted = pred.Sy.T @ (weights * references)
    if layout.input_weights is not None:  # + C'W u_prev - C'W u_ref
        n, nu = layout.horizon, layout.nu
        cumulative = np.kron(np.tril(np.ones((n, n))), np.eye(nu))
        w = np.tile(np.asarray(layout.input_weights, dtype=float), n)
        tracking = tracking + cumulative.T @ (w * np.tile(p.u, n))
        wanted = wanted + cumulative.T @ (w * p.preview[:, layout.ny:].reshape(-1))
    if layout.input_scales is not None:  # the QP in scaled units (formulations/scaling.py)
        s = variable_scales(layout)[: layout.n_du]
        tracking, wanted = s * tracking, s * wanted
        rows = np.ones(len(taken))
        rows[layout.n_g_rows:layout.n_g_rows + layout.n_u_rows] = input_row_scales(layout)
        taken = taken / rows
    return qp, {
        "q": (np.concatenate([tracking, layout.soft_linear]),
              np.concatenate([wanted, slack_zeros])),
        "l": (qp.l + taken, taken), "u": (qp.u + taken, taken),
    }


def _c_stage_qp(subject: Subject, p: Point) -> StageQP:
    """The C's stage-wise QP at the point: linearize, discretize and condense, as the step
    does (the sparse formulation)."""
    subject.c.linearize(p.x, p.u)
    subject.c.discretize()
    return subject.c.stage_qp(p.x, p.preview, np.asarray(subject.layout.input_rate_weights))


def _stage_fields(qp: StageQP) -> dict[str, Array]:
    """The arrays of a stage-wise QP the C stores once (one stage; with soft constraints
    stage 0's ``Bz`` and ``R`` of its own), and the gradients; the absent bounds at +-1e30 as
    the C holds them."""
    return {"Az": qp.A[0], "Bz": qp.B[-1], "Bz_0": qp.B[0], "R": qp.R[-1], "R_0": qp.R[0],
            "bz": qp.b[0], "z0": qp.z0, "Q": qp.Q[1], "Q_N": qp.Q[-1], "q_stages": qp.q[1:],
            "D": qp.D[1], "lo": np.clip(qp.lo[1], -OSQP_INFTY, OSQP_INFTY),
            "hi": np.clip(qp.hi[1], -OSQP_INFTY, OSQP_INFTY)}


def _stage_bounds(layout: QpLayout) -> tuple[Array, Array]:
    """The bounds of one stage's rows as the model file writes them (``lower - g_c`` and
    ``upper - g_c`` are their rows' bounds): the constraints (a soft one's upper side moved to
    a row of its own), the bounded inputs, the soft upper sides and ``s >= 0``."""
    bounded = list(layout.bounded_inputs)
    soft = list(layout.soft)
    g_upper = np.array(layout.g_upper, dtype=float)
    g_upper[soft] = np.inf
    lo = np.concatenate([layout.g_lower, np.asarray(layout.u_lower)[bounded],
                         np.full(len(soft), -np.inf), np.zeros(len(soft))])
    hi = np.concatenate([g_upper, np.asarray(layout.u_upper)[bounded],
                         np.asarray(layout.g_upper, dtype=float)[soft], np.full(len(soft), np.inf)])
    return lo, hi


def check_stage_qp(subject: Subject, points: Sequence[Point], tolerance: float | None,
                   point_class: str) -> StageCheck:
    """The sparse formulation's qp stage: the C's stage data after linearize, discretize and
    condense against the numpy stage-wise QP (:func:`slmpcgen.formulations.sparse.stage_qp`)
    at the point; the bounds at +-1e30 must be equal exactly. The differences are measured
    against their terms, as for the condensed QP: ``bz = [K_d; 0]`` against ``Az z_0`` (``K_d``
    cancels ``A_d x + B_d u`` at an equilibrium) and the rows' bounds ``lower - g_c`` against
    the bounds and ``g_c``."""
    worst = _start(subject, "qp", tolerance, point_class)
    stage_lo, stage_hi = _stage_bounds(subject.layout)
    for p in points:
        def reference(p: Point = p) -> StageQP:
            subject.sparse_reference.reset(p.u)
            return subject.sparse_reference.build_qp(p.x, p.preview)[2]
        expected = worst.reference_call(p, reference)
        ours = worst.c_call(p, _c_stage_qp, subject, p)
        if expected is None or ours is None:
            continue
        worst.points += 1
        found, wanted = _stage_fields(ours), _stage_fields(expected)
        terms: dict[str, tuple[Array, ...]] = {"bz": (expected.A[0] @ expected.z0,)}
        for side, bounds in (("lo", stage_lo), ("hi", stage_hi)):
            raw = np.clip(bounds, -OSQP_INFTY, OSQP_INFTY)
            terms[side] = (raw, np.where(np.abs(raw) < OSQP_INFTY, raw - wanted[side], 0.0))
        for name, target in wanted.items():
            worst.array(p.index, name, found[name], target, terms.get(name, ()),
                        infinite_bounds=name in ("lo", "hi"))
    return worst.result()


def check_qp(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
             point_class: str = "given", own_norms: bool = False) -> StageCheck:
    """``<name>_condense`` after linearize and discretize at ``(x, u)`` with the point's
    references, against the reference's QP (infinite bounds compared as ``+-1e30``); ``q``,
    ``l`` and ``u`` relative to their terms too unless ``own_norms``.

    ``A`` is the C's own constraint matrix, never rebuilt in Python: for ``active_set`` the
    rows its solver's operator gives (``<name>_qp_a_row``), and also ``A_product``, the
    columns of its ``A x`` (``<name>_qp_a_product``) on the unit vectors; for ``osqp`` the CSC
    values ``A_x`` that ``<name>_solve`` hands to OSQP."""
    if subject.sparse:
        return check_stage_qp(subject, points, tolerance, point_class)
    worst = _start(subject, "qp", tolerance, point_class)
    for p in points:
        found = worst.reference_call(p, _qp_terms, subject, p)
        ours = worst.c_call(p, _c_qp, subject, p)
        if found is None or ours is None:
            continue
        expected, terms = found
        worst.points += 1
        for name in QP_FIELDS:
            target = np.clip(getattr(expected, name), -OSQP_INFTY, OSQP_INFTY)
            worst.array(p.index, name, getattr(ours, name), target,
                        () if own_norms else terms.get(name, ()),
                        infinite_bounds=name in ("l", "u"))
        if subject.c.constraint_access is ConstraintAccess.OPERATOR:
            # the solver's other use of its operator, A x, on the unit vectors
            worst.array(p.index, "A_product", subject.c.constraint_product_matrix(),
                        expected.A)
    return worst.result()


def check_solver(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
                 point_class: str = "given", count: int | None = None) -> StageCheck:
    """``<name>_step`` from ``u_prev = u`` against the same QP solved by a reference solver
    that runs the same algorithm as the generated one.

    For the ``osqp`` backend that is the mirror, an OSQP Python solver set up exactly like the
    generated one (same structure, seed data and settings,
    :func:`~slmpcgen.backends.osqp.seeded_solver`); for ``active_set`` the numpy twin of the C
    solver (:func:`~slmpcgen.backends.qp_dense.solve_qp_dual`, cold-started as after
    ``<name>_init``).
    Either is given the QP the C step solves (``<name>_condense`` after linearize and
    discretize, the code path of the step), so both must report the same status (OSQP also
    after the same number of iterations; the active set may take a few more or fewer on
    degenerate QPs, see the code), and the first inputs ``clip(u + du_0)`` agree to
    ``tolerance`` relative to ``max(|u|, 1)``. When both fail (an infeasible QP) the C discards
    the iterate and keeps the previous input, so the iterations are not compared (the
    active-set C and its twin may declare infeasibility a few iterations apart: measured on the
    two-link arm). The qp stage ties the QP to the reference's.

    Why not the reference's QP, or an independent solver: an independently started OSQP would
    only show that ADMM stopped at eps 1e-5 on an ill-conditioned QP (a few 1e-3 apart). The
    reference's QP differs from the C's by rounding (~1e-14), which hundreds of ADMM iterations
    amplify, and both OSQPs carry the step size (rho) they adapted over to the next QP, so the
    gap grows along the sequence: measured on the two-link arm, 1e-10 at the first point,
    1e-5 at the 12th and different iteration counts by the 47th. Given the C's QP, the two agree
    bitwise (measured: 50 successive QPs of every example, at both classes of points).

    Both OSQPs start each point from zero iterates and keep their adapted rho. The C solver is
    one static object per compiled library, so there is one mirror per library
    (:func:`~slmpcgen.tools.validate.solvers.mirror`), given every QP validate solves with that
    library, in order. A C step run outside validate (a closed loop, say) moves the C solver on
    without its mirror: validate a library before using it for anything else. A backend
    without a reference solver here is skipped, with the reason (not a pass).

    Only points whose QP (the C's, :func:`_c_qp`) HiGHS certifies feasible
    (:func:`~slmpcgen.tools.validate.points.feasibility_margin` at least
    :data:`~slmpcgen.tools.validate.tolerance.FEASIBILITY_MARGIN`) are compared, so that an
    ``err_*`` status of the C step on one of them fails the check: at ``box`` points many QPs
    are infeasible (measured at seed 0, 20 per class: sea_arm 20 box and 3 near points, the VSA
    11 box, vsa_chain3 5 box, cart-pole none). A point whose QP is not certified is pulled
    halfway towards ``(x0, u0)`` (its references moving with the outputs) up to
    :data:`~slmpcgen.tools.validate.points.MAX_PULLS` times, then left out. ``count`` is how
    many such points to find among ``points``, taken in order (default: all of them, a
    shortfall failing the check, saying so); :func:`run_check` gives the class's seeded stream,
    :data:`~slmpcgen.tools.validate.points.MAX_DRAWS_PER_POINT` ``* count`` draws. The report
    line gives how many were drawn and pulled.

    A float build (``real == "float"``) is compared with the exact solution of the C's float
    QP (read back, so exact in double) by the numpy twin in double, cold-started. Statuses: the
    C must not return ``err_*`` (the QP is feasible, by a margin well above float's resolution);
    the active set must return ``solved`` where the twin solves (an exact method: float only
    rounds), OSQP may end at ``warn_not_solved`` (its eps 1e-5 is near float's resolution:
    measured, most cart-pole steps). Iterations are not compared (rounding decides the ties of
    degenerate QPs). The first input is judged in units of ``u cond(P) max(|u_k|, 1)``
    (:data:`~slmpcgen.tools.validate.tolerance.TOLERANCES_FLOAT` gives why).
    """
    if subject.sparse:
        return check_stage_solver(subject, points, tolerance, point_class, count)
    worst = _start(subject, "solver", tolerance, point_class)
    backend = backend_for(subject.c.backend, "condensed")
    own = solvers.reference_solver(subject)
    if subject.c.formulation.iterates and subject.spec.mpc.sqp_iterations > 1:
        return StageCheck("solver", point_class, 0, 0.0, 0.0, worst.tolerance, False, -1, "",
                          skipped="mode sqp: a step solves up to "
                          f"{subject.spec.mpc.sqp_iterations} QPs, this stage compares one "
                          "(tests/test_sqp.py checks every iteration against the reference)")
    if own is None:
        return StageCheck("solver", point_class, 0, 0.0, 0.0, worst.tolerance, False, -1, "",
                          skipped=f"the {backend.name!r} backend has no reference solver")
    reference = (partial(solvers.float_solve, subject) if subject.real == "float"
                 else own.solve)
    wanted_count = len(points) if count is None else count
    margin = FEASIBILITY_MARGIN[subject.real]
    layout = subject.layout
    u_lower, u_upper = np.asarray(layout.u_lower), np.asarray(layout.u_upper)
    draws = _Draws()

    def finite(qp: CondensedQP) -> bool:
        return all(np.all(np.isfinite(getattr(qp, k))) for k in QP_FIELDS)

    for p, qp in _certified(subject, points, worst, wanted_count, draws, _c_qp, finite,
                            feasibility_margin):
        worst.c_call(p, subject.c.reset, p.u)
        found = reference(qp)
        said, wanted, iterations, du = found.said, found.status, found.iterations, found.du
        ours = subject.c.step(p.x, p.preview)
        worst.points += 1
        worst.statuses.append(ours.status)
        if subject.real == "float" and backend.float_may_stop_early and wanted == "solved":
            wanted = ours.status if ours.status == "warn_not_solved" else wanted  # see below
        if ours.status.startswith("err"):
            same = (f": {SAME_ALGORITHM_FAILS}" if wanted == ours.status else "")
            worst.problems.append(f"point {p.index}: the C step returned {ours.status} on a QP "
                                  f"HiGHS certifies feasible ({said}{same})")
        elif ours.status != wanted:
            worst.problems.append(f"point {p.index}: the C step returned {ours.status}, "
                                  f"{said} ({wanted})")
        # OSQP's mirror follows the C bitwise, so its iteration count must agree. The active-set
        # twin may differ on degenerate QPs (dependent active rows at a zero multiplier: which
        # one is kept is a tie that the summation order decides; found by the property tests,
        # 1-3 iterations apart with the inputs equal to 3e-14), so there the inputs decide; in
        # float rounding decides more ties, so iterations are not compared.
        exact = backend.exact_iterations and subject.real == "double"
        if exact and ours.iterations != iterations and not ours.status == wanted == "err_solver":
            worst.problems.append(f"point {p.index}: {ours.iterations} iterations in C, "
                                  f"{iterations} in {said.split(':')[0]}")
        if wanted == "err_solver" or du is None:
            expected = np.clip(p.u, u_lower, u_upper)  # nothing usable: the previous input
        else:
            # the QP's solution is in scaled units with mpc.scaling
            expected = np.clip(p.u + physical_increments(layout, du)[: layout.nu], u_lower,
                               u_upper)
        width = np.maximum(np.abs(expected), 1.0)
        if subject.real == "float":  # in units of u cond(P) (TOLERANCES_FLOAT["solver"])
            width = width * FLOAT_UNIT_ROUNDOFF * float(np.linalg.cond(qp.P))
        worst.entrywise(p.index, "u_k", ours.u, expected, width)
    return draws.result(worst, wanted_count, margin)


@dataclass
class _Draws:
    """How many seeded points a solver stage drew, and how many it pulled towards (x0, u0)."""

    drawn: int = 0
    pulled: int = 0

    def result(self, worst: _Worst, wanted: int, margin: float) -> StageCheck:
        """The check, failed by a shortfall of certified points."""
        if worst.points < wanted:
            worst.problems.append(f"only {worst.points} of the {self.drawn} points drawn "
                                  f"{TOO_FEW_FEASIBLE} (margin {margin:g}), {wanted} wanted")
        return replace(worst.result(), drawn=self.drawn, pulled=self.pulled)


Q = TypeVar("Q")


def _certified(subject: Subject, points: Sequence[Point], worst: _Worst, wanted: int,
               draws: _Draws, read: Callable[[Subject, Point], Q], finite: Callable[[Q], bool],
               margin_of: Callable[[Q], float]) -> Iterator[tuple[Point, Q]]:
    """The solver stage's points, in order, with the C's QP there (``read``), until ``wanted``
    were compared: each drawn point, pulled halfway towards ``(x0, u0)`` (its references
    moving with the outputs) up to ``MAX_PULLS`` times until HiGHS certifies its QP feasible
    by the margin (``margin_of``), else left out; a C error or a non-finite QP is a problem."""
    margin = FEASIBILITY_MARGIN[subject.real]
    x0, u0 = initial_conditions(subject.spec)
    for drawn_point in points:
        if worst.points >= wanted:
            return
        draws.drawn += 1
        for halvings in range(MAX_PULLS + 1):
            p = pulled_point(subject.model, drawn_point, x0, u0, 0.5**halvings)
            before = len(worst.problems)
            qp = worst.c_call(p, read, subject, p)
            if qp is None or len(worst.problems) > before:
                break
            if not finite(qp):
                worst.problems.append(f"point {p.index}: the C's QP is not finite there")
                break
            if margin_of(qp) >= margin:
                draws.pulled += halvings > 0
                yield p, qp
                break


def check_stage_solver(subject: Subject, points: Sequence[Point], tolerance: float | None,
                       point_class: str, count: int | None) -> StageCheck:
    """The sparse formulation's solver stage: ``<name>_step`` from ``u_prev = u`` against the
    backend's reference solver (the numpy twin of the interior-point method, or for ``osqp``
    OSQP's Python solver set up as the generated one) given the C's own stage-wise QP (read
    back after linearize, discretize and condense), at points whose QP HiGHS certifies
    feasible (the dynamics as equality rows,
    :func:`~slmpcgen.tools.validate.points.feasibility_margin`), pulled towards ``(x0, u0)``
    as for the condensed QP. In double both run the same operations, so the statuses and the
    iteration counts must be equal and the first inputs agree to the tolerance relative to
    ``max(|u|, 1)``. A float build with backend ``ipm`` is judged by its whole solution
    (:func:`check_float_stage_solver`); one with ``osqp`` is not validated yet."""
    worst = _start(subject, "solver", tolerance, point_class)
    if subject.real == "float":
        if subject.c.backend == "ipm":
            return check_float_stage_solver(subject, points, worst, point_class, count)
        return StageCheck("solver", point_class, 0, 0.0, 0.0, worst.tolerance, False, -1, "",
                          skipped=f"the sparse formulation's float32 build with backend "
                          f"{subject.c.backend!r} is not validated yet (docs/sparse.md)")
    twin = solvers.stage_reference_solver(subject)
    if twin is None:
        return StageCheck("solver", point_class, 0, 0.0, 0.0, worst.tolerance, False, -1, "",
                          skipped=f"the {subject.c.backend!r} backend has no reference solver")
    wanted_count = len(points) if count is None else count
    layout = subject.layout
    u_lower, u_upper = np.asarray(layout.u_lower), np.asarray(layout.u_upper)
    draws = _Draws()
    for p, qp in _certified_stage_qps(subject, points, worst, wanted_count, draws):
        found = twin.solve_stage(qp)
        ours = subject.c.step(p.x, p.preview)
        worst.points += 1
        worst.statuses.append(ours.status)
        if ours.status.startswith("err"):
            same = (f": {SAME_ALGORITHM_FAILS}" if found.status == ours.status else "")
            worst.problems.append(f"point {p.index}: the C step returned {ours.status} on a QP "
                                  f"HiGHS certifies feasible ({found.said}{same})")
        elif ours.status != found.status:
            worst.problems.append(f"point {p.index}: the C step returned {ours.status}, "
                                  f"{found.said} ({found.status})")
        if ours.iterations != found.iterations:
            worst.problems.append(f"point {p.index}: {ours.iterations} iterations in C, "
                                  f"{found.iterations} in {found.said.split(':')[0]}")
        if found.status == "err_solver" or found.du is None:
            expected = np.clip(p.u, u_lower, u_upper)
        else:
            _, su = stage_scales(layout)  # the QP's v_hat = v / s_u with mpc.scaling
            expected = np.clip(p.u + su * found.du[: layout.nu], u_lower, u_upper)
        worst.entrywise(p.index, "u_k", ours.u, expected, np.maximum(np.abs(expected), 1.0))
    return draws.result(worst, wanted_count, FEASIBILITY_MARGIN[subject.real])


def _finite_stage_qp(qp: StageQP) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in (qp.A, qp.B, qp.b, qp.Q, qp.q, qp.D))


def _certified_stage_qps(subject: Subject, points: Sequence[Point], worst: _Worst,
                         wanted: int, draws: _Draws) -> Iterator[tuple[Point, StageQP]]:
    """:func:`_certified` for the stage-wise QP (the C's own, finite, HiGHS-feasible by
    :func:`stage_feasibility_margin`), the C reset to ``u_prev = u`` before each is yielded."""
    for p, qp in _certified(subject, points, worst, wanted, draws, _c_stage_qp,
                            _finite_stage_qp, stage_feasibility_margin):
        worst.c_call(p, subject.c.reset, p.u)
        yield p, qp


def solution_measures(qp: StageQP, v: Array, z: Array, best: float) -> Array:
    """How far ``(v, z)`` is from solving ``qp`` whose optimum is ``best``, in double: the
    objective's excess over the optimum (signed: below it only by infeasibility), the largest
    dynamics residual ``|z_{i+1} - A z_i - B v_i - b|`` and the largest row violation."""
    dynamics = max(float(np.max(np.abs(z[i + 1] - qp.A[i] @ z[i] - qp.B[i] @ v[i] - qp.b[i])))
                   for i in range(v.shape[0]))
    values = np.einsum("imz,iz->im", qp.D[1:], z[1:])
    violation = float(np.max(np.maximum(qp.lo[1:] - values, values - qp.hi[1:]), initial=0.0))
    return np.array([stage_objective(qp, v, z) - best, dynamics, max(violation, 0.0)])


def check_float_stage_solver(subject: Subject, points: Sequence[Point], worst: _Worst,
                             point_class: str, count: int | None) -> StageCheck:
    """The float32 sparse build's solver stage (backend ``ipm``): ``<name>_step`` from
    ``u_prev = u`` at the points of :func:`check_stage_solver` (HiGHS-certified feasible at the
    float margin), against the numpy twin in double on the C's own float QP read back (float
    values are exact in double). The C must return a usable status (solved, or at the bound
    within its loose test) where the twin solves; its whole solution, the increments and the
    stages it keeps (``<name>_stage_solution``), is then judged as a solution of that QP in
    double by :func:`solution_measures`, each measure in units of the float method's stopping
    bound ``TOLERANCE["float"] * scale`` (its residuals and gap stop there), the objective's
    excess in ``TOLERANCE["float"] * max(scale, |optimum|)``: float's rounding of an objective
    thousands of times the scale is above the first unit by itself (measured on the double
    pendulum's far points: optima 1.7e3 to 8.7e4 at scale 5 to 13, the C's objective within
    1.8e-6 of them, as often below as above: 2.5e3 of the scale's units, 0.15 of these). The
    first inputs are not compared: where the QP is flat that bound leaves them free (measured:
    up to 0.03 of ``max(|u|, 1)`` on the VSA at an objective within 3e-6 of the scale)."""
    settings = ipm_settings("double")
    wanted_count = len(points) if count is None else count
    draws = _Draws()
    for p, qp in _certified_stage_qps(subject, points, worst, wanted_count, draws):
        found = solve_stage_qp(qp, settings)
        ours = subject.c.step(p.x, p.preview)
        worst.points += 1
        worst.statuses.append(ours.status)
        if found.status != "solved":
            worst.problems.append(f"point {p.index}: the numpy twin in double did not solve "
                                  f"the C's float QP ({found.status})")
            continue
        if ours.status.startswith("err"):
            worst.problems.append(f"point {p.index}: the C step returned {ours.status} on a QP "
                                  "HiGHS certifies feasible (the numpy twin in double solves "
                                  "it)")
            continue
        v, z = subject.c.stage_solution()
        best = stage_objective(qp, found.v, found.z)
        scale = qp_scale(qp)
        units = TOLERANCE["float"] * np.array([max(scale, abs(best)), scale, scale])
        measures = solution_measures(qp, v, z, best)
        worst.entrywise(p.index, "solution", np.abs(measures) / units, np.zeros(3), np.ones(3))
    return draws.result(worst, wanted_count, FEASIBILITY_MARGIN[subject.real])


def stage_feasibility_margin(qp: StageQP) -> float:
    """:func:`~slmpcgen.tools.validate.points.feasibility_margin` of the stage-wise QP's rows,
    its dynamics as equality rows (the LP in the increments and the stages)."""
    A, low, up = stacked_rows(qp)
    return feasibility_margin(CondensedQP(P=np.zeros((0, 0)), q=np.zeros(A.shape[1]), A=A,
                                          l=low, u=up))


#: The check of each stage.
CHECKS: Mapping[str, Callable[[Subject, Sequence[Point], float | None, str], StageCheck]] = {
    "dynamics": check_dynamics,
    "linearization": check_linearization,
    "discretization": check_discretization,
    "qp": check_qp,
    "solver": check_solver,
}


def run_check(subject: Subject, stage: str, point_class: str, count: int = DEFAULT_POINTS,
              seed: int = DEFAULT_SEED, tolerance: float | None = None) -> StageCheck:
    """One stage at ``count`` seeded points of one class (what one pytest item runs)."""
    if stage not in CHECKS:
        raise ValidationUsageError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")
    if stage == "solver":
        # feasible QPs only: up to MAX_DRAWS_PER_POINT * count seeded points, in order
        drawn = sample_points(subject.spec, subject.model, MAX_DRAWS_PER_POINT * count, seed,
                              point_class)
        return check_solver(subject, drawn, tolerance, point_class, count)
    points = sample_points(subject.spec, subject.model, count, seed, point_class)
    return CHECKS[stage](subject, points, tolerance, point_class)


#: Wraps an iteration over indices (a progress bar), returning the same indices.
Progress = Callable[[Iterable[int]], Iterator[int]]


def run_all(subject: Subject, count: int = DEFAULT_POINTS, seed: int = DEFAULT_SEED,
            tol: Mapping[str, float] | None = None,
            progress: Progress | None = None) -> tuple[StageCheck, ...]:
    """Every stage at both classes of points, in pipeline order (``progress`` sees one index
    per check)."""
    values = {**tolerances(real=subject.real), **(tol or {})}
    plan = [(stage, point_class) for stage in STAGES for point_class in POINT_CLASSES]
    order: Iterable[int] = range(len(plan)) if progress is None else progress(range(len(plan)))
    return tuple(run_check(subject, plan[i][0], plan[i][1], count, seed, values[plan[i][0]])
                 for i in order)
