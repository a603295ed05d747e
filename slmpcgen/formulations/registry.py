"""The table of formulations: the one place a new formulation is registered."""

from __future__ import annotations

from slmpcgen.formulations.base import Formulation
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import LtvReferenceController
from slmpcgen.formulations.condensed_sqp import SqpReferenceController
from slmpcgen.formulations.sparse import SparseAlongPlan, SparseReferenceController
from slmpcgen.model.spec import FormulationKind, Mode

#: Every formulation, by its name (the manifest's ``formulation``).
FORMULATIONS: dict[str, Formulation] = {f.name: f for f in (
    Formulation("condensed", "slmpc", "condensed.c.j2", along_plan=False,
                reference=lambda spec, model: ReferenceController(spec, model=model)),
    Formulation("condensed_ltv", "ltv", "condensed_ltv.c.j2", along_plan=True,
                reference=lambda spec, model: LtvReferenceController(spec, model=model)),
    Formulation("condensed_sqp", "sqp", "condensed_ltv.c.j2", along_plan=True,
                reference=lambda spec, model: SqpReferenceController(spec, model=model),
                iterates=True),
    Formulation("sparse", "slmpc", "sparse.c.j2", along_plan=False,
                reference=lambda spec, model: SparseReferenceController(spec, model=model),
                kind="sparse"),
    Formulation("sparse_ltv", "ltv", "sparse.c.j2", along_plan=True,
                reference=lambda spec, model: LtvReferenceController(
                    spec, model=model, along=SparseAlongPlan), kind="sparse"),
    Formulation("sparse_sqp", "sqp", "sparse.c.j2", along_plan=True,
                reference=lambda spec, model: SqpReferenceController(
                    spec, model=model, along=SparseAlongPlan), kind="sparse", iterates=True),
)}


def formulation(mode: Mode, kind: FormulationKind = "condensed") -> Formulation:
    """The registered formulation of ``mode`` and ``kind`` (a ``KeyError`` is our bug: the spec
    checked the pair)."""
    for chosen in FORMULATIONS.values():
        if chosen.mode == mode and chosen.kind == kind:
            return chosen
    raise KeyError((mode, kind))


def has_formulation(mode: Mode, kind: FormulationKind) -> bool:
    """Whether a formulation of ``mode`` and ``kind`` is registered."""
    return any(f.mode == mode and f.kind == kind for f in FORMULATIONS.values())


def named(name: str) -> Formulation:
    """The formulation a manifest names."""
    return FORMULATIONS[name]
