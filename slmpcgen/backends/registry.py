"""The table of QP solver backends: the one place a new backend is registered.

A backend is one module that defines a :class:`~slmpcgen.backends.base.SolverBackend`
instance (and its templates); listing it in :data:`BACKENDS` makes it a value of
``solver.backend`` and ``--backend``. A test registers its own with :func:`register`.
"""

from __future__ import annotations

from slmpcgen.backends.active_set import ACTIVE_SET
from slmpcgen.backends.base import SolverBackend
from slmpcgen.backends.osqp import OSQP
from slmpcgen.backends.riccati_ipm import IPM
from slmpcgen.model.spec import DEFAULT_BACKEND, FormulationKind

#: Every backend by name, in the order ``--backend`` lists them.
BACKENDS: dict[str, SolverBackend] = {b.name: b for b in (OSQP, ACTIVE_SET, IPM)}
#: The backend of each kind of formulation when the model file names none.
DEFAULT_BACKENDS: dict[FormulationKind, str] = {"condensed": DEFAULT_BACKEND, "sparse": IPM.name}


def default_backend(kind: FormulationKind) -> str:
    """The backend a model file with ``mpc.formulation: kind`` and no ``solver.backend`` gets."""
    return DEFAULT_BACKENDS[kind]


def backend(name: str) -> SolverBackend:
    """The registered backend ``name`` (a ``KeyError`` is our bug: names are checked where
    they enter, by the spec and the CLI)."""
    return BACKENDS[name]


def register(new: SolverBackend) -> None:
    """Add ``new`` to the table (a name already taken is refused)."""
    if new.name in BACKENDS:
        raise ValueError(f"a backend named {new.name!r} is already registered")
    BACKENDS[new.name] = new


def unregister(name: str) -> None:
    """Remove a backend :func:`register` added."""
    del BACKENDS[name]
