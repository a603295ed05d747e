"""The model file's ``plant:`` section -> a validated :class:`PlantSpec` (plain data).

The plant is what the closed loop of ``slmpcgen simulate`` and ``sweep`` runs against. By default
it is the model itself, measured exactly, with no delay; this section adds what a real robot
does differently: parameters that differ from the model's, additive measurement noise, an input
delay (the computation delay), input disturbances and actuator saturation. The controller keeps
the nominal model. Every value is data: a number, a relative change such as ``"+10%"``, a name.

Matching ``simulate`` options (``--mismatch``, ``--noise``, ``--delay``, ``--seed``) override or
extend the section (:func:`with_options`); their errors are :class:`PlantOptionError` lines.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import ModelFileError, SlmpcgenError, quoted, value_kind

PLANT_KEYS = ("parameters", "noise", "delay", "disturbance", "saturation", "seed")
DISTURBANCE_KEYS = ("step", "time", "white")
#: Samples of input delay: far beyond any computation delay (1000 samples are 10 s at 10 ms).
MAX_DELAY = 1000
MAX_SEED = 2**64 - 1
#: A relative value: ``+10%``, ``-2.5%``, ``10%``.
_PERCENT = re.compile(r"^\s*([+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*%\s*$")


class PlantOptionError(SlmpcgenError):
    """A plant option of ``simulate`` or ``sweep`` (``--mismatch``, ``--noise``, ...) is bad."""


@dataclass(frozen=True)
class ParameterValue:
    """The plant's value of a model parameter: absolute, or relative to the model's."""

    name: str
    value: float  # the value itself, or the relative change (0.1 for "+10%")
    relative: bool = False

    def resolve(self, nominal: float) -> float:
        """The plant's value given the model's ``nominal``."""
        return nominal * (1.0 + self.value) if self.relative else self.value

    def text(self) -> str:
        """As written: ``+10%`` or the number."""
        return f"{self.value * 100:+g}%" if self.relative else repr(self.value)


@dataclass(frozen=True)
class InputDisturbance:
    """Added to one input at the plant: ``step`` from ``time`` on, and white noise of standard
    deviation ``white`` drawn each sample."""

    input: str
    step: float = 0.0
    time: float = 0.0
    white: float = 0.0


@dataclass(frozen=True)
class Saturation:
    """The actuator's own limits on one input (``None``: no limit on that side)."""

    input: str
    lower: float | None
    upper: float | None


@dataclass(frozen=True)
class PlantSpec:
    """What the plant does differently from the model (every field empty: the ideal plant)."""

    parameters: tuple[ParameterValue, ...] = ()
    noise: tuple[tuple[str, float], ...] = ()  # (state, standard deviation)
    delay: int = 0  # samples
    disturbances: tuple[InputDisturbance, ...] = ()
    saturation: tuple[Saturation, ...] = ()
    seed: int = 0  # of the noise and the white disturbances

    @property
    def ideal(self) -> bool:
        """The model itself, measured exactly, with no delay (the seed alone changes nothing)."""
        return not self.effects()

    def effects(self, seed: str | None = None) -> tuple[str, ...]:
        """One short phrase per effect that is on, for the metrics table (``seed``: how the
        random effects name their seed, default the seed itself)."""
        seed = str(self.seed) if seed is None else seed
        out = []
        if self.parameters:
            out.append("mismatch " + ", ".join(f"{p.name} {p.text()}" for p in self.parameters))
        noisy = [(s, v) for s, v in self.noise if v > 0.0]
        if noisy:
            out.append("noise " + ", ".join(f"{s} {v:g}" for s, v in noisy)
                       + f" (seed {seed})")
        if self.delay:
            out.append(f"delay {self.delay} sample{'s' if self.delay != 1 else ''}")
        for d in self.disturbances:
            if d.step:
                out.append(f"step {d.step:g} on {d.input} at {d.time:g} s")
            if d.white:
                out.append(f"white {d.white:g} on {d.input} (seed {seed})")
        for s in self.saturation:
            lo = "-inf" if s.lower is None else f"{s.lower:g}"
            hi = "inf" if s.upper is None else f"{s.upper:g}"
            out.append(f"saturation {s.input} [{lo}, {hi}]")
        return tuple(out)


