"""What is validated: :class:`Subject`, a compiled generated controller with the reference and
the model it must agree with, and whether a generated folder is the build of a model file as
it is now (its manifest, :func:`folder_mismatch`)."""

from __future__ import annotations

from pathlib import Path

from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.manifest import Mismatch, mismatch
from slmpcgen.codegen.output import OutputError
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import LtvReferenceController
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.sparse import SparseReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.validate.tolerance import ValidationUsageError


class Subject:
    """A compiled generated controller and the reference of the model it was built from.

    Parameters
    ----------
    spec
        The model the folder was generated from (:func:`folder_mismatch` tells).
    controller
        The generated folder, compiled.
    model
        The reference model of ``spec`` (built when omitted).
    """

    def __init__(self, spec: ModelSpec, controller: GeneratedController,
                 model: NumericModel | None = None) -> None:
        self.spec = spec
        self.c = controller
        self.model = model if model is not None else NumericModel(build_symbolic(spec))
        self.layout: QpLayout = make_layout(spec, self.model)
        self.p_mask = self.layout.p_pattern()
        self.a_mask = self.layout.a_pattern()
        #: The condensed reference of the build's formulation: along a plan (modes ltv and
        #: sqp) its QP is the LTV one, from the cold start a reset leaves.
        self.reference: ReferenceController | LtvReferenceController = (
            LtvReferenceController(spec, model=self.model)
            if controller.formulation.along_plan
            else ReferenceController(spec, model=self.model))
        #: The sparse formulation (its qp and solver stages are the stage-wise ones).
        self.sparse = controller.formulation.kind == "sparse"
        self.sparse_reference = SparseReferenceController(spec, model=self.model)
        self.real: Real = controller.real
        sizes = (controller.nx, controller.nu, controller.ny, controller.ng, controller.horizon)
        wanted = (spec.nx, spec.nu, spec.ny, len(spec.constraints), spec.mpc.horizon)
        if controller.prefix != spec.name or sizes != wanted:
            raise ValidationUsageError(
                f"the generated controller {controller.prefix} (nx, nu, ny, ng, N = {sizes}) is "
                f"not that of the model {spec.name} ({wanted})")


# --------------------------------------------------------------------------- the folder


def folder_mismatch(spec: ModelSpec, folder: Path) -> Mismatch | None:
    """Why the generated ``folder`` is not the build of ``spec``'s model file as it is now, or
    ``None``: the one staleness rule, read from the folder's manifest
    (:func:`slmpcgen.codegen.manifest.mismatch`).

    Raises
    ------
    ValidationUsageError
        ``folder`` is missing, or carries no manifest of ``slmpcgen build``.
    """
    if not folder.is_dir():
        raise ValidationUsageError(f"{folder}: no such folder")
    try:
        return mismatch(spec, folder)
    except OutputError as exc:
        raise ValidationUsageError(str(exc)) from None
