"""The Python API in a script (or a notebook): load a model, build its C controller, take one
step next to the numpy reference, and close the loop against the nonlinear plant.

    python examples/python_api.py [DURATION_SECONDS]

Run by tests/test_python_api.py, which checks what it prints.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import slmpcgen

HERE = Path(__file__).resolve().parent


def main(duration: float) -> int:
    model = slmpcgen.load(HERE / "cartpole.yaml")
    print(f"model {model.name}: {model.spec.nx} states, {model.spec.nu} input(s), "
          f"horizon {model.spec.mpc.horizon}")
    with tempfile.TemporaryDirectory() as tmp:
        c = model.build(Path(tmp) / model.name)  # generate, compile, load

        # one step from the initial state, towards outputs 0.1 above the current ones
        x0, u0 = model.initial_conditions()
        preview = np.tile(model.numeric.outputs(x0, u0) + 0.1, (model.spec.mpc.horizon, 1))
        c.reset(u0)
        step = c.step(x0, preview)
        reference = model.reference_controller()
        reference.reset(u0)
        expected = reference.step(x0, preview)
        print(f"first input: C {step.u[0]:.6f} ({step.status}), numpy reference "
              f"{expected.u[0]:.6f} ({expected.status})")

        # the closed loop with the C controller on the model's reference CSV
        run = model.simulate(controller=c, duration=duration)
        solved = sum(s == "solved" for s in run.statuses)
        print(f"closed loop: {len(run.t)} steps, {solved} solved, RMSE "
              + ", ".join(f"{name} {value:.4g}" for name, value
                          in zip(model.spec.output_names, run.metrics.rmse)))
        return 0 if solved == len(run.t) else 1


if __name__ == "__main__":
    sys.exit(main(float(sys.argv[1]) if len(sys.argv) > 1 else 2.0))
