"""The generated controller, compiled through cffi, against the numpy reference stage by stage."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from conftest import (
    EXAMPLES,
    ROOT,
    build_examples,
    defined_symbols,
    example,
    random_points,
    vsa_closed_loop_against_reference,
)

from slmpcgen.cli import main
from slmpcgen.codegen.emit import folder_digest, generate, our_sources
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions
from slmpcgen.tools.validate import (
    POINT_CLASSES,
    STAGES,
    TOLERANCES,
    Point,
    Subject,
    check_discretization,
    check_dynamics,
    check_linearization,
    check_qp,
    check_solver,
    run_all,
)

NAMES = ("vsa_reaction_wheel", "cartpole", "sea_arm")
# The tolerances and their reasons live with the checks (slmpcgen.tools.validate.TOLERANCES): model
# functions 1e-12 (the same sympy expressions in another order, one LU instead of LAPACK's),
# discretization 1e-11 (Pade 13 + squarings against Al-Mohy-Higham, both backward stable,
# kappa < 2e3 measured), QP arrays 1e-10 (sums of products over horizons up to 40), first input
# 1e-6 (the same OSQP code on the same QP).
RTOL_MODEL = TOLERANCES["dynamics"].value
RTOL_DISCRETE = TOLERANCES["discretization"].value
RTOL_QP = TOLERANCES["qp"].value
RTOL_INPUT = TOLERANCES["solver"].value


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, GeneratedController]:
    # the default active_set is tested in test_c_active_set.py
    return build_examples(tmp_path_factory, NAMES, "osqp")


@pytest.fixture(scope="module")
def subjects(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Subject]:
    """Controllers of their own: the solver checks follow the C solver's state from its first
    solve, which the closed loop on ``built`` would move on (see validate.check_solver)."""
    out = {}
    for name in NAMES:
        spec, model = example(name)
        folder = tmp_path_factory.mktemp(f"{name}-validate") / spec.name
        generate(spec, folder)
        out[name] = Subject(spec, GeneratedController(folder, folder.parent / "build"), model)
    return out


def test_tolerances_are_the_documented_ones() -> None:
    """The README's table of validate's stages, read from README.md (not restated here), gives
    the tolerances slmpcgen.tools.validate checks with."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Validating a generated controller", 1)[1].split("\n## ", 1)[0]
    documented = {stage: float(value) for stage, value in
                  re.findall(r"^\| `(\w+)` \| .+ \| ([-+.\deE]+) \|$", section, re.M)}
    assert documented == {stage: TOLERANCES[stage].value for stage in STAGES}


def _c_arrays(text: str, prefix: str) -> dict[str, list[float]]:
    """The ``static const <prefix>_real <prefix>_<name>[n] = { ... };`` arrays of a C file."""
    return {name: [float(v) for v in values.split(",")] for name, values in re.findall(
        rf"^static const {prefix}_real {prefix}_(\w+)\[\d+\] = \{{ ([^}}]*) \}};", text, re.M)}


@pytest.mark.parametrize("name", NAMES)
def test_generated_constants_are_the_model_files(tmp_path: Path, name: str) -> None:
    """Sizes, sample time, weights and bounds of the generated C against the model file read
    on its own with yaml.safe_load (not through slmpcgen's spec)."""
    data = yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text(encoding="utf-8"))
    prefix = data["name"]
    folder = generate(example(name)[0], tmp_path / prefix).folder
    header = (folder / f"{prefix}.h").read_text(encoding="utf-8")
    table = (folder / f"{prefix}_data.h").read_text(encoding="utf-8")
    macros = dict(re.findall(rf"^#define {prefix.upper()}_(\w+) (\S+)", header + table, re.M))
    constraints = data.get("constraints") or {}
    horizon, nu = data["mpc"]["horizon"], len(data["inputs"])
    bounded = sum(1 for b in (data.get("input_bounds") or {}).values() if b is not None)
    assert {key: int(macros[key]) for key in ("NX", "NU", "NY", "NG", "N", "NVAR", "NCON")} == {
        "NX": len(data["states"]), "NU": nu, "NY": len(data["outputs"]),
        "NG": len(constraints), "N": horizon, "NVAR": horizon * nu,
        "NCON": horizon * (len(constraints) + bounded)}
    assert float(macros["TS"]) == data["mpc"]["sample_time"]
    arrays = _c_arrays(table, prefix)
    assert arrays["q_weight"] == [float(w) for w in data["mpc"]["output_weights"]]
    assert arrays["r_weight"] == [float(w) for w in data["mpc"]["input_rate_weights"]]
    infinity = float(macros["INFTY"])

    def bounds(entries: list[object]) -> tuple[list[float], list[float]]:
        pairs = [entry["bounds"] if isinstance(entry, dict) else entry for entry in entries]
        return ([-infinity if p is None or p[0] is None else float(p[0]) for p in pairs],
                [infinity if p is None or p[1] is None else float(p[1]) for p in pairs])

    u_bounds = data.get("input_bounds") or {}
    assert (arrays["u_lower"], arrays["u_upper"]) == bounds(
        [u_bounds.get(u) for u in data["inputs"]])
    assert (arrays["g_lower"], arrays["g_upper"]) == bounds(list(constraints.values()))


