"""The active-set backend of the generated controller against the reference and the numpy twin
of its solver."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import osqp
import pytest
import scipy.sparse as sparse
from conftest import (
    EXAMPLES,
    build_examples,
    example,
    random_points,
    vsa_closed_loop_against_reference,
)

from slmpcgen.backends.qp_dense import QpStatus, decode_side, encode_side, kkt, solve_qp_dual
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import OSQP_INFTY, ReferenceController
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.bench import record
from slmpcgen.tools.simulate import initial_conditions, load_reference

NAMES = ("vsa_reaction_wheel", "cartpole", "sea_arm")


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, GeneratedController]:
    return build_examples(tmp_path_factory, NAMES, "active_set")


def exact_solution(P: np.ndarray, q: np.ndarray, A: np.ndarray, l: np.ndarray,
                   u: np.ndarray) -> np.ndarray:
    """A second solver at tight tolerance with polishing: OSQP to 1e-11."""
    solver = osqp.OSQP()
    solver.setup(sparse.csc_matrix(np.triu(P)), q, sparse.csc_matrix(A),
                 np.maximum(l, -OSQP_INFTY), np.minimum(u, OSQP_INFTY), eps_abs=1e-11,
                 eps_rel=1e-11, max_iter=200_000, polishing=True, verbose=False)
    result = solver.solve(raise_error=False)
    assert result.info.status == "solved"
    return np.asarray(result.x)


@pytest.mark.parametrize("name", NAMES)
def test_first_input_is_the_qp_minimizer(built: dict[str, GeneratedController],
                                         name: str) -> None:
    """The C step's first input is that of the exact minimizer of the reference QP.

    Against the numpy twin (same algorithm, same active-set decisions, data equal to 1e-10):
    1e-8 relative. Independently: the twin's solution satisfies the KKT conditions to 1e-9 and
    its objective is not above that of OSQP at 1e-11 (by more than 1e-9 relative). The
    solutions themselves are not compared: these QPs are so flat along some directions
    (cart-pole: objectives equal to 6e-10 with solutions 1e-3 apart) that OSQP stops far from
    the minimizer in x while being optimal in value."""
    spec, model = example(name)
    c = built[name]
    layout = make_layout(spec)
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(40)
    active_counts = []
    for x, _ in random_points(name, 20, seed=41):
        x = x0 + 0.02 * (x - x0)
        preview = np.tile(model.outputs(x0, u0), (spec.mpc.horizon, 1)) + 0.05 * rng.normal(
            size=(spec.mpc.horizon, spec.ny))
        reference = ReferenceController(spec, model=model)
        reference.reset(u0)
        *_, qp = reference.build_qp(x, preview)
        twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
        assert twin.status == QpStatus.OK
        active_counts.append(len(twin.active))
        c.reset(u0)  # cold start, as the twin
        ours = c.step(x, preview)
        assert ours.status == "solved", ours
        assert ours.iterations == twin.iterations
        expected = np.clip(u0 + twin.x[: spec.nu], layout.u_lower, layout.u_upper)
        width = np.maximum(np.abs(expected), 1.0)
        assert np.all(np.abs(ours.u - expected) <= 1e-8 * width), (ours.u, expected)
        residuals = kkt(qp.P, qp.q, qp.A, qp.l, qp.u, twin.x, twin.y)
        assert max(residuals.primal, residuals.dual_sign, residuals.complementarity,
                   residuals.stationarity) <= 1e-9, residuals
        exact = exact_solution(qp.P, qp.q, qp.A, qp.l, qp.u)

        ours_f, theirs_f = (float(0.5 * z @ qp.P @ z + qp.q @ z) for z in (twin.x, exact))
        assert ours_f <= theirs_f + 1e-9 * max(1.0, abs(theirs_f))
    # the points exercise the active set, not only unconstrained QPs
    assert max(active_counts) > 0


def test_vsa_closed_loop_matches_the_reference(built: dict[str, GeneratedController]) -> None:
    """Exact QP solutions instead of OSQP's eps-1e-5 ones: the same tracking within 0.01 deg."""
    ours, gap = vsa_closed_loop_against_reference(built["vsa_reaction_wheel"])
    assert gap <= 0.01, gap
    assert dict(ours.metrics.status_counts) == {"solved": 1601}
    assert ours.metrics.max_input_violation == (0.0, 0.0, 0.0)
    assert max(ours.metrics.max_violation) <= 5e-3


