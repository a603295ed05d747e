"""The table of formulations: the one place a new formulation is registered."""

from __future__ import annotations

from slmpcgen.formulations.base import Formulation
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.condensed_ltv import LtvReferenceController
from slmpcgen.model.spec import Mode

#: Every formulation, by ``mpc.mode``: the one place a new formulation is registered.
FORMULATIONS: dict[Mode, Formulation] = {
    "slmpc": Formulation("condensed", "slmpc", "condensed.c.j2", along_plan=False,
                         reference=lambda spec, model: ReferenceController(spec, model=model)),
    "ltv": Formulation("condensed_ltv", "ltv", "condensed_ltv.c.j2", along_plan=True,
                       reference=lambda spec, model: LtvReferenceController(spec, model=model)),
}


def formulation(mode: Mode) -> Formulation:
    """The registered formulation of ``mode`` (a ``KeyError`` is our bug: the spec checked it)."""
    return FORMULATIONS[mode]
