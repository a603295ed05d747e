"""What a QP formulation of the generated C is: one frozen interface, implemented once per
formulation and registered in :data:`slmpcgen.formulations.registry.FORMULATIONS`.

A formulation turns the linearized model into the QP every backend solves: its condensing
template defines ``<p>_condense(ws, x, r)``, which leaves ``P_x`` (the packed upper triangle),
``q``, ``l``, ``u`` and the constraint blocks in the workspace, in the row layout of
:mod:`slmpcgen.formulations.layout`; its numpy reference computes the same QP and closes the
loop in Python (:mod:`slmpcgen.tools.simulate`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from slmpcgen.codegen.workspace import Member, ints, reals
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.sparse import stage_data_members
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import FormulationKind, Mode, ModelSpec

if TYPE_CHECKING:  # a Protocol of the closed loop: tools depend on formulations, not back
    from slmpcgen.tools.simulate import Controller


@dataclass(frozen=True)
class Formulation:
    """One QP formulation (``mpc.mode`` in the model file)."""

    #: Its name (the manifest's ``formulation``).
    name: str
    #: ``mpc.mode`` and the ``--mode`` option's value.
    mode: Mode
    #: The template of ``<p>_condense.c``.
    condense_template: str
    #: The model is linearized on every interval along the shifted previous plan (templates
    #: test this capability, never a mode's name).
    along_plan: bool
    #: The numpy reference controller of this formulation.
    reference: Callable[[ModelSpec, NumericModel], Controller]
    #: ``mpc.formulation``: the QP its backends solve (a backend's ``serves``).
    kind: FormulationKind = "condensed"
    #: Each step iterates the along-plan QP at the same measurement (mode sqp: Gauss-Newton
    #: SQP, up to ``mpc.sqp_iterations``).
    iterates: bool = False

    def blocks(self, horizon: int) -> int:
        """Output and constraint blocks in ``ybl`` and ``gbl``: one per lag (Toeplitz), or one
        per step and earlier increment along a plan (none in the sparse formulation)."""
        if self.kind == "sparse":
            return 0
        return horizon * (horizon + 1) // 2 if self.along_plan else horizon

    def block_of(self, i: int, l: int) -> int:
        """The block of step ``i = 1..N`` and increment ``l < i`` (``<P>_BLOCK_OF`` of
        ``<p>_data.h``): by lag ``i - 1 - l``, or along a plan ``(i - 1) i / 2 + l``."""
        return (i - 1) * i // 2 + l if self.along_plan else i - 1 - l

    def scratch(self, prefix: str,
                layout: QpLayout) -> tuple[tuple[str, tuple[Member, ...]], ...]:
        """Its work that only the condensing uses, in the workspace's scratch union (the step
        responses and free response of one linearization; along a plan they are members, as
        every interval's are kept, and this group is left unused)."""
        nx, nu, n = layout.nx, layout.nu, layout.horizon
        t = f"{prefix}_real"
        nz = nx + nu
        rk4 = (("rk4", (Member(t, "state", nx, "RK4: the state"),
                        Member(t, "point", nx, "RK4: a stage's point"),
                        Member(t, "k", nx, "RK4: a stage's slope"),
                        Member(t, "acc", nx, "RK4: the weighted slopes"),
                        Member(t, "sens", nx * nz, "RK4: d state / d [x0; u]"),
                        Member(t, "dpoint", nx * nz, "RK4: d point / d [x0; u]"),
                        Member(t, "dk", nx * nz, "RK4: d slope / d [x0; u]"),
                        Member(t, "dacc", nx * nz, "RK4: their weighted sum"))),) \
            if self.along_plan and layout.integrator == "rk4" else ()
        if self.kind == "sparse":  # its stage data are members (see members)
            return rk4
        return (("condense", (Member(t, "gamma", n * nx * nu,
                                     "step responses Gamma_j, j = 0..N-1"),
                              Member(t, "xfree", n * nx, "free response x_{k+1..k+N}"))),
                *rk4)

    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        """Its own arrays of the workspace (reals, then ints): the sparse formulation's stage
        data (one stage, or one per interval along a plan), and along a plan the plan and the
        operating points (the condensed one also every interval's matrices and the blocks'
        work; the stage-wise one keeps its intervals' matrices in the stage data, and the
        plan's predicted states)."""
        nx, nu, n = layout.nx, layout.nu, layout.horizon
        ny, ng = layout.ny, layout.ng
        if self.kind == "sparse":
            stages = stage_data_members(prefix, layout, n if self.along_plan else 1)
            if not self.along_plan:
                return stages
            return stages + reals(prefix, [
                ("plan_u", n * nu, "LTV: the last solution's inputs u_k .. u_{k+N-1}"),
                ("plan_x", nx, "LTV: the state they predict at k+1 (the next first operating "
                 "state)"),
                ("xbar", n * nx, "LTV: the intervals' operating states"),
                ("ubar", n * nu, "LTV: the intervals' operating inputs"),
                ("plan_xs", n * nx, "LTV: the states its stages predict at k+1 .. k+N (the "
                 "next operating states)"),
            ]) + self._plan_flags()
        if not self.along_plan:
            return ()
        return reals(prefix, [
            ("plan_u", n * nu, "LTV: the last solution's inputs u_k .. u_{k+N-1}"),
            ("plan_x", nx, "LTV: the state they predict at k+1 (the next first operating state)"),
            ("xbar", n * nx, "LTV: the intervals' operating states"),
            ("ubar", n * nu, "LTV: the intervals' operating inputs"),
            ("gamma", n * nx * nu, "LTV: one block row of d x / d du"),
            ("xfree", n * nx, "LTV: free response x_{k+1..k+N}"),
            ("tmp", n * nx * nu, "LTV: the next block row of d x / d du"),
            ("ad", n * nx * nx, "LTV: every interval's A_d, for the feedback"),
            ("bd", n * nx * nu, "LTV: every interval's B_d"),
            ("kd", n * nx, "LTV: every interval's K_d"),
            ("cy", n * ny * nx, "LTV: every interval's C_c"),
            ("dy", n * ny * nu, "LTV: every interval's D_c"),
            ("yc", n * ny, "LTV: every interval's y_c"),
            ("cg", n * ng * nx, "LTV: every interval's G_c"),
            ("hg", n * ng * nu, "LTV: every interval's H_c"),
            ("gc", n * ng, "LTV: every interval's g_c"),
        ]) + self._plan_flags()

    def _plan_flags(self) -> tuple[Member, ...]:
        """The ints of a formulation along a plan."""
        return ints([("plan_warm", 1, "LTV: 1 when plan_u holds a plan"),
                     ("prepared", 1, "LTV: 1 when prepare left this step's QP parts, < 0 its "
                      "error, 0 none")]) + (ints([
                         ("plan_shift", 1, "SQP: 1 when the plan is the previous step's (shift "
                          "it)"),
                         ("sqp_iterations", 1, "SQP: the iterations the last step ran")])
                         if self.iterates else ())
