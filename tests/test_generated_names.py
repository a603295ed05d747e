"""No model name can make one of the generated ``<PREFIX>_...`` macros a macro of the C library.

The generated files include C library headers (``float.h``, ``math.h``, ...); a macro of ours
named ``<PREFIX>_<SUFFIX>`` that equals one of theirs is a redefinition (an error under
``-Werror``), or silently another value. Found by the property tests: the model name ``flt``
made a ``<PREFIX>_MAX_EXP`` float.h's ``FLT_MAX_EXP``. This test takes every macro the C
library headers define (the compiler's ``-dM`` list, strict C99 and with ``_GNU_SOURCE``, as
an embedded build may enable extensions) and every suffix of a ``{{ PREFIX }}_`` macro in the
templates, and fails on any macro ``A_B`` whose ``B`` is one of our suffixes, whatever ``A``:
then some model name would collide.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest
from conftest import ROOT

HEADERS = ("assert", "errno", "float", "limits", "math", "stddef", "stdint", "stdio", "stdlib",
           "string", "time")
_OURS = re.compile(r"\{\{ ?PREFIX ?\}\}_([A-Za-z0-9_]+)")
MODEL_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def our_suffixes() -> set[str]:
    out: set[str] = set()
    for template in sorted((ROOT / "templates").glob("*.j2")):
        out.update(_OURS.findall(template.read_text(encoding="utf-8")))
    return out


def library_macros(cc: str) -> set[str]:
    source = "".join(f"#include <{h}.h>\n" for h in HEADERS)
    names: set[str] = set()
    for flags in (["-std=c99"], ["-std=gnu99", "-D_GNU_SOURCE"]):
        out = subprocess.run([cc, *flags, "-dM", "-E", "-"], input=source, capture_output=True,
                             text=True, check=True).stdout
        names.update(line.split()[1].split("(")[0] for line in out.splitlines()
                     if line.startswith("#define "))
    return names


def test_the_templates_define_prefixed_macros() -> None:
    """The check below is not vacuous: the templates define dozens of ``<PREFIX>_`` macros."""
    suffixes = our_suffixes()
    assert {"NX", "NU", "OK", "ERR_SOLVER", "QP_MAX_ITER"} <= suffixes, sorted(suffixes)


def test_no_model_name_turns_a_macro_of_ours_into_a_c_library_macro() -> None:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    suffixes = our_suffixes()
    macros = library_macros(cc)
    assert {"FLT_MAX_EXP", "DBL_MAX_EXP", "INT_MAX", "M_PI"} <= macros  # the list is real
    clashes = []
    for macro in sorted(macros):
        parts = macro.split("_")
        for i in range(1, len(parts)):
            prefix, suffix = "_".join(parts[:i]), "_".join(parts[i:])
            # a model name is a lowercase C identifier starting with a letter (spec.py)
            if MODEL_NAME.match(prefix.lower()) and suffix in suffixes:
                clashes.append(f"model name {prefix.lower()!r}: {prefix}_{suffix} is {macro}")
    assert not clashes, clashes
