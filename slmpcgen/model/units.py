"""Units of a model's quantities (``units:``) and how tables and figures show them (``display:``).

A unit is a label written by the user (``rad``, ``rad/s``, ``N*m``, ``kg*m^2``, ``mol/L``); it is
printed in the header comments, the tables and the figures, and it changes nothing in the
generated C or in the numbers the controller computes. A ``display`` entry asks the tables and
figures to show one quantity in another unit of the same dimension (``psi: deg``): the values
are multiplied by a factor computed from :data:`KNOWN`, a table of linear (scale-only) units.
Units with an offset (degrees Celsius) are not in the table: a scale cannot convert them.

The grammar is deliberately small so that a unit can sit in a C comment and a one-line message:
words of ASCII letters (or ``1``), each with an optional integer power (``^2``, ``**-1``),
joined by ``*``, ``/`` or one space; ``/`` divides by the next word only (``kg/m/s`` is
kg m^-1 s^-1). ``*/`` or ``/*`` cannot occur in it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from slmpcgen.errors import quoted

#: Base dimensions: an angle is a dimension of its own, so that rad/s converts to deg/s but
#: never to 1/s.
BASES = ("angle", "length", "mass", "time", "current", "temperature", "amount")
MAX_UNIT_CHARS = 40
TIME_KEY = "time"
DEFAULT_TIME_UNIT = "s"

Dimension = tuple[int, ...]


def _d(**powers: int) -> Dimension:
    return tuple(powers.get(b, 0) for b in BASES)


_FORCE = _d(mass=1, length=1, time=-2)
_ENERGY = _d(mass=1, length=2, time=-2)
#: Word -> (factor to the base units, dimension). Prefixed forms are listed one by one: a
#: general prefix rule would read "min" as milli-inch and "Pa" as peta-annum.
KNOWN: dict[str, tuple[float, Dimension]] = {
    "1": (1.0, _d()),
    "rad": (1.0, _d(angle=1)), "mrad": (1e-3, _d(angle=1)),
    "deg": (math.pi / 180.0, _d(angle=1)), "rev": (2.0 * math.pi, _d(angle=1)),
    "m": (1.0, _d(length=1)), "km": (1e3, _d(length=1)), "cm": (1e-2, _d(length=1)),
    "mm": (1e-3, _d(length=1)), "um": (1e-6, _d(length=1)),
    "kg": (1.0, _d(mass=1)), "g": (1e-3, _d(mass=1)),
    "s": (1.0, _d(time=1)), "ms": (1e-3, _d(time=1)), "us": (1e-6, _d(time=1)),
    "min": (60.0, _d(time=1)), "h": (3600.0, _d(time=1)),
    "Hz": (1.0, _d(time=-1)), "rpm": (2.0 * math.pi / 60.0, _d(angle=1, time=-1)),
    "A": (1.0, _d(current=1)), "mA": (1e-3, _d(current=1)),
    "K": (1.0, _d(temperature=1)),
    "mol": (1.0, _d(amount=1)), "kmol": (1e3, _d(amount=1)),
    "L": (1e-3, _d(length=3)),
    "N": (1.0, _FORCE), "kN": (1e3, _FORCE), "Nm": (1.0, _ENERGY),
    "J": (1.0, _ENERGY), "kJ": (1e3, _ENERGY),
    "W": (1.0, _d(mass=1, length=2, time=-3)), "kW": (1e3, _d(mass=1, length=2, time=-3)),
    "V": (1.0, _d(mass=1, length=2, time=-3, current=-1)),
    "mV": (1e-3, _d(mass=1, length=2, time=-3, current=-1)),
    "Pa": (1.0, _d(mass=1, length=-1, time=-2)), "kPa": (1e3, _d(mass=1, length=-1, time=-2)),
    "bar": (1e5, _d(mass=1, length=-1, time=-2)),
}
_WORD = r"(?:[A-Za-z]+|1)(?:(?:\^|\*\*)-?[0-9]{1,2})?"
_UNIT = re.compile(rf"^{_WORD}(?:(?:\*|/| ){_WORD})*$")
_TOKEN = re.compile(r"([*/ ])?([A-Za-z]+|1)(?:(?:\^|\*\*)(-?[0-9]{1,2}))?")


class UnitError(ValueError):
    """A unit that is not written in the grammar, or a conversion that does not exist."""


def check_unit(text: str) -> str:
    """``text`` if it is a unit in the grammar (module docstring), else :class:`UnitError`."""
    if len(text) > MAX_UNIT_CHARS:
        raise UnitError(f"a unit has at most {MAX_UNIT_CHARS} characters")
    if not _UNIT.match(text):
        raise UnitError(f"{quoted(text)} is not a unit: write words of letters with optional "
                        "powers joined by '*', '/' or a space (rad/s, N*m, kg*m^2)")
    return text


def scale(text: str) -> tuple[float, Dimension]:
    """The factor to base units and the dimension of a unit made of :data:`KNOWN` words."""
    check_unit(text)
    factor, dims = 1.0, [0] * len(BASES)
    position = 0
    while position < len(text):
        match = _TOKEN.match(text, position)
        assert match is not None  # the grammar matched the whole text
        joint, word, power = match.group(1), match.group(2), match.group(3)
        if word not in KNOWN:
            raise UnitError(f"unknown unit {quoted(word)} in {quoted(text)} (known: "
                            f"{', '.join(sorted(KNOWN, key=str.lower))})")
        exponent = int(power) if power else 1
        if joint == "/":
            exponent = -exponent
        f, d = KNOWN[word]
        factor *= f**exponent
        dims = [a + exponent * b for a, b in zip(dims, d)]
        position = match.end()
    return factor, tuple(dims)


def conversion(source: str, target: str) -> float:
    """The factor that turns a value in ``source`` into ``target`` (same dimension)."""
    f_source, d_source = scale(source)
    f_target, d_target = scale(target)
    if d_source != d_target:
        raise UnitError(f"{quoted(source)} and {quoted(target)} are of different dimensions")
    return f_source / f_target


@dataclass(frozen=True)
class Shown:
    """How a quantity is shown: its unit ('' when the model gives none) and the factor from
    the model's unit."""

    unit: str
    factor: float = 1.0

    def label(self, name: str) -> str:
        """``psi [deg]``, or the bare name without a unit."""
        return f"{name} [{self.unit}]" if self.unit else name

    @property
    def suffix(self) -> str:
        """`` [deg]``, or nothing."""
        return f" [{self.unit}]" if self.unit else ""


@dataclass(frozen=True)
class Units:
    """The model file's ``units`` and ``display`` (names are the model's own)."""

    time: str = DEFAULT_TIME_UNIT
    of: tuple[tuple[str, str], ...] = ()
    display: tuple[tuple[str, str, float], ...] = ()  # name, unit shown, factor

    def unit(self, name: str) -> str:
        """The model's unit of ``name`` ('' when the file gives none; ``time``: the time
        unit)."""
        return self.time if name == TIME_KEY else dict(self.of).get(name, "")

    def shown(self, name: str) -> Shown:
        """How tables and figures show ``name``: its display unit and factor, or its unit."""
        for entry, unit, factor in self.display:
            if entry == name:
                return Shown(unit, factor)
        return Shown(self.unit(name))

    def time_shown(self) -> Shown:
        """How tables and figures show time."""
        return self.shown(TIME_KEY)
