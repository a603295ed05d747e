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

_FLOAT_12 = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class _Loader(yaml.SafeLoader):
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

    def construct_mapping(self, node: Any, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, str):
                raise ModelFileError(
                    self.file, "", f"line {key_node.start_mark.line + 1}: key {key!r} is not "
                    "a name")
            if key in seen:
                raise ModelFileError(
                    self.file, key, f"line {key_node.start_mark.line + 1}: duplicate key")
            seen.add(key)
        return super().construct_mapping(node, deep=True)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))
# Only plain data: drop the resolvers for timestamps (a date is not a model value).
_Loader.yaml_implicit_resolvers = {
    key: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for key, resolvers in _Loader.yaml_implicit_resolvers.items()
}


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
    loader = _Loader(text, display)
    try:
        return loader.get_single_data()
    except ModelFileError:
        raise
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        line = f"line {mark.line + 1}: " if mark is not None else ""
        problem = exc.problem or exc.context or "malformed YAML"
        raise ModelFileError(display, "", f"{line}YAML syntax error: {problem}") from None
    except yaml.YAMLError as exc:
        raise ModelFileError(display, "", f"YAML error: {exc}") from None
    except RecursionError:
        raise ModelFileError(display, "", "YAML is nested too deeply") from None
    finally:
        loader.dispose()
