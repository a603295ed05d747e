"""The floating type of the generated C: its names, its literals and its unit roundoff.

A model file's ``codegen.precision`` (or ``--precision`` on the command line) is ``double`` or
``float32``; the C type is ``double`` or ``float``. In the float build every constant the
generator prints carries the ``f`` suffix and every math call its ``f`` form (``sqrtf``,
``cosf``), so a target with a single-precision FPU (Cortex-M4F) never calls a double routine:
no ``-fsingle-precision-constant`` is needed for our files (OSQP's own sources do need it, see
:mod:`slmpcgen.backends.osqp`).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

#: Which side of an interval a bound is: the side it may not be crossed from.
Side = Literal["lower", "upper"]

#: The C floating type.
Real = Literal["double", "float"]
#: Model-file / command-line precision names -> the C type.
PRECISIONS: dict[str, Real] = {"double": "double", "float32": "float"}
#: The C type -> its precision name.
PRECISION_OF: dict[Real, str] = {c: name for name, c in PRECISIONS.items()}
#: Unit roundoff (half the machine epsilon) of each type.
UNIT_ROUNDOFF: dict[Real, float] = {"double": 2.0**-53, "float": 2.0**-24}
#: A bound at or beyond +-this is absent: OSQP's ``OSQP_INFTY`` for the type (1e30 would leave
#: no headroom in float arithmetic, so OSQP's float build uses 1e17, and so do we).
INFINITY: dict[Real, float] = {"double": 1.0e30, "float": 1.0e17}
#: The largest finite value of each type.
LARGEST: dict[Real, float] = {"double": float(np.finfo(np.float64).max),
                              "float": float(np.finfo(np.float32).max)}


def suffix(real: Real) -> str:
    """The suffix of literals and math functions: ``"f"`` for float, ``""`` for double."""
    return "f" if real == "float" else ""


def literal(value: float, real: Real = "double") -> str:
    """The shortest C literal that reads back as ``value`` rounded to ``real``.

    Double: Python's shortest round-trip ``repr`` (``0.559``, not ``0.55900000000000005``).
    Float: numpy's shortest round-trip text of the binary32 value plus ``f`` (``0.1f``).

    Raises
    ------
    ValueError
        ``value`` is not finite, or overflows ``real`` (a float literal beyond 3.4e38).
    """
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"constant {value!r} is not finite")
    if real == "double":
        text = repr(x)
    else:
        with np.errstate(over="ignore"):
            single = np.float32(x)
        if not np.isfinite(single):
            raise ValueError(f"constant {value!r} overflows a float")
        text = np.format_float_positional(single, unique=True, trim="0") \
            if 1e-4 <= abs(x) < 1e16 or x == 0 else \
            np.format_float_scientific(single, unique=True, trim="0")
    if "e" not in text and "." not in text:
        text += ".0"
    if text.endswith("."):
        text += "0"
    return text + suffix(real)


def inward(value: float, real: Real, side: Side) -> float:
    """``value`` as ``real``, rounded towards the inside of the interval it bounds: the nearest
    ``real`` at or above a lower bound, at or below an upper one. A double bound is itself; a
    float one is ``numpy.float32(value)`` moved one ulp inward when rounding to nearest took it
    outside (``0.3`` as an upper bound is ``0.29999998f``, not ``0.3f`` = 0.300000012), so that
    an input clipped to the C's bounds never leaves the user's. ``value`` must be finite and
    within the type's range (absent bounds are printed as :data:`INFINITY` instead)."""
    x = float(value)
    if real == "double":
        return x
    single = np.float32(x)
    if side == "lower" and float(single) < x:
        single = np.nextafter(single, np.float32(np.inf))
    elif side == "upper" and float(single) > x:
        single = np.nextafter(single, np.float32(-np.inf))
    return float(single)
