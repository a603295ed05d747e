"""Templates -> C text: the Jinja2 environment of the generated C, and the prepared context of
the linear-algebra templates (the Pade tables of the matrix exponential), so that templates
contain no arithmetic.

:func:`render` fills a template of the ``slmpcgen.templates`` package (the top-level
``templates/`` folder of the source tree) or of a backend's own template folder.
"""

from __future__ import annotations

import importlib.resources
import re
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from functools import cache
from math import factorial
from pathlib import Path

import jinja2

from slmpcgen.codegen.creal import Real, literal, suffix

TEMPLATES_PACKAGE = "slmpcgen.templates"
#: The source-tree folder, used when the package resources cannot be found.
SOURCE_TEMPLATES = Path(__file__).resolve().parents[2] / "templates"

#: The linear-algebra templates and the file each one becomes (``{prefix}`` substituted).
LINALG_FILES: Mapping[str, str] = {
    "linalg.h.j2": "{prefix}_linalg.h",
    "linalg.c.j2": "{prefix}_linalg.c",
}

#: Higham (2005), Table 2.3: the largest 1-norm for which the Pade approximant of degree m has
#: a backward error at most the unit roundoff of IEEE double, 2^-53.
_THETAS_DOUBLE: Mapping[int, float] = {
    3: 1.495585217958292e-2,
    5: 2.539398330063230e-1,
    7: 9.504178996162932e-1,
    9: 2.097847961257068e0,
    13: 5.371920351148152e0,
}
#: The same thresholds for the unit roundoff of IEEE single, 2^-24 (Higham 2005, Section 2;
#: MATLAB's expm for single uses these three): degree 7 then suffices, with scaling above it.
_THETAS_SINGLE: Mapping[int, float] = {
    3: 4.258730016922831e-1,
    5: 1.880152677804762e0,
    7: 3.925724783138660e0,
}
#: The Pade degrees and thresholds of each floating type.
PADE_THETAS: Mapping[Real, Mapping[int, float]] = {"double": _THETAS_DOUBLE,
                                                   "float": _THETAS_SINGLE}

_C_PREFIX = re.compile(r"^[a-z][a-z0-9_]*$")



@dataclass(frozen=True)
class PadeRow:
    """One Pade degree as the C template prints it: literals, not numbers."""

    m: int
    theta: str
    coefficients: tuple[str, ...]  # b_0 .. b_m


def pade_coefficients(m: int) -> tuple[int, ...]:
    """Numerator coefficients ``b_0..b_m`` of the ``[m/m]`` Pade approximant of ``exp``.

    ``p_m(x) = sum_j c_j x^j`` with ``c_j = (2m-j)! m! / ((2m)! j! (m-j)!)``, scaled so that
    ``b_m = 1`` as in Higham (2005): ``b_j = (2m-j)! / (j! (m-j)!)``, an integer.
    """
    exact = [Fraction(factorial(2 * m - j), factorial(j) * factorial(m - j))
             for j in range(m + 1)]
    if any(b.denominator != 1 for b in exact):  # pragma: no cover - a property of the formula
        raise ValueError(f"Pade coefficients of degree {m} are not integers")
    return tuple(int(b) for b in exact)


def _coefficient(value: int, real: Real) -> str:
    """The C literal of a Pade coefficient: exact in double (refusing an inexact integer);
    rounded to nearest in float, a relative change below the unit roundoff that the threshold
    already budgets for."""
    if real == "double" and int(float(value)) != value:
        raise ValueError(f"{value} is not exactly representable as a double")
    return literal(value, real)


def pade_table(real: Real = "double") -> tuple[PadeRow, ...]:
    """The degrees of ``real`` (3, 5, 7, 9, 13 in double; 3, 5, 7 in float) with their
    thresholds and coefficients, ascending."""
    return tuple(
        PadeRow(m=m, theta=literal(theta, real),
                coefficients=tuple(_coefficient(b, real) for b in pade_coefficients(m)))
        for m, theta in sorted(PADE_THETAS[real].items()))


