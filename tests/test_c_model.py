"""The emitted model C (sympy's C99 printer with CSE) against the symbolic model, via cffi."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from conftest import example, random_points

from slmpcgen.codegen.cmodel import legend, model_functions
from slmpcgen.codegen.templates import render
from slmpcgen.native.cbuild import load_c

# Same expressions, evaluated by numpy (lambdify) and by C in a different association order
# after CSE: rounding differences of a few ulps of the largest term, so 1e-12 relative to the
# array's norm.
RTOL = 1.0e-12


def _prototype(prefix: str, fn) -> str:  # type: ignore[no-untyped-def]
    args = "".join(f"const double *{a}, " for a in fn.args)
    return f"void {prefix}_model_{fn.name}({args}double *out);"


@pytest.fixture(scope="module")
def compiled(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    built = {}
    for name in ("vsa_reaction_wheel", "cartpole", "sea_arm"):
        spec, model = example(name)
        fns = model_functions(model.model)
        context = {"banner": f"test build of {name}", "prefix": spec.name,
                   "PREFIX": spec.name.upper(), "real": "double", "functions": fns,
                   "legend": legend(model.model)}
        folder = tmp_path_factory.mktemp(name)
        (folder / f"{spec.name}_model.c").write_text(render("model.c.j2", context))
        (folder / f"{spec.name}_model.h").write_text(render("model.h.j2", context))
        cdef = "\n".join(_prototype(spec.name, fn) for fn in fns)
        c = load_c(cdef, [folder / f"{spec.name}_model.c"], [folder], folder / "build",
                   headers=[f"{spec.name}_model.h"])
        built[name] = (c, fns)
    return built


@pytest.mark.parametrize("name", ["vsa_reaction_wheel", "cartpole", "sea_arm"])
def test_model_functions_equal_the_symbolic_model(compiled, name: str) -> None:  # type: ignore[no-untyped-def]
    c, fns = compiled[name]
    spec, model = example(name)
    sym = model.model
    exprs = {"f": sym.f, "f_jac": sp.ImmutableMatrix.hstack(sym.f_x, sym.f_u),
             "mass": sym.mass, "mv_jac": None if sym.mv_x is None else
             sp.ImmutableMatrix.hstack(sym.mv_x, sym.mv_u),
             "y": sym.y, "y_jac": sp.ImmutableMatrix.hstack(sym.y_x, sym.y_u),
             "g": sym.g, "g_jac": sp.ImmutableMatrix.hstack(sym.g_x, sym.g_u)}
    rng = np.random.default_rng(21)
    for x, u in random_points(name, 20, seed=20):
        v = rng.normal(size=len(sym.v))
        values = {"x": x, "u": u, "v": v}
        for fn in fns:
            matrix = exprs[fn.name]
            args = [*sym.x, *sym.u, *sym.v]
            expected = np.asarray(sp.lambdify(args, matrix, "numpy")(*x, *u, *v),
                                  dtype=float).ravel()
            out = np.full(fn.size, np.nan)
            bufs = [c.ffi.from_buffer("double[]", np.ascontiguousarray(values[a]))
                    for a in fn.args]
            getattr(c.lib, f"{spec.name}_model_{fn.name}")(*bufs,
                                                           c.ffi.from_buffer("double[]", out))
            scale = max(np.linalg.norm(expected), 1e-300)
            assert np.linalg.norm(out - expected) <= RTOL * scale, (fn.name, out, expected)


def test_model_c_has_no_pow_of_small_integers_and_no_m_pi() -> None:
    for name in ("vsa_reaction_wheel", "cartpole", "sea_arm"):
        spec, model = example(name)
        fns = model_functions(model.model)
        text = render("model.c.j2", {"banner": "b", "prefix": spec.name,
                                     "PREFIX": spec.name.upper(), "real": "double",
                                     "functions": fns, "legend": legend(model.model)})
        assert "M_PI" not in text
        for k in range(2, 9):
            assert f", {k}.0)" not in text and f", {k})" not in text
        assert render("model.c.j2", {"banner": "b", "prefix": spec.name,
                                     "PREFIX": spec.name.upper(), "real": "double",
                                     "functions": model_functions(model.model),
                                     "legend": legend(model.model)}) == text


def test_no_user_name_reaches_the_c_code_outside_comments(tmp_path: Path) -> None:
    _spec, model = example("vsa_reaction_wheel")
    fns = model_functions(model.model)
    code = " ".join(v for fn in fns for _, v in (*fn.temporaries, *fn.assignments))
    identifiers = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", code))
    assert identifiers <= {"x", "u", "v", "sin", "cos", "sqrt", "exp", "pow"} | {
        i for i in identifiers if i.startswith("slmpc_t")}, identifiers