def parse_value(raw: Any) -> tuple[float, bool] | None:
    """``(value, relative)`` of a number or a ``"+10%"`` text; ``None`` when it is neither (or
    not finite)."""
    if isinstance(raw, bool):
        return None
    if isinstance(raw, (int, float)):
        try:
            number = float(raw)
        except OverflowError:
            return None
        return (number, False) if math.isfinite(number) else None
    if isinstance(raw, str):
        match = _PERCENT.match(raw)
        if match is not None:
            fraction = float(match.group(1)) / 100.0
            return (fraction, True) if math.isfinite(fraction) else None
        try:
            number = float(raw)
        except ValueError:
            return None
        return (number, False) if math.isfinite(number) else None
    return None


def read_plant(value: Any, file: str, parameters: Mapping[str, float],
               states: Sequence[str], inputs: Sequence[str]) -> PlantSpec | None:
    """Validate the ``plant`` section (``None`` when the file has none).

    Raises
    ------
    ModelFileError
        Naming the file, the key (``plant.noise.psi``) and the reason.
    """
    if value is None:
        return None

    def fail(key: str, reason: str) -> ModelFileError:
        return ModelFileError(file, key, reason)

    given = _mapping(value, "plant", fail)
    for key in given:
        if key not in PLANT_KEYS:
            raise fail(f"plant.{key}", f"unknown key (allowed: {', '.join(PLANT_KEYS)})")
    # an entry written empty (``noise:``) is the same as leaving it out
    section = {k: v for k, v in given.items() if v is not None}
    changed = []
    for name, raw in _mapping(section.get("parameters", {}), "plant.parameters", fail).items():
        key = f"plant.parameters.{name}"
        if name not in parameters:
            raise fail(key, f"{quoted(name, 60)} is not a parameter of the model")
        parsed = parse_value(raw)
        if parsed is None:
            raise fail(key, f"expected a number or a relative change such as '+10%', got "
                       f"{value_kind(raw)}")
        changed.append(ParameterValue(str(name), *parsed))
    noise = []
    for name, raw in _mapping(section.get("noise", {}), "plant.noise", fail).items():
        key = f"plant.noise.{name}"
        if name not in states:
            raise fail(key, f"{quoted(name, 60)} is not a state (states: {', '.join(states)})")
        noise.append((str(name), _non_negative(raw, key, fail, "standard deviation")))
    delay = section.get("delay", 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= MAX_DELAY:
        raise fail("plant.delay", f"expected an integer number of samples in [0, {MAX_DELAY}], "
                   f"got {value_kind(delay)}")
    seed = section.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise fail("plant.seed", f"expected an integer in [0, 2^64 - 1], got {value_kind(seed)}")
    disturbances = []
    for name, raw in _mapping(section.get("disturbance", {}), "plant.disturbance",
                              fail).items():
        key = f"plant.disturbance.{name}"
        if name not in inputs:
            raise fail(key, f"{quoted(name, 60)} is not an input (inputs: {', '.join(inputs)})")
        entry = _mapping(raw, key, fail)
        for k in entry:
            if k not in DISTURBANCE_KEYS:
                raise fail(f"{key}.{k}", f"unknown key (allowed: {', '.join(DISTURBANCE_KEYS)})")
        if not entry:
            raise fail(key, "expected 'step' (with 'time') or 'white'")
        if "time" in entry and "step" not in entry:
            raise fail(f"{key}.time", "a time without a step: add 'step: VALUE'")
        disturbances.append(InputDisturbance(
            str(name), step=_number(entry.get("step", 0.0), f"{key}.step", fail),
            time=_non_negative(entry.get("time", 0.0), f"{key}.time", fail, "time"),
            white=_non_negative(entry.get("white", 0.0), f"{key}.white", fail,
                                "standard deviation")))
    saturation = []
    for name, raw in _mapping(section.get("saturation", {}), "plant.saturation", fail).items():
        key = f"plant.saturation.{name}"
        if name not in inputs:
            raise fail(key, f"{quoted(name, 60)} is not an input (inputs: {', '.join(inputs)})")
        if not isinstance(raw, list) or len(raw) != 2:
            raise fail(key, f"expected [min, max], got {value_kind(raw)}")
        lower = None if raw[0] is None else _number(raw[0], f"{key}[0]", fail)
        upper = None if raw[1] is None else _number(raw[1], f"{key}[1]", fail)
        if lower is None and upper is None:
            raise fail(key, "both sides are null: remove the entry instead")
        if lower is not None and upper is not None and lower > upper:
            raise fail(key, f"min {lower!r} is greater than max {upper!r}")
        saturation.append(Saturation(str(name), lower, upper))
    return PlantSpec(tuple(changed), tuple(noise), delay, tuple(disturbances),
                     tuple(saturation), seed)


def with_options(plant: PlantSpec | None, parameters: Mapping[str, float],
                 states: Sequence[str], mismatch: Sequence[str] = (),
                 noise: Sequence[str] = (), delay: int | None = None,
                 seed: int | None = None) -> PlantSpec:
    """The file's plant (``None``: ideal) with the command line's options: ``--mismatch
    NAME=VALUE|+10%`` and ``--noise STATE=STD`` replace the file's entry of that name or add
    one, ``--delay`` and ``--seed`` replace the file's.

    Raises
    ------
    PlantOptionError
        A value is malformed or names no parameter or state of the model.
    """
    base = plant if plant is not None else PlantSpec()
    changed = {p.name: p for p in base.parameters}
    for text in mismatch:
        name, raw = _assignment(text, "--mismatch", "NAME=VALUE|+10%")
        if name not in parameters:
            raise PlantOptionError(f"--mismatch {quoted(text, 60)}: {quoted(name, 60)} is not "
                                   "a parameter of the model")
        parsed = parse_value(raw)
        if parsed is None:
            raise PlantOptionError(f"--mismatch {quoted(text, 60)}: expected a number or a "
                                   "relative change such as +10%")
        changed[name] = ParameterValue(name, *parsed)
    stds = dict(base.noise)
    for text in noise:
        name, raw = _assignment(text, "--noise", "STATE=STD")
        if name not in states:
            raise PlantOptionError(f"--noise {quoted(text, 60)}: {quoted(name, 60)} is not a "
                                   f"state (states: {', '.join(states)})")
        parsed = parse_value(raw)
        if parsed is None or parsed[1] or parsed[0] < 0.0:
            raise PlantOptionError(f"--noise {quoted(text, 60)}: expected a standard deviation "
                                   ">= 0")
        stds[name] = parsed[0]
    if delay is not None and not 0 <= delay <= MAX_DELAY:
        raise PlantOptionError(f"--delay {delay}: expected samples in [0, {MAX_DELAY}]")
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise PlantOptionError(f"--seed {seed}: expected an integer in [0, 2^64 - 1]")
    return replace(base, parameters=tuple(changed.values()), noise=tuple(stds.items()),
                   delay=base.delay if delay is None else delay,
                   seed=base.seed if seed is None else seed)


def _assignment(text: str, option: str, form: str) -> tuple[str, str]:
    name, sep, raw = text.partition("=")
    if not sep or not name.strip() or not raw.strip():
        raise PlantOptionError(f"{option} {quoted(text, 60)}: expected {form}")
    return name.strip(), raw.strip()


def _mapping(value: Any, key: str, fail: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise fail(key, f"expected a mapping, got {value_kind(value)}")
    return value


def _number(value: Any, key: str, fail: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(key, f"expected a number, got {value_kind(value)}")
    try:
        result = float(value)
    except OverflowError:
        raise fail(key, "expected a finite number, got an integer too large for a double") \
            from None
    if not math.isfinite(result):
        raise fail(key, f"expected a finite number, got {value!r}")
    return result


def _non_negative(value: Any, key: str, fail: Any, what: str) -> float:
    result = _number(value, key, fail)
    if result < 0.0:
        raise fail(key, f"a {what} must be >= 0, got {value!r}")
    return result


def initial_state(states: Sequence[str], x0: Array, options: Sequence[str]) -> Array:
    """``x0`` with ``--initial STATE=VALUE`` options in place of the file's values (how a run of
    ``sweep`` with drawn initial states is replayed alone).

    Raises
    ------
    PlantOptionError
        A value is malformed or names no state.
    """
    values = np.array(x0, dtype=float)
    for text in options:
        name, raw = _assignment(text, "--initial", "STATE=VALUE")
        if name not in states:
            raise PlantOptionError(f"--initial {quoted(text, 60)}: {quoted(name, 60)} is not a "
                                   f"state (states: {', '.join(states)})")
        parsed = parse_value(raw)
        if parsed is None or parsed[1]:
            raise PlantOptionError(f"--initial {quoted(text, 60)}: expected a finite number")
        values[list(states).index(name)] = parsed[0]
    return values
