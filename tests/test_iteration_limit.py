"""The iteration limit: the generated step returns WARN_NOT_SOLVED and the solver's iterate at
the limit, clipped to the input bounds.

For the active-set backend that iterate is the best one the dual method has: it minimizes the
cost subject to the rows added so far, and the cost of the successive iterates only increases
towards the optimum (each is a lower bound of it, the dual objective). The test replays a
transient of the VSA closed loop with ``solver.max_iter`` lowered so that it binds, and checks
the C step against the numpy twin run to the same limit from the same (cold) start: the same
status, and the applied input ``clip(u_prev + du_0)`` of the twin's iterate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import EXAMPLES, example, reference_closed_loop

from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import load_spec
from slmpcgen.native.loader import GeneratedController

LIMIT = 6


def test_limit_returns_the_clipped_iterate_with_its_status(tmp_path: Path) -> None:
    text = (EXAMPLES / "vsa_reaction_wheel.yaml").read_text()
    assert "  max_iter: 4000" in text
    model_file = tmp_path / "vsa_reaction_wheel.yaml"
    model_file.write_text(text.replace("  max_iter: 4000", f"  max_iter: {LIMIT}"))
    spec = load_spec(model_file)
    _, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    lower, upper = np.asarray(layout.u_lower), np.asarray(layout.u_upper)
    c = GeneratedController(generate(spec, tmp_path / spec.name).folder, tmp_path / "build")
    loop = reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv")
    reference = ReferenceController(spec, model=model)
    limited = 0
    for k in range(75, 130):  # the first step of the reference and its transient
        u_prev = loop.u[k - 1]
        preview = loop.r[k + 1: k + 1 + spec.mpc.horizon]
        if preview.shape[0] < spec.mpc.horizon:
            break
        c.reset(u_prev)  # cold start, as the twin
        out = c.step(loop.x[k], preview)
        reference.reset(u_prev)
        qp = reference.build_qp(loop.x[k], preview)[-1]
        twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u, max_iter=LIMIT)
        assert np.all(out.u >= lower) and np.all(out.u <= upper)
        if twin.status == QpStatus.MAX_ITER:
            limited += 1
            assert out.status == "warn_not_solved", k
            assert out.iterations == LIMIT
            expected = np.clip(u_prev + twin.x[: spec.nu], lower, upper)
            np.testing.assert_allclose(out.u, expected, rtol=0, atol=1e-8)
            # a lower bound of the optimum: the cost of the iterate does not exceed the optimum's
            full = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u)
            assert full.status == QpStatus.OK
            cost = 0.5 * twin.x @ qp.P @ twin.x + qp.q @ twin.x
            best = 0.5 * full.x @ qp.P @ full.x + qp.q @ full.x
            assert cost <= best + 1e-9 * max(1.0, abs(best))
        else:
            assert out.status == "solved", k
    assert limited >= 5  # the limit did bind on this transient
