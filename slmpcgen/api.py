"""The Python API: the commands' work for scripts and notebooks, with numpy arrays in and out.

::

    import slmpcgen

    model = slmpcgen.load("examples/cartpole.yaml")      # the validated model file
    c = model.build("generated/cartpole")               # generate, compile and load the C
    u = c.step(x, preview).u                            # one control step (and every stage)
    run = model.simulate(controller=c, duration=2.0)    # closed loop against the plant
    run.t, run.x, run.u, run.metrics.rmse               # arrays and the metrics

Everything here calls the same functions as ``slmpcgen build``, ``simulate`` and ``validate``;
an input error raises the same :class:`~slmpcgen.errors.SlmpcgenError` (its message is the
one line the CLI prints).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from slmpcgen.arrays import Array
from slmpcgen.codegen.creal import PRECISIONS
from slmpcgen.codegen.emit import Generated, generate
from slmpcgen.formulations.choice import resolve
from slmpcgen.formulations.registry import formulation as formulation_of
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.plant import PlantSpec
from slmpcgen.model.spec import Backend, Mode, ModelSpec, Precision, load_spec
from slmpcgen.model.symbolic import SymbolicModel, build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.plant import make_plant
from slmpcgen.tools.simulate import (
    Controller,
    SimulationResult,
    find_reference,
    load_reference,
    simulate,
)


@dataclass(frozen=True)
class Model:
    """A validated model file and what slmpcgen makes of it (see the module docstring)."""

    spec: ModelSpec
    #: Temporary folders of controllers built without a folder, kept as long as the model.
    _scratch: list[tempfile.TemporaryDirectory[str]] = field(
        default_factory=list, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @cached_property
    def symbolic(self) -> SymbolicModel:
        """The sympy model: dynamics, outputs, constraint functions and their Jacobians."""
        return build_symbolic(self.spec)

    @cached_property
    def numeric(self) -> NumericModel:
        """The numpy model (``dynamics(x, u)``, ``outputs(x, u)``, ...)."""
        return NumericModel(self.symbolic)

    def initial_conditions(self) -> tuple[Array, Array]:
        """The model file's ``simulation`` initial state and input."""
        return initial_conditions(self.spec)

    def generate(self, folder: str | Path, backend: Backend | None = None,
                 precision: Precision | None = None, mode: Mode | None = None) -> Generated:
        """``slmpcgen build``: write the C controller into ``folder`` (the model file's
        backend, precision and mode unless given)."""
        real = None if precision is None else PRECISIONS[precision]
        return generate(self.spec, Path(folder), real=real, backend=backend, mode=mode)

    def build(self, folder: str | Path | None = None, backend: Backend | None = None,
              precision: Precision | None = None,
              mode: Mode | None = None) -> GeneratedController:
        """Generate the C controller into ``folder`` (a temporary folder when ``None``),
        compile it and load it: every stage of the step is a method of the result."""
        if folder is None:
            scratch = tempfile.TemporaryDirectory(prefix=f"slmpcgen-{self.name}-")
            self._scratch.append(scratch)
            folder = Path(scratch.name) / self.name
        made = self.generate(folder, backend, precision, mode)
        return GeneratedController(made.folder, made.folder.parent / f"{self.name}-build")

    def reference_controller(self, mode: Mode | None = None) -> Controller:
        """The numpy reference controller of the formulation (``mpc.mode`` unless given)."""
        kind = resolve(self.spec).mpc.formulation  # mpc.formulation: auto chosen
        return formulation_of(mode or self.spec.mpc.mode, kind).reference(self.spec, self.numeric)

    def simulate(self, reference: str | Path | None = None,
                 controller: Controller | None = None, duration: float | None = None,
                 hold_last: bool = False, plant: PlantSpec | None = None) -> SimulationResult:
        """``slmpcgen simulate``: the closed loop against the nonlinear plant, from the
        ``simulation`` initial conditions, with ``controller`` (the numpy reference when
        ``None``) on ``reference`` (default: the model file's sibling reference CSV); the
        plant's effects are ``plant``'s (default: the model file's ``plant`` section)."""
        path = find_reference(self.spec.file, self.spec, reference)
        ref = load_reference(path, self.spec, duration, hold_last)
        chosen = controller if controller is not None else self.reference_controller()
        x0, u0 = self.initial_conditions()
        return simulate(self.spec, self.numeric, chosen, ref, x0, u0,
                        plant=make_plant(self.spec, self.numeric, plant))


def load(path: str | Path) -> Model:
    """Read and validate a model file (``slmpcgen check`` without the printing)."""
    return Model(load_spec(path))
