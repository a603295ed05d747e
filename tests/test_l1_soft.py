"""Soft constraints with ``quadratic: 0``, a pure (exact) L1 penalty (issue 14).

The QP is then only positive semidefinite in the slacks, which OSQP solves and the dual
active-set method does not: the osqp backend accepts it, active_set refuses it naming the key.
The oracle is exact: the hard QP solved by the dual active-set method, whose solution with zero
slacks (and its multipliers mapped onto the soft rows) must satisfy the KKT conditions of the
L1-soft QP, which for a convex QP proves it optimal there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example

from slmpcgen.backends.qp_dense import QpStatus, kkt, solve_qp_dual
from slmpcgen.cli import main
from slmpcgen.errors import ModelFileError
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.tools.simulate import initial_conditions

VSA = EXAMPLES / "vsa_reaction_wheel.yaml"


def l1_vsa(folder: Path, backend: str = "osqp") -> Path:
    """The VSA example with its actuator-speed limits soft under a pure L1 penalty."""
    text = VSA.read_text().replace("  max_iter: 4000", f"  backend: {backend}\n  max_iter: 4000")
    for name in ("dth1", "dth2"):
        text = text.replace(f"  {name}: [-5, 5]", f"  {name}: {{bounds: [-5, 5], soft: "
                            "{linear: 1000, quadratic: 0}}", 1)
    path = folder / "vsa_reaction_wheel.yaml"
    path.write_text(text)
    return path


def test_active_set_refuses_a_pure_l1_penalty(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match=r"constraints\.dth1\.soft\.quadratic: 0 \(a pure "
                       r"L1 penalty\) needs the osqp backend"):
        load_spec(l1_vsa(tmp_path, "active_set"))


def test_l1_penalty_is_exact_where_the_hard_qp_is_feasible(tmp_path: Path) -> None:
    """At 6 perturbed states the hard QP's solution with zero slacks is optimal for the L1-soft
    QP: KKT residuals at rounding level (1e-9), the slacks' multipliers of the right sign (the
    hard multipliers of each soft constraint sum below its linear weight 1000), and soft rows at
    a bound in most samples (else the test would prove nothing)."""
    spec: ModelSpec = load_spec(l1_vsa(tmp_path))
    hard_spec, model = example("vsa_reaction_wheel")
    layout = make_layout(spec)
    x0, u0 = initial_conditions(spec)
    rng = np.random.default_rng(11)
    binding = 0
    for _ in range(6):
        x = x0 + rng.normal(size=spec.nx) * 0.05
        preview = np.tile([x0[0] + rng.normal() * 0.3, 0.0], (spec.mpc.horizon, 1))
        qps = []
        for s in (hard_spec, spec):
            c = ReferenceController(s, model=model)
            c.reset(u0)
            qps.append(c.build_qp(x, preview)[-1])
        hard_qp, soft_qp = qps
        hard = solve_qp_dual(hard_qp.P, hard_qp.q, hard_qp.A, hard_qp.l, hard_qp.u)
        assert hard.status == QpStatus.OK
        x_soft = np.concatenate([hard.x, np.zeros(layout.n_soft)])
        y = np.zeros(layout.n_con)
        y[:layout.soft_rows] = hard.y
        for k, c in enumerate(layout.soft):
            spent = 0.0
            for i in range(layout.horizon):
                row = i * layout.ng + c
                if hard.y[row] > 0:  # an upper side: it lives in the soft upper rows
                    y[layout.soft_rows + i * layout.n_soft + k], y[row] = hard.y[row], 0.0
                spent += abs(hard.y[row])
            binding += spent > 0
            assert spent < 1000.0
            y[layout.slack_rows + k] = -(1000.0 - spent)  # s_k >= 0 active
        res = kkt(soft_qp.P, soft_qp.q, soft_qp.A, soft_qp.l, soft_qp.u, x_soft, y)
        assert max(res.primal, res.dual_sign, res.complementarity, res.stationarity) < 1e-9, res
    assert binding >= 6  # of 12 (constraint, sample) pairs: the speed limits do bind


def test_generated_osqp_c_validates_with_a_pure_l1_penalty(tmp_path: Path) -> None:
    path = l1_vsa(tmp_path)
    result = CliRunner().invoke(main, ["validate", str(path), "--points", "3"])
    assert result.exit_code == 0, result.output
    assert "all 10 checks passed" in result.output
