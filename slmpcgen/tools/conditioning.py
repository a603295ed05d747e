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

from slmpcgen.formulations.choice import (
    DOUBLE_CONDITION_LIMIT,
    FLOAT_CONDITION_LIMIT,
    initial_condition_number,
)
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec

__all__ = ["DOUBLE_CONDITION_LIMIT", "FLOAT_CONDITION_LIMIT", "conditioning_warning",
           "float32_warning", "initial_condition_number"]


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