def shifted(layout: QpLayout, active: tuple[int, ...]) -> list[int]:
    """The previous active set one step later, as the generated solver shifts it: a row of
    step i becomes the row of step i - 1, the first step's rows leave (no soft constraints)."""
    out = []
    nb = len(layout.bounded_inputs)
    for code in active:
        row, upper = decode_side(code)
        per_step, first = (layout.ng, 0) if row < layout.n_g_rows else (nb, layout.n_g_rows)
        if row - first >= per_step:
            out.append(encode_side(row - per_step, upper))
    return out


def test_hot_start_follows_the_twin_through_the_transients(
        built: dict[str, GeneratedController]) -> None:
    """The first 130 steps of the VSA closed loop (its first transient, at steps 79-116, keeps
    up to 57 rows active), replayed from the reference's recorded states and previous inputs:
    the generated controller, hot-started from its own previous active set shifted by one
    step, takes the path of the numpy twin hot-started from the same shifted set on the
    reference's QP: the same iterations and final active set every step, the first input to
    1e-8 (the QPs agree to about 1e-10)."""
    spec, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    assert layout.n_soft == 0
    steps = 130
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec,
                               (steps - 1) * spec.mpc.sample_time)
    recording = record(spec, model, reference)
    c = built["vsa_reaction_wheel"]
    c.reset(recording.u_init)
    twin_active: tuple[int, ...] = ()
    warm_sizes = []
    for k in range(steps):
        for i in range(spec.nu):
            c.ws.u_prev[i] = recording.u_prev[k][i]
        controller = ReferenceController(spec, model=model)
        controller.reset(recording.u_prev[k])
        *_, qp = controller.build_qp(recording.x[k], recording.preview[k])
        warm = shifted(layout, twin_active)
        twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u, active=warm,
                             max_iter=spec.solver.max_iter)
        assert twin.status == QpStatus.OK, k
        ours = c.step(recording.x[k], recording.preview[k])
        assert ours.status == "solved", (k, ours)
        assert ours.iterations == twin.iterations, (k, ours.iterations, twin.iterations)
        assert tuple(c.ws.active[0:c.ws.n_active[0]]) == twin.active, k
        expected = np.clip(recording.u_prev[k] + twin.x[: spec.nu], layout.u_lower,
                           layout.u_upper)
        width = np.maximum(np.abs(expected), 1.0)
        assert np.all(np.abs(ours.u - expected) <= 1e-8 * width), (k, ours.u, expected)
        twin_active = twin.active
        warm_sizes.append(len(warm))
    assert max(warm_sizes) >= 50  # the hot start carries most of the transient's rows


@pytest.mark.parametrize("backend", ["osqp", "active_set"])
def test_reported_ram_is_the_workspace_size(tmp_path: Path, backend: str) -> None:
    """The static RAM `build` reports for our workspace is what the compiler allocates."""
    spec, _ = example("vsa_reaction_wheel")
    folder = tmp_path / spec.name
    made = generate(spec, folder, backend=backend)  # type: ignore[arg-type]
    probe = tmp_path / "size.c"
    probe.write_text(f'#include <stdio.h>\n#include "{spec.name}.h"\n'
                     f"int main(void) {{ printf(\"%lu\", (unsigned long)sizeof("
                     f"{spec.name}_workspace)); return 0; }}\n")
    exe = tmp_path / "size"
    subprocess.run(["gcc", "-std=c99", f"-I{folder}", *(f"-I{folder / d}" for d in
                    ("osqp", "osqp/inc/public", "osqp/inc/private")), str(probe), "-o",
                    str(exe)], check=True)
    assert int(subprocess.run([str(exe)], capture_output=True, text=True,
                              check=True).stdout) == made.workspace_bytes
    if backend == "active_set":
        assert made.workspace_bytes <= 64 * 1024 and made.solver_bytes == 0