@pytest.mark.parametrize("name", NAMES)
def test_stages_equal_the_reference(built: dict[str, GeneratedController], name: str) -> None:
    """Every stage at the test's own 20 points, every array relative to its own norm
    (``own_norms``: stricter than validate's default, which measures the arrays computed as
    differences relative to their terms too), the QP's infinite bounds exactly."""
    spec, model = example(name)
    subject = Subject(spec, built[name], model)
    rng = np.random.default_rng(30)
    points = []
    for i, (x, u) in enumerate(random_points(name, 20, seed=31)):
        preview = np.tile(model.outputs(x, u), (spec.mpc.horizon, 1)) + 0.1 * rng.normal(
            size=(spec.mpc.horizon, spec.ny))
        points.append(Point(i, x, u, preview))
    checks = [check_dynamics(subject, points, RTOL_MODEL),
              check_linearization(subject, points, RTOL_MODEL, own_norms=True),
              check_discretization(subject, points, RTOL_DISCRETE, own_norms=True),
              check_qp(subject, points, RTOL_QP, own_norms=True)]
    for check in checks:
        assert check.passed, check
        assert check.points == 20 and not check.problems, check


@pytest.mark.parametrize("name", NAMES)
def test_first_input_equals_the_osqp_solution(subjects: dict[str, Subject], name: str) -> None:
    """The C step solves the QP it condenses as OSQP does (validate.check_solver gives why the
    comparison is with an OSQP set up like the generated one and given the C's QP: the same
    status after the same iterations and the first input to 1e-6), and that QP is the
    reference's to 1e-10 at the same points: realistic, feasible QPs near the operating region,
    from the initial input."""
    spec, model = example(name)
    subject = subjects[name]
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(32)
    points = []
    for i, (x, _) in enumerate(random_points(name, 20, seed=33)):
        x = x0 + 0.02 * (x - x0)
        preview = np.tile(model.outputs(x0, u0), (spec.mpc.horizon, 1)) + 0.05 * rng.normal(
            size=(spec.mpc.horizon, spec.ny))
        points.append(Point(i, x, u0, preview))
    solver = check_solver(subject, points, RTOL_INPUT)
    assert solver.passed, solver
    assert solver.points == 20 and solver.statuses == ("solved",) * 20, solver
    qp = check_qp(subject, points, RTOL_QP)  # q relative to its terms: r is close to y here
    assert qp.passed and qp.points == 20, qp


@pytest.mark.parametrize("name", NAMES)
def test_validate_rule_passes(subjects: dict[str, Subject], name: str) -> None:
    """What `slmpcgen validate` runs: every stage at 20 box and 20 near points."""
    checks = run_all(subjects[name], 20, seed=0)
    assert [(c.stage, c.point_class) for c in checks] == [
        (stage, point_class) for stage in STAGES for point_class in POINT_CLASSES]
    for check in checks:
        assert check.passed and check.points == 20, check


def test_vsa_closed_loop_matches_the_reference(built: dict[str, GeneratedController]) -> None:
    ours, gap = vsa_closed_loop_against_reference(built["vsa_reaction_wheel"])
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


@pytest.mark.parametrize("backend", ["active_set", "osqp"])
@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_makefile_builds_and_example_runs(tmp_path: Path, compiler: str, backend: str) -> None:
    if shutil.which(compiler) is None:
        pytest.skip(f"{compiler} not installed")
    spec, _ = example("vsa_reaction_wheel")
    folder = tmp_path / spec.name
    generate(spec, folder, backend=backend)  # type: ignore[arg-type]
    done = subprocess.run(["make", "-j2", f"CC={compiler}"], cwd=folder, capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert subprocess.run(["./example_main"], cwd=folder, check=False).returncode == 0
    # nothing of ours allocates, prints or exits: our objects need only libm and OSQP
    for source in our_sources(backend):  # type: ignore[arg-type]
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
        defined = defined_symbols(obj)
        assert defined and all(d.startswith(f"{spec.name}_") for d in defined), defined


def test_build_cli_reports_files_ram_and_time(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "cartpole.yaml"), "-o",
                                       str(tmp_path / "out"), "--backend", "osqp"])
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
    # 'c' is a valid name, but OSQP defines c_strcpy and friends: <name>_* would clash
    text = (EXAMPLES / "cartpole.yaml").read_text().replace("name: cartpole", "name: c")
    path = tmp_path / "c.yaml"
    path.write_text(text)
    result = CliRunner().invoke(main, ["build", str(path), "-o", str(tmp_path / "out"),
                                       "--backend", "osqp"])
    assert result.exit_code == 2
    assert "clashes with OSQP's symbol c_" in result.stderr
    # 'osqp' is refused earlier, by the model file's check: osqp.h would shadow OSQP's header
    text = text.replace("name: c", "name: osqp")
    path.write_text(text)
    result = CliRunner().invoke(main, ["check", str(path)])
    assert result.exit_code == 2
    assert "would make the generated header osqp.h" in result.stderr


@pytest.mark.parametrize("name", ["cartpole", "vsa_reaction_wheel"])
def test_header_documents_the_reference_layout(name: str, tmp_path: Path) -> None:
    """The header names each column of a reference row (issue 17: it listed x and u only) and
    says what v is when the model has a mass matrix."""
    spec, _ = example(name)
    folder = generate(spec, tmp_path / name).folder
    header = (folder / f"{name}.h").read_text()
    columns = re.findall(rf"r\[j \* {name.upper()}_NY \+ (\d+)\] = (\w+)", header)
    assert columns == [(str(i), out) for i, out in enumerate(spec.output_names)]
    assert ("accelerations of the mass-matrix rows" in header) == (spec.mass_matrix is not None)
