"""What a sweep varies (``--vary``) and the draws of each run, from the sweep's seed alone.

``--vary NAME=A:B`` draws uniformly in ``[A, B]``, ``--vary NAME~S`` normally with standard
deviation ``S``; ``NAME`` is a parameter (the plant's value is varied, the controller keeps the
model's) or ``x0.STATE`` (the initial state). ``A``, ``B`` and ``S`` are deviations from the
nominal value: relative with ``%`` (``-10%:+10%``: the value times 0.9 to 1.1), else added in
the quantity's units (``x0.psi=-0.1:0.1``).

Run ``i`` of a sweep with seed ``S`` draws from ``SeedSequence(S, spawn_key=(i,))``, which is
``SeedSequence(S).spawn(N)[i]`` for any ``N >= i + 1``: its first child draws the varied values
(in the order of the options), its second gives the plant's seed (noise, white disturbances).
A run's draws depend on ``S`` and ``i`` only, so the sweep's results do not depend on how many
workers run it or in which order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import SlmpcgenError, quoted
from slmpcgen.model.plant import PlantSpec, parse_value
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.plant import parameter_values

Distribution = Literal["uniform", "normal"]
INITIAL_PREFIX = "x0."


class SweepOptionError(SlmpcgenError):
    """An option of ``slmpcgen sweep`` is malformed (``--vary``, ``--runs``, ...)."""


@dataclass(frozen=True)
class Vary:
    """One varied quantity: a parameter of the plant or an initial state."""

    text: str  # as the user wrote it (shown in the summary)
    name: str  # the parameter, or x0.STATE
    distribution: Distribution
    low: float  # uniform: the deviation range; normal: mean 0, ``high`` the deviation
    high: float
    relative: bool

    @property
    def initial(self) -> bool:
        return self.name.startswith(INITIAL_PREFIX)

    @property
    def target(self) -> str:
        """The parameter's or the state's name."""
        return self.name.removeprefix(INITIAL_PREFIX)

    def draw(self, rng: np.random.Generator, nominal: float) -> float:
        """One value around ``nominal``."""
        if self.distribution == "uniform":
            deviation = float(rng.uniform(self.low, self.high))
        else:
            deviation = float(rng.normal(0.0, self.high))
        return nominal * (1.0 + deviation) if self.relative else nominal + deviation


@dataclass(frozen=True)
class RunDraw:
    """The drawn values of one run, and the seed of its plant."""

    index: int
    seed: int  # the plant's seed (``simulate --seed``)
    parameters: tuple[tuple[str, float], ...]
    initial: tuple[tuple[str, float], ...]

    @property
    def values(self) -> tuple[tuple[str, float], ...]:
        """Every drawn value under its ``--vary`` name (``m_l``, ``x0.psi``)."""
        return (*self.parameters, *((INITIAL_PREFIX + s, v) for s, v in self.initial))


def parse_vary(text: str, spec: ModelSpec) -> Vary:
    """``NAME=A:B`` (uniform) or ``NAME~S`` (normal) of ``--vary``.

    Raises
    ------
    SweepOptionError
        The form is wrong, or the name is no parameter or state of the model.
    """
    shown = f"--vary {quoted(text, 80)}"
    if "=" in text:
        name, _, spread = text.partition("=")
        low_text, sep, high_text = spread.partition(":")
        if not sep:
            raise SweepOptionError(f"{shown}: expected NAME=LOW:HIGH (uniform) or NAME~STD "
                                   "(normal)")
        low, high = parse_value(low_text.strip()), parse_value(high_text.strip())
        if low is None or high is None or low[1] != high[1]:
            raise SweepOptionError(f"{shown}: LOW and HIGH must both be numbers or both "
                                   "percentages (-10%:+10%)")
        if low[0] > high[0]:
            raise SweepOptionError(f"{shown}: LOW is greater than HIGH")
        distribution: Distribution = "uniform"
        bounds, relative = (low[0], high[0]), low[1]
    elif "~" in text:
        name, _, spread = text.partition("~")
        std = parse_value(spread.strip())
        if std is None or std[0] < 0.0:
            raise SweepOptionError(f"{shown}: expected NAME~STD with a standard deviation >= 0 "
                                   "(a number or a percentage)")
        distribution, bounds, relative = "normal", (0.0, std[0]), std[1]
    else:
        raise SweepOptionError(f"{shown}: expected NAME=LOW:HIGH (uniform) or NAME~STD "
                               "(normal)")
    name = name.strip()
    if name.startswith(INITIAL_PREFIX):
        if name.removeprefix(INITIAL_PREFIX) not in spec.states:
            raise SweepOptionError(f"{shown}: {quoted(name.removeprefix(INITIAL_PREFIX), 60)} "
                                   f"is not a state (states: {', '.join(spec.states)})")
    elif name not in dict(spec.parameters):
        raise SweepOptionError(f"{shown}: {quoted(name, 60)} is neither a parameter of the "
                               "model nor x0.STATE")
    return Vary(text, name, distribution, bounds[0], bounds[1], relative)


def check_unique(varies: Sequence[Vary]) -> None:
    """One ``--vary`` per quantity."""
    seen: set[str] = set()
    for v in varies:
        if v.name in seen:
            raise SweepOptionError(f"--vary {quoted(v.text, 80)}: {v.name} is varied twice")
        seen.add(v.name)


def run_seeds(seed: int, index: int) -> tuple[np.random.SeedSequence, int]:
    """The draws' seed sequence of run ``index`` and its plant's seed."""
    draws, plant = np.random.SeedSequence(seed, spawn_key=(index,)).spawn(2)
    return draws, int(plant.generate_state(1, np.uint64)[0])


def draw_run(index: int, seed: int, varies: Sequence[Vary], spec: ModelSpec,
             plant: PlantSpec, x0: Array) -> RunDraw:
    """The draws of run ``index``: parameters around the plant's values (``plant``'s mismatch
    over the model's), initial states around ``x0``."""
    sequence, plant_seed = run_seeds(seed, index)
    rng = np.random.default_rng(sequence)
    nominal = dict(parameter_values(spec, plant))
    parameters, initial = [], []
    for v in varies:
        if v.initial:
            value = v.draw(rng, float(x0[spec.states.index(v.target)]))
            initial.append((v.target, value))
        else:
            value = v.draw(rng, nominal[v.name])
            parameters.append((v.name, value))
        if not math.isfinite(value):  # pragma: no cover - finite inputs give finite draws
            raise SweepOptionError(f"--vary {quoted(v.text, 80)}: drew {value!r}")
    return RunDraw(index, plant_seed, tuple(parameters), tuple(initial))


def draw_runs(runs: int, seed: int, varies: Sequence[Vary], spec: ModelSpec,
              plant: PlantSpec, x0: Array) -> tuple[RunDraw, ...]:
    """The draws of runs ``0 .. runs - 1``."""
    return tuple(draw_run(i, seed, varies, spec, plant, x0) for i in range(runs))
