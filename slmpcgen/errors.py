"""The exceptions slmpcgen raises on purpose.

Every error a user can cause derives from :class:`SlmpcgenError`; the CLI prints its one-line
message and exits with status 2. Anything else escaping is a bug in slmpcgen, not in the user's
input, and is allowed to show a traceback.

Every message is one line whatever the input: user text quoted in a message (a file name, a
key, a CSV header or field) goes through :func:`escaped` or :func:`quoted`, and the message of
every :class:`SlmpcgenError` passes :func:`one_line` as a last guard.
"""

from __future__ import annotations

from collections.abc import Mapping

#: At most this many characters of one piece of user text are shown in a message.
MAX_SHOWN = 240
#: A whole message is cut to this many characters (a guard: real messages are far shorter).
MAX_MESSAGE = 2000
_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def _cut(text: str, limit: int) -> str:
    """``text``, or its beginning and end joined by ``...`` when longer than ``limit``."""
    if len(text) <= limit:
        return text
    head = max(1, (limit - 3) * 2 // 3)
    tail = max(1, limit - 3 - head)
    return f"{text[:head]}...{text[-tail:]}"


def escaped(text: object, limit: int = MAX_SHOWN) -> str:
    """User text made safe to print inside a one-line message.

    Every character that is not printable (a newline, a tab, the ESC of an ANSI sequence, a
    NUL, U+202E) is shown as its Python escape (``\\n``, ``\\x1b``, ``\\u202e``), so nothing
    can break the line or reach the terminal as a control sequence; text longer than ``limit``
    characters keeps its beginning and end around ``...``. Printable text is unchanged.
    """
    out = []
    for ch in _cut(str(text), limit):
        if ch.isprintable():
            out.append(ch)
        elif ch in _NAMED:
            out.append(_NAMED[ch])
        else:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100 else
                       f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")
    return "".join(out)


def quoted(text: object, limit: int = MAX_SHOWN) -> str:
    """User text in single quotes (``'dpsi'``), escaped and cut as by :func:`escaped`."""
    return f"'{escaped(text, limit)}'"


def value_kind(value: object) -> str:
    """What a parsed YAML value is, for a message: ``null``, ``a boolean``, ``the text 'x'``
    (quoted and cut at 40 characters), ``the number 3``, ``a list``, ``a mapping``."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return f"the text {quoted(value, 40)}"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


def one_line(message: str) -> str:
    """A whole message as one printable line of at most :data:`MAX_MESSAGE` characters."""
    return escaped(message, MAX_MESSAGE)


class SlmpcgenError(Exception):
    """Base of all errors caused by user input or the user's environment.

    ``str()`` of it is always one printable line (:func:`one_line`), whatever text the message
    quotes.
    """

    def __str__(self) -> str:
        return one_line(super().__str__())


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
        where = f"{escaped(file)}: {escaped(key)}" if key else escaped(file)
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
