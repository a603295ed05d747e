"""The plant's effects (model file ``plant:``, ``simulate`` options): each checked against an
independent computation, not against the code that applies it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example
from scipy.integrate import solve_ivp

from slmpcgen.cli import main
from slmpcgen.formulations.condensed import ReferenceController
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.plant import (
    InputDisturbance,
    ParameterValue,
    PlantOptionError,
    PlantSpec,
    Saturation,
    with_options,
)
from slmpcgen.model.spec import load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.plant import make_plant
from slmpcgen.tools.simulate import (
    PLANT_ATOL,
    PLANT_RTOL,
    SimulationResult,
    initial_conditions,
    load_reference,
    simulate,
)

DURATION = 0.5  # cartpole: 26 samples of 20 ms


class Recording:
    """A controller that remembers the states it was given."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.seen: list[np.ndarray] = []

    def reset(self, u_prev: np.ndarray) -> None:
        self.inner.reset(u_prev)

    def step(self, x: np.ndarray, preview: np.ndarray) -> Any:
        self.seen.append(np.array(x, dtype=float))
        return self.inner.step(x, preview)


def run(plant: PlantSpec | None, model: NumericModel | None = None
        ) -> tuple[SimulationResult, Recording]:
    spec, nominal = example("cartpole")
    reference = load_reference(EXAMPLES / "cartpole_reference.csv", spec, DURATION)
    x0, u0 = initial_conditions(spec)
    x0 = x0 + 0.05 * (np.array(spec.states) == "theta")  # off upright: the controller acts
    controller = Recording(ReferenceController(spec, model=nominal))
    chosen = None if plant is None else make_plant(spec, nominal, plant)
    return simulate(spec, nominal, controller, reference, x0, u0, plant=chosen), controller


def integrate(model: NumericModel, x0: np.ndarray, inputs: np.ndarray, ts: float) -> np.ndarray:
    """The plant's states at the samples for the inputs held over each sample (its own loop)."""
    xs = [np.array(x0, dtype=float)]
    for u in inputs[:-1]:
        sol = solve_ivp(lambda _t, x, u=u: model.dynamics(x, u), (0.0, ts), xs[-1],
                        method="DOP853", rtol=PLANT_RTOL, atol=PLANT_ATOL)
        xs.append(sol.y[:, -1])
    return np.array(xs)


def test_the_ideal_plant_is_the_loop_without_a_plant() -> None:
    bare, _ = run(None)
    ideal, _ = run(PlantSpec(seed=5))  # a seed alone is no effect
    for name in ("x", "u", "y", "g"):
        np.testing.assert_array_equal(getattr(ideal, name), getattr(bare, name))
    assert ideal.plant is None and ideal.x_measured is None and ideal.u_applied is None


def test_delay_applies_the_controller_outputs_d_samples_later() -> None:
    spec, nominal = example("cartpole")
    _, u0 = initial_conditions(spec)
    d = 2
    result, _ = run(PlantSpec(delay=d))
    shifted = np.vstack([np.tile(u0, (d, 1)), result.u[:-d]])
    assert result.u_applied is not None
    np.testing.assert_array_equal(result.u_applied, shifted)
    # the plant was driven by them: integrated here from the shifted outputs alone
    x = integrate(nominal, result.x[0], shifted, spec.mpc.sample_time)
    np.testing.assert_allclose(result.x, x, rtol=0, atol=1e-9)
    undelayed = integrate(nominal, result.x[0], result.u, spec.mpc.sample_time)
    assert np.abs(undelayed - result.x).max() > 1e-4  # the check can tell a delay


