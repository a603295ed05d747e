"""The default tolerance of each stage and why it is that value, for a double and a float build,
the other constants that depend on the generated floating type, ``--tol STAGE=VALUE`` parsing
and the error a bad validation request raises."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from slmpcgen.codegen.creal import Real
from slmpcgen.errors import SlmpcgenError

STAGES: tuple[str, ...] = ("dynamics", "linearization", "discretization", "qp", "solver")


class ValidationUsageError(SlmpcgenError):
    """A bad validation request: unknown stage, bad tolerance, no points, not a folder."""


@dataclass(frozen=True)
class Tolerance:
    """The default tolerance of one stage and why it is that value."""

    stage: str
    value: float
    reason: str


#: Default tolerance of each stage (``--tol STAGE=VALUE`` overrides it) and its reason.
TOLERANCES: Mapping[str, Tolerance] = {t.stage: t for t in (
    Tolerance("dynamics", 1e-12,
              "the same sympy expressions evaluated in another order (CSE) and one LU of the "
              "mass matrix instead of LAPACK's: a few ulps relative to the array norm"),
    Tolerance("linearization", 1e-12,
              "the Jacobians are model functions too: the same expressions and LU in another "
              "order"),
    Tolerance("discretization", 1e-11,
              "expm by Pade 13 and squarings in C against scipy's Al-Mohy-Higham, both backward "
              "stable; the examples' augmented matrices are well conditioned (kappa < 2e3, "
              "measured): a stiffer model may need more"),
    Tolerance("qp", 1e-10,
              "sums of products of the discretization over the horizon (measured on horizons up "
              "to 40 steps)"),
    Tolerance("solver", 1e-6,
              "the same algorithm on the same QP: OSQP bitwise equal here (measured on x86-64 "
              "with gcc: 0 over 50 successive QPs of each example), the active-set C and its "
              "numpy twin to 5e-11 (another summation order); the margin is for a compiler that "
              "rounds differently from the osqp wheel (FMA, vectorization), which hundreds of "
              "ADMM iterations amplify (measured: 7e-8 from QP data 1e-14 apart)"),
)}


#: Unit roundoff of float, 2^-24.
FLOAT_UNIT_ROUNDOFF = 2.0**-24

#: The float32 build (``codegen.precision: float32``): the inputs are rounded to float
#: (u = 6.0e-8) before the C sees them and every stage runs in float, so the errors are those
#: of float arithmetic on the models' conditioning. Measured worst over the four examples at
#: 20 points per class (seed 0): dynamics 5.2e-5, linearization 5.2e-5, discretization 5.6e-5
#: (sea_arm: its mass matrix), qp 2.8e-4. The solver stage compares the C's float solution
#: with the exact one of the same QP (the C's float QP read back, solved by the numpy twin in
#: double); its tolerance is in units of ``u cond(P)`` (see its reason).
TOLERANCES_FLOAT: Mapping[str, Tolerance] = {t.stage: t for t in (
    Tolerance("dynamics", 5e-4, "float evaluation of the model at float-rounded inputs "
              "(measured <= 5.2e-5)"),
    Tolerance("linearization", 5e-4, "as dynamics (measured <= 5.2e-5)"),
    Tolerance("discretization", 5e-4, "float expm (degrees 3-7, backward error u) of float "
              "Jacobians (measured <= 5.6e-5)"),
    Tolerance("qp", 5e-3, "float sums over the horizon (measured <= 2.8e-4)"),
    Tolerance("solver", 10.0,
              "the first input's error, per point, in units of u cond_2(P) max(|u_k|, 1) "
              "(u = 2^-24): the condensed P is the QP's conditioning (1e5-1e6 on the examples), "
              "and a backward-stable float solve of a QP whose data carry errors of u "
              "perturbs its minimizer by about u cond(P) relative (first-order perturbation "
              "of the KKT system, the active set fixed); measured against the double twin on "
              "the C's float QP over the four examples at 20 feasible points per class: at "
              "most 0.33 for the active set, 1.9 for OSQP (whose eps 1e-5 is about 170 float "
              "ulps: most of its steps end at max_iter). The sparse formulation's (backend "
              "ipm) judges the C's whole solution instead, its objective's excess over the "
              "double twin's optimum, its dynamics residual and its row violation, in units "
              "of the float method's stopping bound 1e-5 scale; measured at 20 feasible points "
              "per class of the pendulum, cart-pole and VSA: at most 3.9 (cart-pole box: an "
              "objective 3.9e-5 of the scale below the optimum, float's dynamics rounding)"),
)}

#: Feasibility margin a solver-stage point's QP must have
#: (:func:`~slmpcgen.tools.validate.points.feasibility_margin`), relative to each row's scale
#: ``max(1, |bound|)``: above HiGHS' primal feasibility tolerance (1e-7, absolute) so that the
#: certificate does not rest on HiGHS' tolerance, and above the C solver's own "violated"
#: threshold (1024 u relative: 2.3e-13 in double, 6.1e-5 in float).
FEASIBILITY_MARGIN: Mapping[Real, float] = {"double": 1e-6, "float": 1e-3}


def stage_tolerances(real: Real = "double") -> Mapping[str, Tolerance]:
    """The default tolerances of the generated type ``real``."""
    return TOLERANCES_FLOAT if real == "float" else TOLERANCES


def parse_tolerances(items: Iterable[str], option: str = "--tol") -> dict[str, float]:
    """``["qp=1e-9", ...]`` -> ``{"qp": 1e-9}`` (``option`` names the items in messages).

    Raises
    ------
    ValidationUsageError
        On an item without ``=``, an unknown stage or a value that is not a finite
        non-negative number.
    """
    out: dict[str, float] = {}
    for item in items:
        stage, sep, text = item.partition("=")
        stage = stage.strip()
        if not sep:
            raise ValidationUsageError(f"{option} {item!r}: expected STAGE=VALUE "
                                       f"(stages: {', '.join(STAGES)})")
        if stage not in TOLERANCES:
            raise ValidationUsageError(f"{option} {item!r}: unknown stage {stage!r} "
                                       f"(stages: {', '.join(STAGES)})")
        try:
            value = float(text)
        except ValueError:
            raise ValidationUsageError(f"{option} {item!r}: {text.strip()!r} is not a number") \
                from None
        if not 0.0 <= value < float("inf"):
            raise ValidationUsageError(f"{option} {item!r}: a tolerance is a finite "
                                       "non-negative number")
        out[stage] = value
    return out


def tolerances(overrides: Mapping[str, float] | None = None,
               real: Real = "double") -> dict[str, float]:
    """Every stage's tolerance: the defaults of :data:`TOLERANCES` (:data:`TOLERANCES_FLOAT`
    for a float build) with ``overrides``."""
    values = {stage: t.value for stage, t in stage_tolerances(real).items()}
    for stage, value in (overrides or {}).items():
        if stage not in values:
            raise ValidationUsageError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")
        values[stage] = value
    return values
