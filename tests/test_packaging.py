"""The wheel holds every subpackage: pyproject.toml lists packages by name, so a new folder of
slmpcgen/ must be listed there (an editable install would not notice it missing)."""

from __future__ import annotations

import re

from conftest import ROOT


def test_every_subpackage_is_listed_in_pyproject() -> None:
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    match = re.search(r"^packages = \[(.*?)\]", text, re.M | re.S)
    assert match is not None
    listed = set(re.findall(r'"([\w.]+)"', match.group(1)))
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for p in (ROOT / "slmpcgen").rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
    assert "slmpcgen.templates" in listed and (ROOT / "templates" / "__init__.py").is_file()