def check_prefix_and_real(prefix: str, real: str) -> None:
    """Template arguments every kernel shares: a lowercase C prefix and the floating type.

    Raises
    ------
    ValueError
        Either is not acceptable (a programming error, not user input: the spec validated it).
    """
    if not _C_PREFIX.match(prefix):
        raise ValueError(f"prefix {prefix!r} is not a lowercase C identifier")
    if real not in ("double", "float"):
        raise ValueError(f"real must be 'double' or 'float', not {real!r}")


def check_size(name: str, value: object, low: int) -> None:
    """A template size argument must be an integer (not a bool) of at least ``low``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, not {value!r}")


def linalg_context(prefix: str, real: Real, max_n: int) -> dict[str, object]:
    """The context of the linear-algebra templates.

    Parameters
    ----------
    prefix
        Lowercase C prefix of every emitted symbol (``vsa`` gives ``vsa_expm``).
    real
        The floating type of the generated code.
    max_n
        Largest matrix order ``{prefix}_expm`` accepts (it sizes a stack array of pivots).

    Returns
    -------
    dict
        ``prefix``, ``PREFIX``, ``real``, ``max_n``, the file names ``header`` and ``source``,
        and ``pade``, a tuple of :class:`PadeRow`.
    """
    check_prefix_and_real(prefix, real)
    check_size("max_n", max_n, 1)
    return {
        "prefix": prefix,
        "PREFIX": prefix.upper(),
        "real": real,
        "max_n": max_n,
        "f": suffix(real),
        "header": LINALG_FILES["linalg.h.j2"].format(prefix=prefix),
        "source": LINALG_FILES["linalg.c.j2"].format(prefix=prefix),
        "pade": pade_table(real),
        "pade_degrees": "{" + ", ".join(str(m) for m in sorted(PADE_THETAS[real])) + "}",
        "pade_last": max(PADE_THETAS[real]),
    }


def render_linalg(prefix: str, real: Real, max_n: int) -> dict[str, str]:
    """The linear-algebra files as ``{file name: text}`` (arguments: :func:`linalg_context`)."""
    context = linalg_context(prefix, real, max_n)
    return {out.format(prefix=prefix): render(template, context)
            for template, out in LINALG_FILES.items()}


def _read_template(name: str) -> str | None:
    """A template's text from the installed package, else from the source tree."""
    try:
        resource = importlib.resources.files(TEMPLATES_PACKAGE).joinpath(name)
        if resource.is_file():
            return resource.read_text(encoding="utf-8")
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):
        pass
    path = SOURCE_TEMPLATES / name
    return path.read_text(encoding="utf-8") if path.is_file() else None


@cache
def _environment(folder: Path | None = None) -> jinja2.Environment:
    """The environment of the package's templates, searched after ``folder`` when given (a
    backend's own templates, which may include the package's)."""
    loader: jinja2.BaseLoader = jinja2.FunctionLoader(_read_template)
    if folder is not None:
        loader = jinja2.ChoiceLoader([jinja2.FileSystemLoader(str(folder)), loader])
    # trim_blocks and lstrip_blocks: a line holding only a {% tag %} leaves nothing behind.
    return jinja2.Environment(
        loader=loader,
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        autoescape=False,
        trim_blocks=True,
        lstrip_blocks=True,
    )


def render(template_name: str, context: Mapping[str, object],
           folder: Path | None = None) -> str:
    """Render one template of ``slmpcgen.templates`` (or of ``folder``, searched first).

    Parameters
    ----------
    template_name
        File name inside the templates folder, e.g. ``"linalg.c.j2"``.
    context
        Every variable the template uses (a missing one raises ``jinja2.UndefinedError``).
    folder
        A backend's own template folder, or ``None``.

    Returns
    -------
    str
        The rendered text; the same context always gives the same text.
    """
    return _environment(folder).get_template(template_name).render(dict(context))
