"""Reading a model file's YAML safely: plain data only, bounded size, no aliases, no duplicates.

PyYAML's ``SafeLoader`` constructs only plain data, but it still accepts anchors and aliases (a
"billion laughs" file expands to gigabytes when walked), silently keeps the last of duplicate keys
(two ``dynamics`` entries for one state would go unnoticed) and reads scalars as YAML 1.1 does
(``1e-3`` is text, ``010`` is octal 8, ``on`` is true, ``1:30`` is 90). This loader refuses the
first two and reads YAML 1.2 (core schema):

* plain scalars resolve as YAML 1.2: ``true``/``false`` (three spellings each), decimal, ``0o``
  and ``0x`` integers, ``1e-3``-style floats, ``.inf``, ``.nan``, null; anything else is text;
* a plain scalar YAML 1.1 reads as a boolean or number of another value (``on``, ``yes``,
  ``010``, ``1_000``, ``0b11``, ``1:30``) is refused, so the file means the same to any YAML tool;
* the only explicit tags are the core ones (``!!str``, ``!!int``, ``!!float``, ``!!bool``,
  ``!!null``, ``!!seq``, ``!!map``), on a value of their YAML 1.2 form; every other tag
  (``!!binary``, ``!!set``, ``!!timestamp``, ``!!python/...``, local ``!x``) is refused.

Every refusal is a :class:`ModelFileError` naming the key; the file itself is read with a bounded
read (:func:`read_limited`), never trusting ``stat`` alone.
"""

from __future__ import annotations

import math
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from slmpcgen.errors import ModelFileError, SlmpcgenError, escaped, quoted

#: A model file is a few kilobytes; anything this large is not a model file.
MAX_FILE_BYTES = 1_000_000
MAX_NESTING = 20
#: A double has at most 309 integer digits; longer integer scalars are refused unread.
MAX_INT_CHARS = 400
_CORE = "tag:yaml.org,2002:"
_STR_TAG = _CORE + "str"
_INT_TAG = _CORE + "int"
_FLOAT_TAG = _CORE + "float"
_BOOL_TAG = _CORE + "bool"
_NULL_TAG = _CORE + "null"
_SEQ_TAG = _CORE + "seq"
_MAP_TAG = _CORE + "map"

