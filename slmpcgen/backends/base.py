"""What a QP solver backend of the generated C is: one frozen interface, implemented once per
backend module and registered in :data:`slmpcgen.backends.registry.BACKENDS`.

A backend's C (its templates) defines ``<p>_solver_reset(ws)`` and ``<p>_solve(ws)``: the
latter solves the QP the formulation left in the workspace (``P_x``, ``q``, ``l``, ``u`` and the
constraint blocks) into ``ws->du``, ``ws->solver_status`` and ``ws->iterations``, and returns
``<P>_OK``, ``<P>_WARN_NOT_SOLVED`` or ``<P>_ERR_SOLVER``. Everything else the rest of slmpcgen
needs to know of it is declared here: the files it adds to a controller's folder, its
workspace members, its part of the emission context, the size of its work, the text the header
says of it, how a test reads its constraint matrix back, and the reference solver ``slmpcgen
validate`` compares its solutions with.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Protocol

from slmpcgen.arrays import Array
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.workspace import Member
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.stages import CondensedQP, StageQP, StageSolver
from slmpcgen.model.spec import FormulationKind, ModelSpec
from slmpcgen.model.symbolic import SymbolicModel


@dataclass(frozen=True)
class OutputFile:
    """One file a template becomes: ``name`` with ``{p}`` for the model's prefix; ``source``
    when it is a C source of ours (compiled with the strict flags)."""

    template: str
    name: str
    source: bool = False


@dataclass(frozen=True)
class VendorSource:
    """A third-party C source a backend ships in the folder (relative path, ``{p}`` for the
    prefix) and the warning silencers it alone is compiled with."""

    path: str
    flags: str = ""


class ConstraintAccess(Enum):
    """How the C's constraint matrix ``A`` of the QP in the workspace is read back by tests and
    by ``slmpcgen validate`` (it is never rebuilt in Python)."""

    #: ``<p>_qp_a_row(ws, i, a)`` gives row ``i``, ``<p>_qp_a_product(ws, x, ax)`` ``A x``.
    OPERATOR = "operator"
    #: ``<p>_solve`` writes A's CSC values (the structural pattern) into ``ws->A_x``.
    CSC_AFTER_SOLVE = "csc_after_solve"
    #: The backend solves QPs without rows only (it refuses a model with any).
    NONE = "none"
    #: The sparse formulation's rows: the stage data ``drow``, ``dlo``, ``dhi`` in the
    #: workspace (one stage's rows, the same at every stage).
    STAGEWISE = "stagewise"


@dataclass(frozen=True)
class ReferenceSolution:
    """A reference solver's answer on one QP: what it said (for messages), the C step status
    it implies (``solved``, ``warn_not_solved`` or ``err_solver``), its iterations and its
    solution (``None`` when it has none)."""

    said: str
    status: str
    iterations: int
    du: Array | None


class ReferenceSolver(Protocol):
    """The solver ``slmpcgen validate`` compares one compiled library's solutions with: the
    same algorithm as the generated C (a numpy twin, or the library the C was generated
    from), given the QPs that library solves, in order."""

    def solve(self, qp: CondensedQP) -> ReferenceSolution:
        """Solve ``qp`` as the C does from its state after its last solve."""
        ...

    def follow(self, qp: CondensedQP) -> None:
        """The C solved ``qp`` outside a comparison (a solver with state follows it)."""
        ...


class NoCondensedSolver:
    """The condensed :class:`ReferenceSolver` of a backend that solves stage-wise QPs only:
    asked to solve a condensed QP, it is our bug."""

    def solve(self, qp: CondensedQP) -> ReferenceSolution:
        raise TypeError(f"{type(self).__name__}: this backend solves stage-wise QPs "
                        "(solve_stage)")

    def follow(self, qp: CondensedQP) -> None:
        """Nothing to follow."""


class StageReferenceSolver(Protocol):
    """The solver ``slmpcgen validate`` compares a sparse build's solutions with: the same
    algorithm as the generated C, given the C's own stage-wise QPs, each after a reset."""

    def solve_stage(self, qp: StageQP) -> ReferenceSolution:
        """Solve ``qp`` as the C does after ``<p>_init`` or a reset (its cold start)."""
        ...


@dataclass(frozen=True)
class BackendBuild:
    """What a backend is given to emit one controller."""

    spec: ModelSpec
    model: SymbolicModel
    layout: QpLayout
    real: Real


