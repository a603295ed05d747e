"""slmpcgen: successive-linearization MPC compiler (YAML model in, dependency-free C99 out).

The Python API is :func:`load` (a :class:`~slmpcgen.api.Model`); see ``docs/python-api.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from slmpcgen.api import Model as Model
    from slmpcgen.api import load as load

__all__ = ["Model", "__version__", "load"]


def __getattr__(name: str) -> Any:
    """``slmpcgen.load`` and ``slmpcgen.Model`` are imported on first use, so that importing
    any module of the package does not build the whole pipeline."""
    if name in ("load", "Model"):
        from slmpcgen import api

        return getattr(api, name)
    raise AttributeError(f"module 'slmpcgen' has no attribute {name!r}")