# The YAML 1.2 core schema's forms (https://yaml.org/spec/1.2.2/#1032-tag-resolution).
_BOOL_12 = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_NULL_12 = re.compile(r"^(?:~|null|Null|NULL|)$")
_INT_12 = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT_12 = re.compile(
    r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
#: Explicit tags a model file may carry: the kind of node each belongs on, and its form.
_ALLOWED_TAGS: dict[str, tuple[type[yaml.Node], re.Pattern[str] | None]] = {
    _STR_TAG: (yaml.ScalarNode, None),
    _INT_TAG: (yaml.ScalarNode, _INT_12),
    _FLOAT_TAG: (yaml.ScalarNode, _FLOAT_12),
    _BOOL_TAG: (yaml.ScalarNode, _BOOL_12),
    _NULL_TAG: (yaml.ScalarNode, _NULL_12),
    _SEQ_TAG: (yaml.SequenceNode, None),
    _MAP_TAG: (yaml.MappingNode, None),
}
_KIND = {yaml.ScalarNode: "a single value", yaml.SequenceNode: "a list",
         yaml.MappingNode: "a mapping"}
#: How YAML 1.1 (PyYAML's own resolver) reads a plain scalar, to refuse where it disagrees.
_YAML11 = yaml.resolver.Resolver()
_YAML11_VALUES = yaml.constructor.SafeConstructor()
_YAML11_NUMBERS = {_BOOL_TAG: "a boolean", _INT_TAG: "a number", _FLOAT_TAG: "a number"}


def _short_tag(tag: str) -> str:
    return "!!" + tag[len(_CORE):] if tag.startswith(_CORE) else tag


def read_limited(path: Path, limit: int, what: str,
                 fail: Callable[[str], SlmpcgenError]) -> bytes:
    """The bytes of the regular file ``path``, refusing anything that is not one or is larger.

    A FIFO, a device (``/dev/zero``), a socket or a folder is refused before it is read (a FIFO
    is opened without blocking), and the read itself stops after ``limit + 1`` bytes, so a file
    whose size ``stat`` misreports (``/proc/kallsyms`` says 0) or that grows while it is read
    cannot exhaust memory.
    ``fail(reason)`` makes the error; ``what`` names the kind of file (``a model file``).
    """
    try:
        info = os.stat(path)
    except OSError as exc:
        raise fail(f"cannot read file ({exc.strerror})") from None
    except ValueError:  # an embedded NUL in the name
        raise fail("cannot read file (the name has a NUL character)") from None
    _require_regular(info, fail)
    if info.st_size > limit:
        raise fail(f"file is {info.st_size} bytes, more than the {limit} {what} may have")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | \
        getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise fail(f"cannot read file ({exc.strerror})") from None
    try:
        _require_regular(os.fstat(fd), fail)  # replaced since the stat above
        chunks: list[bytes] = []
        total = 0
        while total <= limit:  # at most limit + 64 KiB in all (aligned reads: /proc files)
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as exc:
        raise fail(f"cannot read file ({exc.strerror})") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > limit:
        raise fail(f"file has more than the {limit} bytes {what} may have")
    return data


def _require_regular(info: os.stat_result, fail: Callable[[str], SlmpcgenError]) -> None:
    mode = info.st_mode
    if stat.S_ISREG(mode):
        return
    kind = ("a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
            else "a character device" if stat.S_ISCHR(mode)
            else "a block device" if stat.S_ISBLK(mode)
            else "a socket" if stat.S_ISSOCK(mode) else "not a file")
    raise fail(f"not a regular file ({kind})")


class _Loader(yaml.SafeLoader):  # type: ignore[misc]
    """SafeLoader without aliases, duplicate keys or tags beyond the core ones, reading YAML 1.2."""

    def __init__(self, stream: str, file: str) -> None:
        super().__init__(stream)
        self.file = file
        self.depth = 0
        #: The tag written in the file on each node (``id(node)``), None when it has none.
        self.written: dict[int, str | None] = {}

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise ModelFileError(
                self.file, "", f"line {event.start_mark.line + 1}: YAML aliases are not allowed")
        event = self.peek_event()
        if getattr(event, "anchor", None) is not None:
            raise ModelFileError(
                self.file, "", f"line {event.start_mark.line + 1}: YAML anchors are not allowed")
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise ModelFileError(
                self.file, "", f"line {event.start_mark.line + 1}: nested more than "
                f"{MAX_NESTING} levels deep")
        try:
            node = super().compose_node(parent, index)
        finally:
            self.depth -= 1
        self.written[id(node)] = getattr(event, "tag", None)
        return node

    def construct_document(self, node: Any) -> Any:
        self._check(node, "", key=False)
        return super().construct_document(node)

    def _check(self, node: Any, path: str, key: bool) -> None:
        """Refuse tags, YAML 1.1 look-alikes, keys that are not one-line text, duplicate keys and
        overlong integers.

        Runs on the composed node tree (no aliases, so a tree of bounded depth) before anything
        is constructed, so each error can name the dotted key path of the offending entry
        (``path``; for a mapping key, the path of its mapping).
        """
        line = node.start_mark.line + 1
        written = self.written.get(id(node))
        if isinstance(node, yaml.ScalarNode) and written == "!":
            node.tag = _STR_TAG  # the non-specific tag is text (PyYAML would resolve it)
        elif written is not None and written != "!":
            self._check_tag(node, written, path, line)
        if isinstance(node, yaml.ScalarNode) and node.tag == _INT_TAG and \
                len(node.value) > MAX_INT_CHARS:
            # Python refuses to convert decimal text of more than 4300 digits (ValueError).
            raise ModelFileError(self.file, path, f"line {line}: integer "
                                 f"with more than {MAX_INT_CHARS} digits")
        if isinstance(node, yaml.ScalarNode) and (written not in (None, "!") or
                                                  node.style is None):
            self._check_yaml11(node, path, line, key, explicit=written is not None)
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key_node, value_node in node.value:
                self._check(key_node, path, key=True)
                line = key_node.start_mark.line + 1
                if not isinstance(key_node, yaml.ScalarNode):
                    raise ModelFileError(self.file, path, f"line {line}: a list or mapping "
                                         "as key is not a name")
                name = key_node.value
                if key_node.tag != _STR_TAG or not name.isprintable():
                    raise ModelFileError(self.file, path, f"line {line}: key {quoted(name)} is "
                                         "not a name")
                child = f"{path}.{name}" if path else name
                if name in seen:
                    raise ModelFileError(self.file, child, f"line {line}: duplicate key")
                seen.add(name)
                self._check(value_node, child, key=False)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self._check(item, f"{path}[{i}]", key=False)

    def _check_tag(self, node: Any, tag: str, path: str, line: int) -> None:
        """An explicit tag: a core one, on the kind of node it belongs on, of its 1.2 form."""
        shown = quoted(_short_tag(tag), 80)
        allowed = _ALLOWED_TAGS.get(tag)
        if allowed is None:
            raise ModelFileError(self.file, path, f"line {line}: the tag {shown} is not allowed "
                                 "(a model file is plain data: only the tags !!str, !!int, "
                                 "!!float, !!bool, !!null, !!seq and !!map)")
        kind, form = allowed
        if not isinstance(node, kind):
            raise ModelFileError(self.file, path, f"line {line}: the tag {shown} belongs on "
                                 f"{_KIND[kind]}, not on {_KIND[type(node)]}")
        if form is not None and not form.match(node.value):
            raise ModelFileError(self.file, path, f"line {line}: {quoted(node.value, 60)} is "
                                 f"not a YAML 1.2 {_short_tag(tag)}")

    def _check_yaml11(self, node: Any, path: str, line: int, key: bool,
                      explicit: bool) -> None:
        """A scalar that YAML 1.1 reads as a boolean or number other than ours is refused:
        another YAML tool (or a reader who knows YAML 1.1) would take the file to mean another
        thing (``on`` true, ``010`` eight, ``1_000`` a thousand, ``1:30`` ninety).

        ``explicit``: the scalar has a core tag (checked already), so only its value can differ.
        """
        value = node.value
        tag11 = node.tag if explicit else _YAML11.resolve(yaml.ScalarNode, value, (True, False))
        if tag11 not in _YAML11_NUMBERS:
            return
        old = _yaml11_value(tag11, value)
        if (explicit or node.tag == tag11) and (old is None or _same(old, self._value(node))):
            return  # the same value, or one YAML 1.1 cannot construct (no other meaning)
        what = f"key {quoted(value, 60)}" if key else quoted(value, 60)
        if node.tag in _YAML11_NUMBERS:  # both numbers, two values: 010 is 8 or 10
            raise ModelFileError(self.file, path, f"line {line}: {what} is {old} in YAML 1.1 "
                                 f"but {self._value(node)} in YAML 1.2: write it without the "
                                 "leading zero")
        fix = "quote it" if tag11 == _BOOL_TAG else \
            "write the number in decimal without '_' or ':' (or quote it if it is text)"
        raise ModelFileError(self.file, path, f"line {line}: {what} is "
                             f"{_YAML11_NUMBERS[tag11]} in YAML 1.1 but text in YAML 1.2: {fix}")

    def _value(self, node: Any) -> Any:
        return self.yaml_constructors[node.tag](self, node)


def _yaml11_value(tag: str, value: str) -> Any:
    """What PyYAML's YAML 1.1 constructor makes of a (short: see MAX_INT_CHARS) scalar."""
    if len(value) > MAX_INT_CHARS:
        return None
    try:
        return _YAML11_VALUES.yaml_constructors[tag](_YAML11_VALUES, yaml.ScalarNode(tag, value))
    except (ValueError, OverflowError):
        return None


def _same(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    return bool(a == b)


# YAML 1.2 core schema for plain scalars: PyYAML's YAML 1.1 resolvers read 010 as 8, 1:10 as
# 70, "on"/"no" as booleans, "=" as a value key and dates as timestamps; drop them and resolve
# the 1.2 forms only (the merge key "<<" stays resolved, so that it is refused as a key).
_DROPPED = {_CORE + "timestamp", _INT_TAG, _BOOL_TAG, _FLOAT_TAG, _CORE + "value"}
_Loader.yaml_implicit_resolvers = {
    key: [(tag, rx) for tag, rx in resolvers if tag not in _DROPPED]
    for key, resolvers in _Loader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(_BOOL_TAG, _BOOL_12, list("tTfF"))
_Loader.add_implicit_resolver(_INT_TAG, _INT_12, list("-+0123456789"))
_Loader.add_implicit_resolver(_FLOAT_TAG, _FLOAT_12, list("-+0123456789."))


def _int_12(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    """YAML 1.2 integers: decimal (``010`` is ten, not PyYAML's octal 8), ``0o17``, ``0x1f``."""
    text = str(loader.construct_scalar(node))
    if text.startswith("0o"):
        return int(text[2:], 8)
    if text.startswith("0x"):
        return int(text[2:], 16)
    return int(text, 10)


def _float_12(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> float:
    """YAML 1.2 floats (no ``_``, no base 60: the form was checked before construction)."""
    text = str(loader.construct_scalar(node))
    lowered = text.lower()
    if lowered.endswith(".inf"):
        return -math.inf if text.startswith("-") else math.inf
    if lowered == ".nan":
        return math.nan
    return float(text)


def _bool_12(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> bool:
    return str(loader.construct_scalar(node)).lower() == "true"


_Loader.add_constructor(_INT_TAG, _int_12)
_Loader.add_constructor(_FLOAT_TAG, _float_12)
_Loader.add_constructor(_BOOL_TAG, _bool_12)


def load_yaml(path: Path, display: str) -> Any:
    """Read and parse a YAML file, raising :class:`ModelFileError` naming ``display`` on error.

    The file is read by :func:`read_limited` (a regular file of at most :data:`MAX_FILE_BYTES`).
    """
    return parse_yaml(read_model_file(path, display), display)


def read_model_file(path: Path, display: str) -> bytes:
    """The bytes of a model file (:func:`read_limited`, at most :data:`MAX_FILE_BYTES`)."""
    return read_limited(path, MAX_FILE_BYTES, "a model file",
                        lambda reason: ModelFileError(display, "", reason))


def parse_yaml(raw: bytes, display: str) -> Any:
    """Parse the bytes of a model file (see :func:`load_yaml`)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ModelFileError(display, "", "file is not UTF-8 text") from None
    try:
        loader = _Loader(text, display)
    except yaml.reader.ReaderError as exc:
        # Raised for control characters before any parsing; str(exc) spans two lines.
        lineno = text.count("\n", 0, exc.position) + 1
        raise ModelFileError(display, "", f"line {lineno}: character U+{exc.character:04X} is "
                             "not allowed in YAML") from None
    try:
        return loader.get_single_data()
    except ModelFileError:
        raise
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        line = f"line {mark.line + 1}: " if mark is not None else ""
        # Both parts: "expected a single document in the stream, but found another document".
        parts = [part for part in (exc.context, exc.problem) if part]
        problem = ", ".join(parts) or "malformed YAML"
        raise ModelFileError(display, "", f"{line}YAML syntax error: "
                             f"{escaped(' '.join(problem.split()), 400)}") from None
    except yaml.YAMLError as exc:
        text = " ".join(str(exc).split())
        raise ModelFileError(display, "", f"YAML error: {escaped(text, 400)}") from None
    except RecursionError:
        raise ModelFileError(display, "", "YAML is nested too deeply") from None
    finally:
        loader.dispose()