def test_the_controller_sees_the_state_plus_the_seeded_noise() -> None:
    spec, _ = example("cartpole")
    std = {"theta": 2e-3, "dp": 1e-2}
    result, controller = run(PlantSpec(noise=tuple(std.items()), seed=11))
    n = len(result.t)
    # regenerated from the documented recipe: first child of SeedSequence(seed), (n, n_x)
    rng = np.random.default_rng(np.random.SeedSequence(11).spawn(2)[0])
    scale = np.array([std.get(s, 0.0) for s in spec.states])
    expected = result.x + rng.standard_normal((n, spec.nx)) * scale
    np.testing.assert_array_equal(np.array(controller.seen), expected)
    assert result.x_measured is not None
    np.testing.assert_array_equal(result.x_measured, expected)
    assert np.all(expected[:, spec.states.index("p")] == result.x[:, spec.states.index("p")])
    other, seen_other = run(PlantSpec(noise=tuple(std.items()), seed=12))
    assert not np.array_equal(np.array(seen_other.seen) - other.x, expected - result.x)


def test_mismatch_runs_the_plant_with_the_changed_parameter(tmp_path: Path) -> None:
    spec, nominal = example("cartpole")
    result, _ = run(PlantSpec(parameters=(ParameterValue("m_p", 0.1, relative=True),)))
    text = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    assert "  m_p: 0.2 " in text
    changed = tmp_path / "cartpole.yaml"
    changed.write_text(text.replace("  m_p: 0.2 ", "  m_p: 0.22 "), encoding="utf-8")
    heavier = NumericModel(build_symbolic(load_spec(changed)))
    x = integrate(heavier, result.x[0], result.u, spec.mpc.sample_time)
    np.testing.assert_allclose(result.x, x, rtol=0, atol=1e-9)
    as_model = integrate(nominal, result.x[0], result.u, spec.mpc.sample_time)
    assert np.abs(as_model - result.x).max() > 1e-5  # the check can tell the mismatch
    # absolute: the same plant
    absolute, _ = run(PlantSpec(parameters=(ParameterValue("m_p", 0.2 * 1.1),)))
    np.testing.assert_array_equal(absolute.x, result.x)


def test_saturation_clips_and_disturbances_add() -> None:
    spec, _ = example("cartpole")
    free, _ = run(None)
    limit = 0.5 * float(np.abs(free.u).max())
    plant = PlantSpec(saturation=(Saturation("F", -limit, limit),),
                      disturbances=(InputDisturbance("F", step=0.3, time=0.2, white=0.05),),
                      seed=4)
    result, _ = run(plant)
    n = len(result.t)
    rng = np.random.default_rng(np.random.SeedSequence(4).spawn(2)[1])
    white = rng.standard_normal((n, spec.nu)) * 0.05
    step = np.where(result.t >= 0.2 - 1e-12, 0.3, 0.0)[:, None]
    assert result.u_applied is not None
    np.testing.assert_allclose(result.u_applied, np.clip(result.u, -limit, limit) + step + white,
                               rtol=0, atol=1e-15)
    assert np.any(np.abs(result.u) > limit)  # some commands were clipped
    assert result.plant is not None
    assert result.plant.effects() == ("step 0.3 on F at 0.2 s", "white 0.05 on F (seed 4)",
                                      f"saturation F [{-limit:g}, {limit:g}]")


def test_the_model_file_plant_section_is_read(tmp_path: Path) -> None:
    text = (EXAMPLES / "cartpole.yaml").read_text(encoding="utf-8")
    path = tmp_path / "cartpole.yaml"
    path.write_text(text + "plant:\n  parameters: {m_p: '+10%', l: 0.3}\n  noise: {theta: 0.001}"
                    "\n  delay: 1\n  seed: 7\n  disturbance: {F: {step: 0.5, time: 1}}\n"
                    "  saturation: {F: [null, 4]}\n", encoding="utf-8")
    plant = load_spec(path).plant
    assert plant == PlantSpec(
        parameters=(ParameterValue("m_p", 0.1, True), ParameterValue("l", 0.3)),
        noise=(("theta", 0.001),), delay=1,
        disturbances=(InputDisturbance("F", step=0.5, time=1.0),),
        saturation=(Saturation("F", None, 4.0),), seed=7)
    assert load_spec(EXAMPLES / "cartpole.yaml").plant is None
    path.write_text(text + "plant:\n  noise:\n  delay:\n", encoding="utf-8")  # written empty
    assert load_spec(path).plant == PlantSpec()
    path.write_text(text + "plant:\n  parameters: {m_p: '+10%', l: 0.3}\n", encoding="utf-8")
    # the options override and extend it
    spec = load_spec(path)
    merged = with_options(plant, dict(spec.parameters), spec.states, mismatch=["m_p=0.25"],
                          noise=["dp=0.01"], delay=3, seed=1)
    assert merged.parameters == (ParameterValue("m_p", 0.25), ParameterValue("l", 0.3))
    assert merged.noise == (("theta", 0.001), ("dp", 0.01))
    assert (merged.delay, merged.seed) == (3, 1)


