"""The generated controller, compiled through cffi, against the numpy reference stage by stage."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, ROOT, example, random_points

from slmpcgen.cli import main
from slmpcgen.emit import OUR_SOURCES, folder_digest, generate
from slmpcgen.layout import make_layout
from slmpcgen.loader import GeneratedController
from slmpcgen.osqp_backend import seeded_solver
from slmpcgen.reference import (
    OSQP_INFTY,
    ReferenceController,
    csc_values,
    discretize,
    linearize,
)
from slmpcgen.simulate import initial_conditions, load_reference, simulate

NAMES = ("vsa_reaction_wheel", "cartpole", "sea_arm")
# Model functions: the same sympy expressions evaluated in another order (CSE) and one LU of
# the mass matrix instead of LAPACK's: a few ulps relative to the array norms.
RTOL_MODEL = 1e-12
# expm: Pade 13 + squarings in C against scipy's Al-Mohy-Higham; both backward stable, the
# augmented matrices of these models are well conditioned (kappa < 2e3, measured).
RTOL_DISCRETE = 1e-11
# QP arrays: sums of products of the above over the horizon (N <= 40 steps).
RTOL_QP = 1e-10


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, GeneratedController]:
    out = {}
    for name in NAMES:
        spec, _ = example(name)
        folder = tmp_path_factory.mktemp(name) / spec.name
        generate(spec, folder)
        out[name] = GeneratedController(folder, folder.parent / "build")
    return out


@pytest.mark.parametrize("name", NAMES)
def test_stages_equal_the_reference(built: dict[str, GeneratedController], name: str) -> None:
    spec, model = example(name)
    c = built[name]
    layout = make_layout(spec)
    p_mask, a_mask = layout.p_pattern(), layout.a_pattern()
    reference = ReferenceController(spec, model=model)
    rng = np.random.default_rng(30)
    worst: dict[str, float] = {}
    for x, u in random_points(name, 20, seed=31):
        np.testing.assert_allclose(c.dynamics(x, u), model.dynamics(x, u), rtol=0,
                                   atol=RTOL_MODEL * np.linalg.norm(model.dynamics(x, u)))
        lin_c, lin_r = c.linearize(x, u), linearize(model, x, u)
        for field in ("xdot", "A_c", "B_c", "K_c", "C_c", "D_c", "y_c", "G_c", "H_c", "g_c"):
            err = rel(getattr(lin_c, field), getattr(lin_r, field))
            worst[field] = max(worst.get(field, 0.0), err)
            assert err <= RTOL_MODEL, (field, err)
        disc_c, disc_r = c.discretize(), discretize(lin_r, spec.mpc.sample_time)
        for field in ("A_d", "B_d", "K_d"):
            err = rel(getattr(disc_c, field), getattr(disc_r, field))
            worst[field] = max(worst.get(field, 0.0), err)
            assert err <= RTOL_DISCRETE, (field, err)
        preview = np.tile(model.outputs(x, u), (layout.horizon, 1)) + 0.1 * rng.normal(
            size=(layout.horizon, layout.ny))
        reference.reset(u)
        *_, qp_r = reference.build_qp(x, preview)
        qp_c = c.condense(x, preview, p_mask, a_mask)
        for field in ("P", "q", "A", "l", "u"):
            expected = np.clip(getattr(qp_r, field), -OSQP_INFTY, OSQP_INFTY)
            err = rel(getattr(qp_c, field), expected)
            worst[field] = max(worst.get(field, 0.0), err)
            assert err <= RTOL_QP, (field, err)


@pytest.mark.parametrize("name", NAMES)
def test_first_input_equals_the_reference_solution(built: dict[str, GeneratedController],
                                                   name: str) -> None:
    """The C step solves the QP the reference builds, as OSQP does.

    The reference's OSQP is set up like the generated solver (same structure, seed data and
    settings, :func:`seeded_solver`) and then given the reference QP: the same library code on
    the same data sequence, so both take the same number of iterations and the C solution
    agrees to 1e-6 relative: the QP arrays differ by rounding (~1e-14) and hundreds of ADMM
    iterations on an ill-conditioned P amplify that (measured: up to 7e-8 on the cart-pole,
    1e-9 on the others), far below the solver tolerance. Comparing with
    an independently started OSQP would only show that ADMM stopped at eps 1e-5 on an
    ill-conditioned QP (R = 1e-3): a few 1e-3 apart."""
    spec, model = example(name)
    c = built[name]
    layout = make_layout(spec)
    p_mask, a_mask = layout.p_pattern(), layout.a_pattern()
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(32)
    solver = seeded_solver(spec, model.model, layout)
    c.reset(u0)
    for x, _ in random_points(name, 20, seed=33):
        x = x0 + 0.02 * (x - x0)  # near the operating region: realistic, feasible QPs
        preview = np.tile(model.outputs(x0, u0), (spec.mpc.horizon, 1)) + 0.05 * rng.normal(
            size=(spec.mpc.horizon, spec.ny))
        reference = ReferenceController(spec, model=model)
        reference.reset(u0)
        *_, qp = reference.build_qp(x, preview)
        # both keep their adapted rho from the previous QP and start from zero iterates
        solver.warm_start(x=np.zeros(layout.n_var), y=np.zeros(layout.n_con))
        solver.update(q=qp.q, l=np.maximum(qp.l, -OSQP_INFTY), u=np.minimum(qp.u, OSQP_INFTY),
                      Px=csc_values(qp.P, p_mask), Ax=csc_values(qp.A, a_mask))
        solution = solver.solve(raise_error=False)
        assert solution.info.status == "solved"
        expected = np.clip(u0 + solution.x[: spec.nu], layout.u_lower, layout.u_upper)
        c.reset(u0)
        ours = c.step(x, preview)
        assert ours.status == "solved", ours
        assert ours.iterations == solution.info.iter
        width = np.maximum(np.abs(expected), 1.0)
        assert np.all(np.abs(ours.u - expected) <= 1e-6 * width), (ours.u, expected)


def test_vsa_closed_loop_matches_the_reference(built: dict[str, GeneratedController]) -> None:
    spec, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    ours = simulate(spec, model, built["vsa_reaction_wheel"], reference, x0, u0)
    theirs = simulate(spec, model, ReferenceController(spec, model=model), reference, x0, u0)
    gap = abs(np.degrees(ours.metrics.rmse[0]) - np.degrees(theirs.metrics.rmse[0]))
    assert gap <= 1e-3, gap
    assert np.degrees(ours.metrics.rmse[0]) <= 1.80
    assert ours.metrics.max_input_violation == (0.0, 0.0, 0.0)
    assert max(ours.metrics.max_violation) <= 5e-3


def test_generation_is_deterministic(tmp_path: Path) -> None:
    spec, _ = example("cartpole")
    generate(spec, tmp_path / "a")
    generate(spec, tmp_path / "b")
    assert folder_digest(tmp_path / "a") == folder_digest(tmp_path / "b")


def test_committed_vsa_folder_is_current(tmp_path: Path) -> None:
    """generated/vsa_reaction_wheel is what `slmpcgen build` writes today (refresh it with
    `slmpcgen build examples/vsa_reaction_wheel.yaml` after a change)."""
    spec, _ = example("vsa_reaction_wheel")
    generate(spec, tmp_path / spec.name)
    committed = ROOT / "generated" / spec.name
    fresh = sorted(str(p.relative_to(tmp_path / spec.name))
                   for p in (tmp_path / spec.name).rglob("*") if p.is_file())
    present = sorted(str(p.relative_to(committed)) for p in committed.rglob("*") if p.is_file())
    assert present == fresh
    assert folder_digest(committed) == folder_digest(tmp_path / spec.name)


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_makefile_builds_and_example_runs(tmp_path: Path, compiler: str) -> None:
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    spec, _ = example("vsa_reaction_wheel")
    folder = tmp_path / spec.name
    generate(spec, folder)
    done = subprocess.run(["make", "-j2", f"CC={compiler}"], cwd=folder, capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert subprocess.run(["./example_main"], cwd=folder, check=False).returncode == 0
    # nothing of ours allocates, prints or exits: our objects need only libm and OSQP
    for source in OUR_SOURCES:
        obj = folder / source.format(p=spec.name).replace(".c", ".o")
        undefined = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                                   check=True).stdout.split()
        names = {s for s in undefined if s not in ("U", "w")}
        allowed = {"sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
                   "tanh", "exp", "log", "sqrt", "pow", "fabs", "frexp", "ldexp",
                   # gcc turns copy and fill loops into these freestanding-C builtins
                   "memmove", "memcpy", "memset"}
        assert all(n in allowed or n.startswith((f"{spec.name}_", "osqp_")) for n in names), \
            names
        # and every global symbol we define carries the model's prefix
        defined = subprocess.run(["nm", "-g", "--defined-only", str(obj)], capture_output=True,
                                 text=True, check=True).stdout.split()[2::3]
        assert defined and all(d.startswith(f"{spec.name}_") for d in defined), defined


def test_build_cli_reports_files_ram_and_time(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "cartpole.yaml"), "-o",
                                       str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert "cartpole.h" in result.output and "osqp/ (" in result.output
    assert "static RAM: workspace" in result.output and "generated in" in result.output
    assert (tmp_path / "out" / "osqp" / "LICENSE").read_text().lstrip().startswith("Apache")


def test_unwritable_output_is_one_line_exit_2(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "cartpole.yaml"), "-o",
                                       str(blocker / "out")])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: ")


def test_missing_compiler_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    result = CliRunner().invoke(main, ["simulate", str(EXAMPLES / "cartpole.yaml"),
                                       "--reference", str(EXAMPLES / "cartpole_reference.csv"),
                                       "--duration", "0.1", "--controller", "c"])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1
    assert "cannot run the C compiler" in result.stderr


def test_model_name_clashing_with_osqp_is_refused(tmp_path: Path) -> None:
    text = (EXAMPLES / "cartpole.yaml").read_text().replace("name: cartpole", "name: osqp")
    path = tmp_path / "osqp.yaml"
    path.write_text(text)
    result = CliRunner().invoke(main, ["build", str(path), "-o", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "clashes with OSQP's symbol osqp_" in result.stderr
