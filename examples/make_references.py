"""Write the reference trajectories of the cart-pole, double-pendulum and SEA-arm examples (numpy
only).

    python examples/make_references.py

Deterministic: the values are closed-form functions of t = k / rate and every float is written
with ``repr`` (shortest round-trip form), so a rerun gives byte-identical files. The VSA reference
(vsa_reference_16s.csv) is not made here.

Each motion is a chain of quintic smooth steps ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` (zero
velocity and acceleration at both ends) between held set points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RATE = 100  # samples per second of the CSVs (the controllers resample linearly on their grid)

# The SEA arm's first set point; sea_arm.yaml's initial state is the static equilibrium here.
SEA_ARM_START = (-0.6, 1.2)


def smoothstep(tau: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 on [0, 1], clamped outside."""
    s: np.ndarray = np.clip(tau, 0.0, 1.0)
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def moves(t: np.ndarray, start: float, steps: list[tuple[float, float, float]]) -> np.ndarray:
    """Start at ``start``; each ``(t0, duration, target)`` moves smoothly to ``target``."""
    value = np.full_like(t, start)
    previous = start
    for t0, duration, target in steps:  # consecutive, non-overlapping moves
        tau = (t - t0) / duration
        ramp = previous + (target - previous) * smoothstep(tau)
        value = np.where(tau >= 1.0, target, np.where(tau > 0.0, ramp, value))
        previous = target
    return value


def grid(duration: float) -> np.ndarray:
    n = round(duration * RATE)
    return np.arange(n + 1) / RATE  # k / 100: the double nearest each nominal instant


def write(path: Path, header: list[str], columns: list[np.ndarray]) -> None:
    lines = [",".join(header)]
    for row in zip(*columns):
        lines.append(",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def cartpole() -> None:
    """Cart position: 0 -> +0.4 m -> -0.4 m -> 0 inside the +-1 m track; pole upright."""
    t = grid(10.0)
    p = moves(t, 0.0, [(1.0, 1.0, 0.4), (4.0, 1.5, -0.4), (7.0, 1.0, 0.0)])
    write(HERE / "cartpole_reference.csv", ["t", "p_ref", "theta_ref"],
          [t, p, np.zeros_like(t)])


def double_pendulum() -> None:
    """Cart position: 0 -> +0.5 m -> -0.5 m inside the +-1 m track, both links upright. do-mpc's
    DIP example alternates its set point the same way (-0.8 m, then +0.8 m from t = 4 s, as a
    jump); here each move is a smooth step, as in the other references."""
    t = grid(10.0)
    x = moves(t, 0.0, [(1.0, 1.5, 0.5), (5.0, 2.0, -0.5)])
    zero = np.zeros_like(t)
    write(HERE / "double_pendulum_reference.csv", ["t", "x_ref", "theta1_ref", "theta2_ref"],
          [t, x, zero, zero])


def sea_arm() -> None:
    """Joint-space point-to-point motions between four configurations [rad]."""
    t = grid(7.0)
    q1_0, q2_0 = SEA_ARM_START
    q1 = moves(t, q1_0, [(0.5, 1.5, 0.4), (3.0, 1.5, 1.0), (5.0, 1.5, -0.2)])
    q2 = moves(t, q2_0, [(0.5, 1.5, 0.5), (3.0, 1.5, -0.4), (5.0, 1.5, 0.9)])
    write(HERE / "sea_arm_reference.csv", ["t", "q1_ref", "q2_ref"], [t, q1, q2])


if __name__ == "__main__":
    cartpole()
    double_pendulum()
    sea_arm()
