"""The plant of a closed loop: the model's dynamics with the effects of a
:class:`~slmpcgen.model.plant.PlantSpec` (parameter mismatch, measurement noise, input delay,
input disturbances, saturation).

At sample ``k`` (``t_k = k T_s``), with the true state ``x_k``:

* the controller measures ``x_k + n_k``: ``n_k`` row ``k`` of :func:`noise` (zero where a state
  has no noise);
* it returns ``c_k``; the plant applies over ``[t_k, t_{k+1})`` the input
  ``clip(c_{k-d}, saturation) + s_k + w_k`` (``c_{k-d}`` is ``u0`` for ``k < d``: the input that
  acted before the loop), with ``s_k`` the step disturbances that have started
  (``t_k >= time``) and ``w_k`` row ``k`` of :func:`white` (the white disturbances);
* the plant's dynamics are the model's with the plant's parameter values (a
  :class:`NumericModel` of its own; the controller keeps the nominal model).

Both random sequences come from the plant's ``seed`` alone (:func:`noise`, :func:`white`), so a
test or a user can regenerate them.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.plant import PlantSpec
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import build_symbolic


def noise(plant: PlantSpec, spec: ModelSpec, n: int) -> Array:
    """The measurement noise of a run of ``n`` samples, ``(n, n_x)``: standard normal draws of
    the first child of ``SeedSequence(seed)`` scaled by each state's standard deviation."""
    std = np.zeros(spec.nx)
    for name, value in plant.noise:
        std[spec.states.index(name)] = value
    rng = np.random.default_rng(np.random.SeedSequence(plant.seed).spawn(2)[0])
    return rng.standard_normal((n, spec.nx)) * std


def white(plant: PlantSpec, spec: ModelSpec, n: int) -> Array:
    """The white input disturbances of a run, ``(n, n_u)``: standard normal draws of the second
    child of ``SeedSequence(seed)`` scaled by each input's standard deviation."""
    std = np.zeros(spec.nu)
    for d in plant.disturbances:
        std[spec.inputs.index(d.input)] = d.white
    rng = np.random.default_rng(np.random.SeedSequence(plant.seed).spawn(2)[1])
    return rng.standard_normal((n, spec.nu)) * std


def parameter_values(spec: ModelSpec, plant: PlantSpec,
                     base: Mapping[str, float] | None = None) -> tuple[tuple[str, float], ...]:
    """The model's parameters (``base``'s values where given) with the plant's values in place
    of the changed ones (a relative change applies to the base value)."""
    values = dict(spec.parameters) | dict(base or {})
    changed = {p.name: p for p in plant.parameters}
    return tuple((name, changed[name].resolve(values[name]) if name in changed
                  else values[name]) for name, _ in spec.parameters)


def plant_model(spec: ModelSpec, nominal: NumericModel, plant: PlantSpec) -> NumericModel:
    """The plant's dynamics: ``nominal`` itself when no parameter changes; a runtime parameter
    (``{value: .., runtime: true}``) changed by ``nominal.with_parameters`` (its base value:
    the nominal's, e.g. ``simulate --param``); a constant one by a :class:`NumericModel` of
    the spec with the plant's values (its symbolic checks run: a value that makes a constant
    non-finite is a :class:`ModelFileError`)."""
    runtime = [r.name for r in spec.runtime_parameters]
    base = dict(spec.parameters) | dict(zip(runtime, (float(v) for v in nominal.p)))
    values = dict(parameter_values(spec, plant, base))
    if values == base:
        return nominal
    p = np.array([values[name] for name in runtime], dtype=float)
    if all(values[name] == base[name] for name in values if name not in runtime):
        return nominal.with_parameters(p)
    constants = tuple((name, values[name]) for name, _ in spec.parameters)
    rebuilt = NumericModel(build_symbolic(replace(spec, parameters=constants, plant=None)))
    return rebuilt.with_parameters(p)


@dataclass(frozen=True)
class Plant:
    """A plant ready to run: its effects and its dynamics (see the module docstring)."""

    spec: PlantSpec
    model: NumericModel

    def start(self, spec: ModelSpec, n: int, u0: Array) -> PlantRun:
        """The state of one run of ``n`` samples from the input ``u0``."""
        return PlantRun(self.spec, spec, n, np.asarray(u0, dtype=float))


def make_plant(spec: ModelSpec, nominal: NumericModel, plant: PlantSpec | None = None
               ) -> Plant:
    """The plant of ``plant`` (default: the model file's section; ideal without one)."""
    chosen = plant if plant is not None else spec.plant if spec.plant is not None \
        else PlantSpec()
    return Plant(chosen, plant_model(spec, nominal, chosen))


class PlantRun:
    """The input queue and the random draws of one closed loop."""

    def __init__(self, plant: PlantSpec, spec: ModelSpec, n: int, u0: Array) -> None:
        self.noisy = np.array([spec.states.index(s) for s, v in plant.noise if v > 0.0],
                              dtype=int)
        self.noise = noise(plant, spec, n) if len(self.noisy) else None
        self.white = white(plant, spec, n) if any(d.white for d in plant.disturbances) \
            else None
        self.low = np.full(spec.nu, -np.inf)
        self.high = np.full(spec.nu, np.inf)
        for s in plant.saturation:
            i = spec.inputs.index(s.input)
            self.low[i] = -np.inf if s.lower is None else s.lower
            self.high[i] = np.inf if s.upper is None else s.upper
        self.saturated = bool(plant.saturation)
        self.steps = [(spec.inputs.index(d.input), d.step, d.time)
                      for d in plant.disturbances if d.step]
        self.ts = spec.mpc.sample_time
        self.pending: deque[Array] = deque([u0.copy() for _ in range(plant.delay)])

    def measured(self, k: int, x: Array) -> Array:
        """What the controller measures at sample ``k`` of the true state ``x``."""
        if self.noise is None:
            return x
        seen = x.copy()
        seen[self.noisy] += self.noise[k, self.noisy]
        return seen

    def applied(self, k: int, command: Array) -> Array:
        """The input the plant receives over ``[t_k, t_{k+1})`` when the controller returned
        ``command`` at sample ``k``."""
        self.pending.append(np.array(command, dtype=float))
        u = self.pending.popleft()
        if self.saturated:
            u = np.clip(u, self.low, self.high)
        for i, value, start in self.steps:
            if k * self.ts >= start - 1e-9 * self.ts:
                u[i] += value
        if self.white is not None:
            u = u + self.white[k]
        return u
