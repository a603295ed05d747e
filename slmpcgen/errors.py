"""The exceptions slmpcgen raises on purpose.

Every error a user can cause derives from :class:`SlmpcgenError`; the CLI prints its one-line
message and exits with status 2. Anything else escaping is a bug in slmpcgen, not in the user's
input, and is allowed to show a traceback.
"""

from __future__ import annotations


class SlmpcgenError(Exception):
    """Base of all errors caused by user input or the user's environment."""


class ModelFileError(SlmpcgenError):
    """A model file is malformed: names the file, the key path and the reason.

    Parameters
    ----------
    file
        The model file as the user named it.
    key
        Dotted key path inside the file (``dynamics.psi``), or ``""`` for the whole file.
    reason
        What is wrong, in one sentence without a trailing period.
    """

    def __init__(self, file: str, key: str, reason: str) -> None:
        self.file = file
        self.key = key
        self.reason = reason
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {reason}")


class ExpressionError(SlmpcgenError):
    """An expression string is not in the accepted grammar (raised without file context).

    The spec loader catches it and re-raises a :class:`ModelFileError` with the file and key.
    """


class ReferenceFileError(SlmpcgenError):
    """A reference trajectory CSV is malformed or does not match the model's outputs."""


class SimulationError(SlmpcgenError):
    """The closed-loop simulation cannot continue (for example the plant integration failed)."""


class BuildError(SlmpcgenError):
    """The C compiler rejected generated code, or the built extension could not be loaded.

    The message is the first error line the compiler printed, not its whole output.
    """