@pytest.mark.parametrize("option, message", [
    (["--mismatch", "mass=1"], "--mismatch 'mass=1': 'mass' is not a parameter of the model"),
    (["--mismatch", "m_p"], "--mismatch 'm_p': expected NAME=VALUE|+10%"),
    (["--mismatch", "m_p=heavy"], "expected a number or a relative change such as +10%"),
    (["--noise", "F=0.1"], "--noise 'F=0.1': 'F' is not a state"),
    (["--noise", "p=-1"], "expected a standard deviation >= 0"),
    (["--initial", "q=1"], "--initial 'q=1': 'q' is not a state"),
])
def test_bad_plant_options_are_one_line(option: list[str], message: str) -> None:
    result = CliRunner().invoke(main, ["simulate", str(EXAMPLES / "cartpole.yaml"),
                                       "--duration", "0.1", *option])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: ") and message in result.stderr, result.stderr


def test_simulate_says_which_effects_were_on() -> None:
    model = str(EXAMPLES / "cartpole.yaml")
    plain = CliRunner().invoke(main, ["simulate", model, "--duration", "0.1"])
    assert plain.exit_code == 0 and "plant:" not in plain.stdout
    result = CliRunner().invoke(main, ["simulate", model, "--duration", "0.1", "--delay", "1",
                                       "--mismatch", "m_p=+10%", "--noise", "theta=0.001",
                                       "--seed", "3", "--initial", "theta=0.01"])
    assert result.exit_code == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[1] == "plant: mismatch m_p +10%; noise theta 0.001 (seed 3); delay 1 sample"


def test_option_errors_are_typed() -> None:
    with pytest.raises(PlantOptionError, match="--delay 5000"):
        with_options(None, {}, ("x",), delay=5000)


def test_a_runtime_parameter_is_changed_without_a_rebuild(tmp_path: Path) -> None:
    from test_malformed import VALID

    from slmpcgen.tools.plant import plant_model

    path = tmp_path / "dint.yaml"
    path.write_text(VALID.replace("  m: 2.0\n", "  m: {value: 2.0, runtime: true, range: [1, 4]}"
                                  "\n"), encoding="utf-8")
    spec = load_spec(path)
    nominal = NumericModel(build_symbolic(spec))
    heavier = plant_model(spec, nominal, PlantSpec(parameters=(ParameterValue("m", 0.5, True),)))
    assert heavier.p.tolist() == [3.0] and nominal.p.tolist() == [2.0]
    constant = tmp_path / "constant.yaml"
    constant.write_text(VALID.replace("  m: 2.0\n", "  m: 3.0\n"), encoding="utf-8")
    reference = NumericModel(build_symbolic(load_spec(constant)))
    x, u = np.array([0.3, -0.2]), np.array([0.7])
    np.testing.assert_allclose(heavier.dynamics(x, u), reference.dynamics(x, u), rtol=1e-15)
    # relative to the nominal's value (simulate --param m=4): 4 * 1.5
    at_four = plant_model(spec, nominal.with_parameters(np.array([4.0])),
                          PlantSpec(parameters=(ParameterValue("m", 0.5, True),)))
    assert at_four.p.tolist() == [6.0]
    # a constant parameter changed with it: rebuilt, the runtime one still set
    both = plant_model(spec, nominal, PlantSpec(parameters=(ParameterValue("m", 3.0),
                                                            ParameterValue("c", 0.2))))
    assert both.p.tolist() == [3.0]
    assert not np.allclose(both.dynamics(x, u), heavier.dynamics(x, u))
