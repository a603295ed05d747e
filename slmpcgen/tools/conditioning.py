"""Whether a model's condensed QP can be solved in float32: a warning before it is flashed.

The float32 build solves the condensed QP with single-precision arithmetic (unit roundoff
``u = 2^-24 = 6.0e-8``). The active-set solver factorizes the Hessian ``P`` by Cholesky, which
breaks down (or returns nothing accurate) once ``cond(P) u`` approaches 1, i.e. ``cond(P)``
near ``1/u = 1.7e7``. Measured at the simulation's initial state: cart-pole 1.06e6, SEA arm
9.9e5, VSA 2.2e5 (their float32 closed loops track like double), and vsa_chain3 2.6e7 (2e8 to
5e8 along its reference), whose float32 active-set step returns a solver error at 192 of the
first 200 steps. :data:`FLOAT_CONDITION_LIMIT` (1e7, 0.6 / u) lies between the two groups.
"""

from __future__ import annotations

import numpy as np

from slmpcgen.formulations.condensed import ReferenceController, steady_preview
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import ModelSpec

#: ``cond(P)`` at the initial state above which ``check`` and ``build`` warn about float32.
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


def conditioning_warning(spec: ModelSpec, model: NumericModel, real: str,
                         cond: float | None = None) -> str | None:
    """The warning of :func:`float32_warning` for a float build; for a double build,
    ``FILE: mpc.horizon: ...`` when ``cond(P)`` exceeds :data:`DOUBLE_CONDITION_LIMIT`."""
    if real == "float":
        return float32_warning(spec, model, cond)
    cond = initial_condition_number(spec, model) if cond is None else cond
    if not DOUBLE_CONDITION_LIMIT < cond < float("inf"):
        return None
    return (f"{spec.file}: mpc.horizon: the condensed QP's Hessian has the condition number "
            f"{cond:.2g} at the simulation's initial state, above {DOUBLE_CONDITION_LIMIT:.0e}: "
            "the active-set Cholesky is likely to break down (err_solver, the input held); "
            "an unstable plant over a long horizon does this: shorten the horizon, raise the "
            "input-rate weights, or rescale the inputs")


def float32_warning(spec: ModelSpec, model: NumericModel,
                    cond: float | None = None) -> str | None:
    """``FILE: codegen.precision: ...`` when the float32 build is unlikely to solve its QP
    (``cond``: the condition number when already computed)."""
    cond = initial_condition_number(spec, model) if cond is None else cond
    if not FLOAT_CONDITION_LIMIT < cond < float("inf"):  # inf: another warning says why
        return None
    return (f"{spec.file}: codegen.precision: float32: the condensed QP's Hessian has the "
            f"condition number {cond:.2g} at the simulation's initial state, above "
            f"{FLOAT_CONDITION_LIMIT:.0e} (about 1/u of float, u = 6e-8): the float solver's "
            "Cholesky is likely to break down (err_solver); build in double, or rescale the "
            "weights and inputs")
