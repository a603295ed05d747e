"""The one exception of ``slmpcgen bench``, in a module of its own so that every part of the
benchmark can raise it without importing the package that re-exports them all."""

from __future__ import annotations

from slmpcgen.errors import SlmpcgenError


class BenchError(SlmpcgenError):
    """The benchmark cannot run (bad arguments, a folder that does not fit, the harness failed)."""
