"""``mpc.formulation: auto``: condensed or sparse, chosen from the condensed Hessian's condition
at the simulation's initial state.

The condensed QP is the faster one where it can be solved (VSA, N = 20: 27 us median against
~1 ms for the sparse interior-point method, whose iterations cost ``O(N (nx + nu)^3)`` each
and which needs 5-15 of them); it cannot be solved once ``cond(P)`` eats the precision's
digits, which an unstable plant over a long horizon does (``cond(P) ~ |lambda_max(A_d)|^{2N}``;
the double inverted pendulum at N = 100: 2.3e35). So ``auto`` picks sparse when ``cond(P)``
at the initial state exceeds :data:`DOUBLE_CONDITION_LIMIT`, and condensed otherwise, in both
precisions: the float32 build of the sparse path is not yet validated as the condensed one is,
so a float32 model between the float limit (1e7) and 1e10 stays condensed and ``check`` and
``build`` warn about it, as before. The size alone does not decide: on the
VSA the condensed path stays the faster at N = 80 (measured: 1.7 ms median against ~4 ms).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from slmpcgen.codegen.creal import Real
from slmpcgen.formulations.condensed import ReferenceController, steady_preview
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import FormulationKind, ModelSpec
from slmpcgen.model.symbolic import build_symbolic

#: ``cond(P)`` at the initial state above which ``check`` and ``build`` warn about float32
#: (see slmpcgen/tools/conditioning.py) and ``auto`` builds the float controller sparse.
FLOAT_CONDITION_LIMIT = 1e7
#: ... and about double: 1e10 leaves the double Cholesky 6 digits (u = 1.1e-16), the margin
#: issue 13 measured to be lost on unstable plants over long horizons (an inverted pendulum
#: pair at N = 40: 3e12; at N = 100: eigenvalues from -9e17 to 8e33, err_solver at every step).
DOUBLE_CONDITION_LIMIT = 1e10


def initial_condition_number(spec: ModelSpec, model: NumericModel) -> float:
    """``cond_2(P)`` of the condensed QP the reference builds at the simulation's initial state
    and input, with the references at the outputs there (the first QP of a closed loop);
    ``inf`` when it cannot be built there (a warning of its own says why)."""
    x0, u0 = initial_conditions(spec)
    controller = ReferenceController(spec, model=model)
    controller.reset(u0)
    try:
        preview = steady_preview(controller.layout, model, x0, u0)
        with np.errstate(all="ignore"):  # a model undefined there gives inf, silently
            *_, qp = controller.build_qp(x0, preview)
        p = np.asarray(qp.P, dtype=float)
        if not np.all(np.isfinite(p)):
            return float("inf")
        return float(np.linalg.cond(p))
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return float("inf")


@dataclass(frozen=True)
class FormulationChoice:
    """The formulation a build uses, and why: ``by`` is ``model file`` (``mpc.formulation`` or
    ``solver.backend`` wrote it) or ``auto``; ``condition`` is ``cond(P)`` at the initial state
    when ``auto`` computed it (``nan`` otherwise)."""

    kind: FormulationKind
    by: str
    condition: float
    limit: float

    def describe(self) -> str:
        """One line for ``check``."""
        if self.by != "auto":
            return f"{self.kind} (mpc.formulation or solver.backend of the model file)"
        above = self.condition > self.limit
        return (f"{self.kind} (auto: cond(P) of the condensed QP {self.condition:.2g} "
                f"{'above' if above else 'within'} {self.limit:.0e})")


@lru_cache(maxsize=64)
def choose(spec: ModelSpec, real: Real) -> FormulationChoice:
    """The formulation of ``spec`` built in ``real`` (cached: a spec is immutable; ``real``
    does not change the choice yet, see the module docstring)."""
    limit = DOUBLE_CONDITION_LIMIT
    if not spec.mpc.auto_formulation:
        return FormulationChoice(spec.mpc.formulation, "model file", float("nan"), limit)
    condition = initial_condition_number(spec, NumericModel(build_symbolic(spec)))
    sparse = limit < condition < float("inf")
    return FormulationChoice("sparse" if sparse else "condensed", "auto", condition, limit)


def resolve(spec: ModelSpec, real: Real | None = None) -> ModelSpec:
    """``spec`` with its ``auto`` formulation chosen (and the chosen kind's default backend);
    ``spec`` itself when the model file decided."""
    if not spec.mpc.auto_formulation:
        return spec
    from slmpcgen.backends.registry import default_backend  # backends import formulations

    chosen = choose(spec, spec.codegen.real if real is None else real)
    return replace(spec, mpc=replace(spec.mpc, formulation=chosen.kind, auto_formulation=False),
                   solver=replace(spec.solver, backend=default_backend(chosen.kind)))


def with_backend(spec: ModelSpec, backend: str | None,
                 kind: FormulationKind | None = None) -> ModelSpec:
    """``spec`` built with ``backend`` (``--backend``) solving the ``kind`` QP
    (``--formulation``; default: the model file's written ``mpc.formulation`` when the backend
    solves it, else the backend's first kind); ``spec`` itself when neither is given. The
    pair is the caller's to check (the spec and the CLI refuse a backend of the other kind)."""
    from slmpcgen.backends.registry import default_backend, kinds, serves  # they import us

    if backend is None:
        if kind is None:
            return spec
        backend = spec.solver.backend if serves(spec.solver.backend, kind) \
            else default_backend(kind)
    if kind is None:
        written = not spec.mpc.auto_formulation
        kind = spec.mpc.formulation if written and serves(backend, spec.mpc.formulation) \
            else kinds(backend)[0]
    return replace(spec, mpc=replace(spec.mpc, formulation=kind, auto_formulation=False),
                   solver=replace(spec.solver, backend=backend))
