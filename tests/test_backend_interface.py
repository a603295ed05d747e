"""The backend interface is closed: a backend defined in the tests only (``toy_backend``: the
unconstrained minimum ``du = -P^-1 q``, in C and in numpy), registered at run time, is generated,
compiled, validated stage by stage and closes the loop, without a file of the package changed.

Also the table itself: every registered backend declares what the rest of slmpcgen reads of it,
and an ``active_set`` build carries no word of OSQP.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example
from toy_backend import TOY

from slmpcgen.backends.active_set import ActiveSetBackend
from slmpcgen.backends.registry import BACKENDS, register, unregister
from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.codegen.manifest import read_build
from slmpcgen.errors import ModelFileError
from slmpcgen.model.spec import load_spec
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions
from slmpcgen.tools.validate import validate_model

#: A damped pendulum driven by a torque, no bounds and no constraints: its QP has no rows.
PENDULUM = """\
name: toypend
parameters: {g: 9.81, l: 0.5, d: 0.2}
states: [theta, omega]
inputs: [tau]
dynamics:
  theta: omega
  omega: -g/l*sin(theta) - d*omega + tau
outputs:
  theta: theta
mpc:
  sample_time: 0.02
  horizon: 12
  output_weights: [10.0]
  input_rate_weights: [0.1]
solver:
  backend: toy
simulation:
  initial_state: [0.3, 0.0]
"""


@pytest.fixture
def toy() -> Iterator[None]:
    register(TOY)
    try:
        yield
    finally:
        unregister(TOY.name)


@pytest.fixture
def pendulum(tmp_path: Path, toy: None) -> Path:
    path = tmp_path / "toypend.yaml"
    path.write_text(PENDULUM, encoding="utf-8")
    return path


def test_toy_backend_generates_and_validates(pendulum: Path, tmp_path: Path) -> None:
    """Every stage of validate passes on the toy build: the model, the discretization, the QP
    (against the numpy reference) and the solver (the C's du against numpy's -P^-1 q, 1e-9
    relative: a Cholesky solve of a QP with cond(P) ~ 1e3 is accurate to ~1e-13)."""
    report = validate_model(pendulum, count=8)
    assert report.passed, [c for c in report.checks if not c.passed]
    solver = [c for c in report.checks if c.stage == "solver"]
    assert solver and all(c.points == 8 for c in solver)


def test_toy_step_is_the_unconstrained_minimum(pendulum: Path, tmp_path: Path) -> None:
    """A C step applies u_prev + du_0 with du = -P^-1 q of the C's own QP (checked with numpy
    here, independently of validate), and its manifest names the toy backend."""
    spec = load_spec(pendulum)
    folder = tmp_path / "out"
    generate(spec, folder)
    built = read_build(folder)
    assert (built.backend, built.prefix) == ("toy", "toypend")
    assert [path for path, _ in built.sources] == [
        "toypend.c", "toypend_condense.c", "toypend_solver.c", "toypend_model.c",
        "toypend_linalg.c"]
    assert built.include_dirs == ()
    c = GeneratedController(folder, tmp_path / "build")
    x0, u0 = initial_conditions(spec)
    preview = np.zeros((spec.mpc.horizon, 1))
    c.reset(u0)
    c.linearize(x0, u0)
    c.discretize()
    qp = c.condense(x0, preview, np.triu(np.ones((12, 12), dtype=bool)), np.zeros((0, 12), bool))
    expected = u0 + np.linalg.solve(qp.P, -qp.q)[:1]
    c.reset(u0)
    step = c.step(x0, preview)
    assert step.status == "solved"
    np.testing.assert_allclose(step.u, expected, rtol=1e-9, atol=1e-12)
    # the pendulum is pulled towards theta = 0: the torque opposes the initial angle
    assert step.u[0] < 0


def test_toy_backend_refuses_a_model_with_rows(toy: None, tmp_path: Path) -> None:
    """The backend's own refusal is the model file's error, naming the key."""
    path = tmp_path / "bounded.yaml"
    path.write_text(PENDULUM + "input_bounds:\n  tau: [-1, 1]\n", encoding="utf-8")
    with pytest.raises(ModelFileError, match=r"solver\.backend.*without rows"):
        load_spec(path)


def test_registered_names_only() -> None:
    """The toy is not in the table unless a test registers it."""
    assert set(BACKENDS) == {"osqp", "active_set", "ipm"}


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_build_files_follow_the_backend(backend: str, tmp_path: Path) -> None:
    """The header and the build files speak of the backend built: no word of OSQP in an
    active_set build's header, Makefile and CMake snippet, and every -I folder of the
    Makefile exists. (Other files may name OSQP's conventions, which the formulation follows
    for every backend: "OSQP's CSC values", "OSQP's infinity".)"""
    spec, _ = example("cartpole")
    folder = tmp_path / backend
    generate(spec, folder, backend=backend)
    texts = {name: (folder / name).read_text(encoding="utf-8")
             for name in ("cartpole.h", "Makefile", "cartpole.cmake")}
    for name, text in texts.items():
        if backend == "active_set":
            assert not re.search("osqp|admm", text, re.I), name
    for flag in re.findall(r"-I(\S+)", texts["Makefile"]):
        assert (folder / flag).is_dir(), flag
    assert "/*  */" not in texts["cartpole.h"]  # no empty member comment
    subprocess.run(["make", "-s", "-C", str(folder), "libcartpole.a"], check=True,
                   capture_output=True)


def test_a_bug_in_a_backend_is_a_traceback_not_a_user_error(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Only SlmpcgenError is a one-line user error (exit 2); anything else raised in our code
    (here a KeyError in a backend's context) propagates: exit 1 with the exception."""

    def broken(self: ActiveSetBackend, build: object) -> dict[str, object]:
        raise KeyError("a bug of ours")

    monkeypatch.setattr(ActiveSetBackend, "context", broken)
    result = CliRunner().invoke(main, ["build", str(EXAMPLES / "cartpole.yaml"), "-o",
                                       str(tmp_path / "out"), "--backend", "active_set"])
    assert result.exit_code == 1
    assert isinstance(result.exception, KeyError)
    assert "error:" not in result.output