@dataclass(frozen=True)
class SolverBackend(ABC):
    """One QP solver backend of the generated C (see the module docstring).

    Data fields say what is fixed; the methods compute what depends on the model. A backend
    is a frozen instance registered once; nothing of it changes at run time.
    """

    #: ``solver.backend`` in the model file, and the ``--backend`` option's value.
    name: str
    #: How the header names the method, completing "...condenses the QP in input increments
    #: over the horizon and solves it with ...".
    summary: str
    #: Its templates and the files they become, written after the controller's own.
    files: tuple[OutputFile, ...]
    #: What the header says of the number of controllers a program may hold.
    instances: str
    #: The comments of the workspace's ``solver_status`` and ``iterations``.
    status_comment: str
    iterations_comment: str
    #: How its constraint matrix is read back (:class:`ConstraintAccess`).
    constraint_access: ConstraintAccess
    #: The folder of its templates when they are not the package's (a test's backend).
    template_folder: Path | None = None
    #: A template the header includes inside its cffi API section (extra declarations).
    header_template: str | None = None
    #: The third-party library it ships (its name in the build files), or "".
    vendor: str = ""
    #: Include folders of its vendor sources, relative to the generated folder.
    include_dirs: tuple[str, ...] = ()
    #: Its vendor's header names (without ``.h``): a model named like one is refused, its
    #: ``<name>.h`` would shadow that header on the include path.
    headers: frozenset[str] = frozenset()
    #: The sentence the header adds after the condensing's, or "".
    condense_note: str = ""
    #: ``validate``: the reference solver follows the double C iteration for iteration.
    exact_iterations: bool = False
    #: ``validate``: the float build may stop at its iteration limit where double solves.
    float_may_stop_early: bool = False
    #: The kind of formulation whose QP it solves (``mpc.formulation``): ``condensed`` (the
    #: dense QP in increments) or ``sparse`` (the stage-wise QP). A name solving both is two
    #: instances, one per kind (the registry's table is by name and kind).
    serves: FormulationKind = "condensed"
    #: Its C has ``<p>_solver_prepare(ws)``, the part of a solve that needs only ``P`` (run by
    #: ``<p>_prepare`` along a plan), and ``<p>_solve_prepared(ws)``, the rest; ``<p>_solve`` is
    #: the two. Without it ``<p>_solve`` is all of a solve, in the feedback.
    prepares: bool = False
    #: A backend of the sparse formulation: the workspace member holding the last solution's
    #: stages ``z_1 .. z_N`` (``<P>_SZ`` each), from which a plan keeps its predicted states.
    stage_states: str = ""

    @abstractmethod
    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        """Its arrays of the workspace struct, reals then ints (``P_x`` included: its size
        is the backend's)."""

    @abstractmethod
    def context(self, build: BackendBuild) -> Mapping[str, object]:
        """The variables its own templates use besides the controller's context."""

    @abstractmethod
    def reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                         layout: QpLayout) -> ReferenceSolver:
        """A reference solver for one compiled library, in its state after ``<p>_init``."""

    def refuse(self, spec: ModelSpec, layout: QpLayout) -> tuple[str, str] | None:
        """``(key, reason)`` when it cannot serve this model (the model file's error)."""
        return None

    def stage_reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                               layout: QpLayout) -> StageReferenceSolver | None:
        """A backend of the sparse formulation: ``validate``'s reference for one compiled
        library, in its state after ``<p>_init`` (``None``: it has none)."""
        return None

    def stage_solver(self, spec: ModelSpec, layout: QpLayout) -> StageSolver | None:
        """A backend of the sparse formulation: the QP solver of its numpy reference
        controller (``None``: the interior-point twin's)."""
        return None

    def includes(self, prefix: str) -> tuple[str, ...]:
        """Headers the controller's header includes (for the types of its opaque fields)."""
        return ()

    def opaque_fields(self, prefix: str) -> tuple[tuple[str, str, str], ...]:
        """``(ctype, name, comment)`` of its work in the workspace's scratch union."""
        return ()

    def work_bytes(self, layout: QpLayout, real: Real) -> int:
        """sizeof of its opaque fields (the largest), padding included."""
        return 0

    def vendor_sources(self, real: Real) -> tuple[VendorSource, ...]:
        """Third-party C sources it ships in the folder."""
        return ()

    def write_vendor(self, build: BackendBuild, stage: Path) -> tuple[tuple[Path, ...], int]:
        """Write its third-party files into ``stage`` (the staging folder): the files written
        and the bytes of their static data."""
        return (), 0

    def solver_bytes(self, folder: Path, prefix: str, real: Real) -> int:
        """The static data bytes of its vendor files in a generated folder."""
        return 0
