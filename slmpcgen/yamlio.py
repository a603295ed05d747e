"""Reading a model file's YAML safely: plain data only, bounded size, no aliases, no duplicates.

PyYAML's ``SafeLoader`` constructs only plain data, but it still accepts anchors and aliases (a
"billion laughs" file expands to gigabytes when walked), silently keeps the last of duplicate keys
(two ``dynamics`` entries for one state would go unnoticed) and reads ``1e-3`` as a string
(YAML 1.1). This loader refuses the first two and reads YAML 1.2 floats.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from .errors import ModelFileError

#: A model file is a few kilobytes; anything this large is not a model file.
MAX_FILE_BYTES = 1_000_000
MAX_NESTING = 20
#: A double has at most 309 integer digits; longer integer scalars are refused unread.
MAX_INT_CHARS = 400
_STR_TAG = "tag:yaml.org,2002:str"
_INT_TAG = "tag:yaml.org,2002:int"

_FLOAT_12 = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class _Loader(yaml.SafeLoader):  # type: ignore[misc]
    """SafeLoader without aliases or duplicate keys, with YAML 1.2 floats."""

    def __init__(self, stream: str, file: str) -> None:
        super().__init__(stream)
        self.file = file
        self.depth = 0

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
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1

    def construct_document(self, node: Any) -> Any:
        self._check_keys(node, "")
        return super().construct_document(node)

    def _check_keys(self, node: Any, path: str) -> None:
        """Refuse keys that are not one-line text, duplicate keys and overlong integers.

        Runs on the composed node tree (no aliases, so a tree of bounded depth) before anything
        is constructed, so each error can name the dotted key path of the offending entry.
        """
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key_node, value_node in node.value:
                line = key_node.start_mark.line + 1
                if not isinstance(key_node, yaml.ScalarNode):
                    raise ModelFileError(self.file, path, f"line {line}: a list or mapping "
                                         "as key is not a name")
                key = key_node.value
                if key_node.tag != _STR_TAG or not key.isprintable():
                    raise ModelFileError(self.file, path, f"line {line}: key {key!r} is not "
                                         "a name")
                child = f"{path}.{key}" if path else key
                if key in seen:
                    raise ModelFileError(self.file, child, f"line {line}: duplicate key")
                seen.add(key)
                self._check_keys(value_node, child)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self._check_keys(item, f"{path}[{i}]")
        elif node.tag == _INT_TAG and len(node.value) > MAX_INT_CHARS:
            # Python refuses to convert decimal text of more than 4300 digits (ValueError).
            raise ModelFileError(self.file, path, f"line {node.start_mark.line + 1}: integer "
                                 f"with more than {MAX_INT_CHARS} digits")


# YAML 1.2 core schema for scalars: PyYAML's YAML 1.1 resolvers read 010 as 8, 1:10 as 70,
# "on"/"no" as booleans and dates as timestamps; drop them and resolve the 1.2 forms only.
_DROPPED = {"tag:yaml.org,2002:timestamp", "tag:yaml.org,2002:int", "tag:yaml.org,2002:bool",
            "tag:yaml.org,2002:float"}
_Loader.yaml_implicit_resolvers = {
    key: [(tag, rx) for tag, rx in resolvers if tag not in _DROPPED]
    for key, resolvers in _Loader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"),
    list("tTfF"))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:int", re.compile(r"^[-+]?[0-9]+$"), list("-+0123456789"))
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def _decimal_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    """YAML 1.2 integers are decimal: ``010`` is ten (PyYAML would read octal 8)."""
    return int(str(loader.construct_scalar(node)), 10)


_Loader.add_constructor(_INT_TAG, _decimal_int)


def load_yaml(path: Path, display: str) -> Any:
    """Read and parse a YAML file, raising :class:`ModelFileError` naming ``display`` on error."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ModelFileError(display, "", f"cannot read file ({exc.strerror})") from None
    if size > MAX_FILE_BYTES:
        raise ModelFileError(display, "", f"file is {size} bytes, more than the "
                             f"{MAX_FILE_BYTES} a model file may have")
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8")
    except OSError as exc:
        raise ModelFileError(display, "", f"cannot read file ({exc.strerror})") from None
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
        raise ModelFileError(display, "", f"{line}YAML syntax error: {problem}") from None
    except yaml.YAMLError as exc:
        raise ModelFileError(display, "", f"YAML error: {exc}") from None
    except RecursionError:
        raise ModelFileError(display, "", "YAML is nested too deeply") from None
    finally:
        loader.dispose()
