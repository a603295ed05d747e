"""The table of QP solver backends: the one place a new backend is registered.

A backend is one module that defines a :class:`~slmpcgen.backends.base.SolverBackend`
instance (and its templates) per kind of QP it solves (its ``serves``); listing it in
:data:`_REGISTERED` makes its name a value of ``solver.backend`` and ``--backend``. One name
may serve both kinds (``osqp``: the condensed QP and the stage-wise one), each by an instance
of its own: the name's first registered kind is the one a model file naming the backend and no
``mpc.formulation`` gets. A test registers its own with :func:`register`.
"""

from __future__ import annotations

from slmpcgen.backends.active_set import ACTIVE_SET
from slmpcgen.backends.base import SolverBackend
from slmpcgen.backends.osqp import OSQP
from slmpcgen.backends.osqp_sparse import OSQP_SPARSE
from slmpcgen.backends.riccati_ipm import IPM
from slmpcgen.model.spec import DEFAULT_BACKEND, FormulationKind

#: Every backend by name and kind of QP, in the order ``--backend`` lists the names.
_REGISTERED: dict[tuple[str, FormulationKind], SolverBackend] = {
    (b.name, b.serves): b for b in (OSQP, OSQP_SPARSE, ACTIVE_SET, IPM)}
#: Every backend name with the instance of its first (default) kind, in the order
#: ``--backend`` lists them (what is common to a name's instances: its name, vendor headers).
BACKENDS: dict[str, SolverBackend] = {}
for _chosen in _REGISTERED.values():
    BACKENDS.setdefault(_chosen.name, _chosen)
#: The backend of each kind of formulation when the model file names none.
DEFAULT_BACKENDS: dict[FormulationKind, str] = {"condensed": DEFAULT_BACKEND, "sparse": IPM.name}


def default_backend(kind: FormulationKind) -> str:
    """The backend a model file with ``mpc.formulation: kind`` and no ``solver.backend`` gets."""
    return DEFAULT_BACKENDS[kind]


def kinds(name: str) -> tuple[FormulationKind, ...]:
    """The kinds of QP the backend ``name`` solves, its default first."""
    return tuple(kind for (n, kind) in _REGISTERED if n == name)


def serves(name: str, kind: FormulationKind) -> bool:
    """Whether the backend ``name`` solves the ``kind`` QP."""
    return (name, kind) in _REGISTERED


def backend(name: str, kind: FormulationKind | None = None) -> SolverBackend:
    """The registered backend ``name`` for the ``kind`` QP (default: the name's first kind; a
    ``KeyError`` is our bug: names and pairs are checked where they enter, by the spec and the
    CLI)."""
    if kind is None:
        return BACKENDS[name]
    return _REGISTERED[(name, kind)]


def backend_for(name: str, kind: FormulationKind) -> SolverBackend:
    """``name``'s backend for the ``kind`` QP when it solves that kind, else for its default
    kind (an overriding ``--backend`` on a model of the other kind)."""
    return backend(name, kind if serves(name, kind) else None)


def every_backend() -> tuple[SolverBackend, ...]:
    """Every registered instance (a name serving two kinds: both)."""
    return tuple(_REGISTERED.values())


def register(new: SolverBackend) -> None:
    """Add ``new`` to the table (a name and kind already taken is refused)."""
    if (new.name, new.serves) in _REGISTERED:
        raise ValueError(f"a backend named {new.name!r} solving the {new.serves} QP is "
                         "already registered")
    _REGISTERED[(new.name, new.serves)] = new
    BACKENDS.setdefault(new.name, new)


def unregister(name: str) -> None:
    """Remove a backend :func:`register` added (every kind of it)."""
    for key in [k for k in _REGISTERED if k[0] == name]:
        del _REGISTERED[key]
    del BACKENDS[name]
