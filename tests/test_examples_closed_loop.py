"""Closed loops of the reference controller on the cart-pole and SEA-arm examples.

Thresholds are set about 25% above the values measured with the reference controller (numpy +
OSQP 1.x) and the measured values are noted next to them, so a regression in any stage of the
pipeline shows up here without the tests depending on the last digits of one platform.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from conftest import EXAMPLES, csv_mismatch, example, random_points, shifted_csv
from test_closed_loop import run

from slmpcgen.formulations.condensed import linearize
from slmpcgen.tools.simulate import SimulationResult, initial_conditions, load_reference

CASES = {
    # name: (reference CSV, samples, RMSE limit per output, violation limit per constraint)
    "cartpole": (
        "cartpole_reference.csv", 501,
        # measured: p 2.78e-3 m, theta 6.00e-2 rad (the pole must tip to move the cart)
        {"p": 3.5e-3, "theta": 7.5e-2},
        # measured: p 0 (the cart stays within +-0.41 m), dp 2.2e-6 m/s (active at 1 m/s)
        {"p": 1e-4, "dp": 1e-4}),
    "sea_arm": (
        "sea_arm_reference.csv", 701,
        # measured: q1 6.84e-4 rad, q2 3.49e-3 rad (q2 lags where motor 2 is speed limited)
        {"q1": 8.5e-4, "q2": 4.3e-3},
        # measured: phi1 0 (active, at 0.05999998), phi2 0, dth1 0, dth2 3.1e-7 rad/s (active)
        {"phi1": 1e-4, "phi2": 1e-4, "dth1": 1e-4, "dth2": 1e-4}),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def closed_loop(request: pytest.FixtureRequest) -> tuple[str, SimulationResult]:
    name = str(request.param)
    return name, run(name, CASES[name][0])


@pytest.mark.parametrize("name", sorted(CASES))
def test_initial_state_is_the_equilibrium_at_the_first_reference(name: str) -> None:
    spec, model = example(name)
    x0, u0 = initial_conditions(spec)
    assert np.abs(model.dynamics(x0, u0)).max() < 1e-9
    reference = load_reference(EXAMPLES / CASES[name][0], spec, None)
    np.testing.assert_allclose(model.outputs(x0, u0), reference.values[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", sorted(CASES))
def test_mass_matrix_is_symmetric_positive_definite(name: str) -> None:
    """Both mass matrices are physical inertia matrices: SPD at x0 and at the test points."""
    spec, model = example(name)
    sym = model.model
    mass = sp.lambdify([*sym.x, *sym.u], sym.mass, "numpy")
    points = [initial_conditions(spec), *random_points(name, 20, seed=13)]
    for x, u in points:
        m = np.asarray(mass(*x, *u), dtype=float)
        # exact on any CPU: M[i, j] and M[j, i] are the same sympy expression, evaluated alike
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 0.0


def test_cartpole_state_matrix_is_singular_at_the_initial_state() -> None:
    """Nothing depends on the cart position: A_c has a zero column and is singular."""
    spec, model = example("cartpole")
    x0, u0 = initial_conditions(spec)
    lin = linearize(model, x0, u0)
    assert np.linalg.matrix_rank(lin.A_c) < spec.nx
    # exact: the Jacobian column is a structural (symbolic) zero
    np.testing.assert_array_equal(lin.A_c[:, spec.states.index("p")], np.zeros(spec.nx))


def test_tracks_the_reference(closed_loop: tuple[str, SimulationResult]) -> None:
    name, result = closed_loop
    _, samples, rmse_limits, _ = CASES[name]
    m = result.metrics
    assert len(result.t) == samples
    assert dict(m.status_counts) == {"solved": samples}
    for output, rmse in zip(m.output_names, m.rmse):
        assert rmse <= rmse_limits[output], (name, output, rmse)


def test_respects_bounds_and_constraints_on_the_plant(
        closed_loop: tuple[str, SimulationResult]) -> None:
    name, result = closed_loop
    violation_limits = CASES[name][3]
    m = result.metrics
    # exact on any CPU: every controller clips its input to the bounds before it is applied
    assert max(m.max_input_violation) == 0.0
    assert set(m.constraint_names) == set(violation_limits)
    for constraint, violation in zip(m.constraint_names, m.max_violation):
        assert violation <= violation_limits[constraint], (name, constraint, violation)


def _make_references(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """The reference CSVs as a fresh run of examples/make_references.py writes them."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_references",
                                                  EXAMPLES / "make_references.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "HERE", tmp_path)
    module.cartpole()
    module.sea_arm()
    return {CASES[name][0]: (tmp_path / CASES[name][0]).read_text(encoding="utf-8")
            for name in sorted(CASES)}


def test_reference_csvs_are_what_make_references_writes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The committed references are what the generator script writes, every value within
    CSV_RTOL/CSV_ATOL (conftest: numpy's last bits differ between CPUs, so not byte for byte)."""
    for csv, text in _make_references(tmp_path, monkeypatch).items():
        committed = (EXAMPLES / csv).read_text(encoding="utf-8")
        assert csv_mismatch(text, committed) is None, (csv, csv_mismatch(text, committed))


def test_reference_csv_comparison_allows_another_cpus_last_bits(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every regenerated value one ulp (and 4 ulps) off still matches; a value 1e-9 off, a
    missing row or another header does not."""
    for csv, text in _make_references(tmp_path, monkeypatch).items():
        committed = (EXAMPLES / csv).read_text(encoding="utf-8")
        for ulps in (1, 4):
            moved = shifted_csv(text, ulps)
            assert moved != text
            assert csv_mismatch(moved, committed) is None, (csv, ulps)
        off = csv_mismatch(shifted_csv(text, 1, row=200, by=1e-9), committed)
        assert off is not None and off.startswith("line 201, field 3: "), (csv, off)
        assert csv_mismatch(text.rsplit("\n", 2)[0] + "\n", committed) is not None
        assert csv_mismatch(text.replace("t,", "time,", 1), committed) is not None
