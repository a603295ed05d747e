"""Write the three-joint VSA chain example: examples/vsa_chain3.yaml and its reference CSV.

    python examples/make_vsa_chain3.py

A planar 3R arm in a vertical plane; every joint is the paper's variable-stiffness joint (two
antagonistic motors pulling through nonlinear elastic elements, exactly as in
vsa_reaction_wheel.yaml) and every link carries a reaction wheel. The mechanical part is not
written by hand: this script builds the kinetic and potential energy of the links and wheels
with sympy and derives from them

* the 6x6 mass matrix ``M(q)`` over ``(dpsi_1..3, dzeta_1..3)`` (the Hessian of the kinetic
  energy in the rates),
* the Coriolis and centrifugal terms ``c_i = sum_jk Gamma_ijk dq_j dq_k`` with the Christoffel
  symbols ``Gamma_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2``,
* the gravity torques ``G_i = dV/dq_i``,

and prints them into the model file as expression strings over the parameter names. The
initial state, the static equilibrium at the first reference sample, is computed here in exact
arithmetic (sympy, 50 digits) and rounded once to binary64.

Deterministic: sympy's printer orders terms canonically, every float is written with ``repr``
(shortest round-trip form), so a rerun gives byte-identical files (also under another
PYTHONHASHSEED).
"""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import sympy as sp
from sympy.simplify.fu import TR8

HERE = Path(__file__).resolve().parent
NAME = "vsa_chain3"
RATE = 100  # samples per second of the reference CSV
JOINTS = (1, 2, 3)

# name, value, comment. The actuator parameters are shared by the three joints (each joint is
# the paper's joint, Section III-A, with delta0 and the offsets of errata 8).
ACTUATOR = [
    ("rho", 0.013, "joint pulley radius [m]"),
    ("rho_p", 0.022, "actuator pulley radius [m]"),
    ("alpha1", 12400, "NEE 1: T1 = alpha1 delta1^2 + beta1 delta1 [N/m^2]"),
    ("beta1", 1360, "[N/m]"),
    ("alpha2", 13600, "NEE 2 [N/m^2]"),
    ("beta2", 1350, "[N/m]"),
    ("J_m", 1.39e-3, "actuator rotor inertia (through the gearbox) [kg m^2]"),
    ("b_m", 0.02, "actuator damping [N m s]"),
    ("K_m", 0.972, "actuator torque constant [N m/A]"),
    ("delta0", 0.015, "initial NEE compression [m] (errata 8)"),
    ("th1_0", 0.0, "actuator offsets [rad] (errata 8)"),
    ("th2_0", 0.0, ""),
    ("k_w", 0.131, "wheel motor torque constant (the paper's, on every link) [N m/A]"),
    ("b_w", 1.5e-4, "wheel viscous friction [N m s]"),
    ("g", 9.81, "gravity [m/s^2]"),
]
# Link 1 and wheel 1 are the paper's; links 2 and 3 are lighter and shorter, with smaller
# wheels, and built like the paper's link (radius of gyration about 0.1 m; the paper's is
# 0.13 m). Much smaller distal inertias make the condensed QP badly conditioned: with
# J_l2 = 1e-3 and J_l3 = 4e-4, cond(P) reaches 1e8 (2e5 for the one-joint example) and OSQP
# at eps 1e-12 no longer meets the 1e-8 of tests/test_prediction.py's closed-form check. The
# joint-1 actuator, like the paper's, holds about 0.6 N m with co-contraction (delta1 + delta2
# = 2 delta0), which limits how far the chain may lean out of the vertical.
LINKS = [
    ("m_l1", 0.559, "link 1 mass [kg] (the paper's link)"),
    ("J_l1", 9.64e-3, "link 1 inertia about its centre of mass [kg m^2]"),
    ("L_l1", 0.166, "joint 1 to link 1 centre of mass [m]"),
    ("l_1", 0.22, "link 1 length, joint 1 to joint 2 [m]"),
    ("b_l1", 6.2e-3, "joint 1 viscous friction [N m s]"),
    ("m_w1", 0.277, "wheel 1 mass [kg] (the paper's wheel)"),
    ("J_w1", 0.35e-3, "wheel 1 inertia [kg m^2]"),
    ("L_w1", 0.100, "joint 1 to wheel 1 centre [m]"),
    ("m_l2", 0.30, "link 2 mass [kg]"),
    ("J_l2", 3.0e-3, "link 2 inertia about its centre of mass [kg m^2]"),
    ("L_l2", 0.10, "joint 2 to link 2 centre of mass [m]"),
    ("l_2", 0.18, "link 2 length, joint 2 to joint 3 [m]"),
    ("b_l2", 6.2e-3, "joint 2 viscous friction [N m s]"),
    ("m_w2", 0.12, "wheel 2 mass [kg]"),
    ("J_w2", 0.15e-3, "wheel 2 inertia [kg m^2]"),
    ("L_w2", 0.08, "joint 2 to wheel 2 centre [m]"),
    ("m_l3", 0.20, "link 3 mass [kg]"),
    ("J_l3", 2.0e-3, "link 3 inertia about its centre of mass [kg m^2]"),
    ("L_l3", 0.08, "joint 3 to link 3 centre of mass [m]"),
    ("b_l3", 6.2e-3, "joint 3 viscous friction [N m s]"),
    ("m_w3", 0.08, "wheel 3 mass [kg]"),
    ("J_w3", 0.1e-3, "wheel 3 inertia [kg m^2]"),
    ("L_w3", 0.06, "joint 3 to wheel 3 centre [m]"),
]
PARAMETERS = ACTUATOR + LINKS
VALUES = {name: value for name, value, _ in PARAMETERS}

# Reference set points (psi_1, psi_2, psi_3) [deg]: psi_1 from the horizontal (hanging is
# -90), psi_2 and psi_3 relative to the previous link. The chain starts leaning out at START
# and moves around the hanging configuration; the distal joints partly fold back so the static
# load of joint 1 stays well within its actuator. The first move is quick (0.4 s): the reaction
# of the distal links drives motor 2 of joint 1 and motor 1 of joint 2 to their 5 rad/s speed
# limit, and the controller helps with the wheels; the others take 1 s and leave every
# constraint inactive.
START = (-96.0, 12.0, 10.0)
MOVES = [  # (start time [s], duration [s], target set point [deg])
    (0.5, 0.4, (-88.0, -16.0, -12.0)),
    (2.0, 1.0, (-92.0, 20.0, -20.0)),
    (4.0, 1.0, (-90.0, 0.0, 0.0)),
]
DURATION = 6.0


def sym(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


P = {name: sym(name) for name in VALUES}
PSI = [sym(f"psi_{i}") for i in JOINTS]
DPSI = [sym(f"dpsi_{i}") for i in JOINTS]
ZETA = [sym(f"zeta_{i}") for i in JOINTS]  # wheel angles relative to their links (cyclic)
DZETA = [sym(f"dzeta_{i}") for i in JOINTS]
Q = PSI + ZETA
DQ = DPSI + DZETA


# --- mechanics ------------------------------------------------------------------------------

def energies() -> tuple[sp.Expr, sp.Expr]:
    """Kinetic and potential energy of the three links and wheels.

    Link i has the absolute angle phi_i = psi_1 + ... + psi_i; its centre of mass lies L_li and
    its wheel centre L_wi from joint i along the link, joint i+1 at l_i. Each wheel is a point
    mass plus its spin inertia J_wi about the absolute angle phi_i + zeta_i. Gravity along -y.
    """
    phi = [sum(PSI[:i + 1]) for i in range(3)]
    kinetic = sp.Integer(0)
    potential = sp.Integer(0)
    for i in range(3):
        n = i + 1
        base_x = sum((P[f"l_{j + 1}"] * sp.cos(phi[j]) for j in range(i)), sp.Integer(0))
        base_y = sum((P[f"l_{j + 1}"] * sp.sin(phi[j]) for j in range(i)), sp.Integer(0))
        for mass, dist in ((P[f"m_l{n}"], P[f"L_l{n}"]), (P[f"m_w{n}"], P[f"L_w{n}"])):
            x = base_x + dist * sp.cos(phi[i])
            y = base_y + dist * sp.sin(phi[i])
            vx = sum(sp.diff(x, q) * dq for q, dq in zip(Q, DQ))
            vy = sum(sp.diff(y, q) * dq for q, dq in zip(Q, DQ))
            kinetic += mass * (vx**2 + vy**2) / 2
            potential += mass * P["g"] * y
        dphi = sum(DPSI[:i + 1])
        kinetic += P[f"J_l{n}"] * dphi**2 / 2 + P[f"J_w{n}"] * (dphi + DZETA[i])**2 / 2
    return kinetic, potential


@cache
def mechanics() -> tuple[sp.Matrix, list[sp.Expr], list[sp.Expr]]:
    """M(q), the Coriolis/centrifugal vector c(q, dq) and gravity G(q) over Q."""
    kinetic, potential = energies()
    # TR8 turns the products of sines and cosines of the absolute angles into cosines of the
    # relative ones (cos(psi_2), cos(psi_3), cos(psi_2 + psi_3)).
    mass = sp.hessian(kinetic, DQ).applyfunc(lambda e: sp.expand(TR8(sp.expand(e))))
    n = len(Q)
    coriolis = []
    for i in range(n):
        c = sp.Integer(0)
        for j in range(n):
            for k in range(n):
                gamma = (sp.diff(mass[i, j], Q[k]) + sp.diff(mass[i, k], Q[j])
                         - sp.diff(mass[j, k], Q[i])) / 2
                c += gamma * DQ[j] * DQ[k]
        coriolis.append(sp.expand(c))
    gravity = [sp.expand(sp.diff(potential, q)) for q in Q]
    # The energies do not depend on the wheel angles and the wheel rows of M are constant, so
    # the wheel rows carry neither Coriolis nor gravity terms.
    for i in range(3, 6):
        assert coriolis[i] == 0 and gravity[i] == 0
    assert all(not mass[i, j].has(*ZETA, PSI[0]) for i in range(n) for j in range(n))
    return mass, coriolis, gravity


# --- printing --------------------------------------------------------------------------------

def text(expr: sp.Expr) -> str:
    """sympy's canonical string of an expression; only names, numbers, + - * / ** and calls."""
    return str(sp.sstr(expr))


def collected(expr: sp.Expr) -> str:
    """``expr`` as a sum over its sine/cosine factors, each with a factored coefficient."""
    expr = sp.expand(expr)
    if expr == 0:
        return "0"
    trig = sorted(expr.atoms(sp.sin, sp.cos), key=sp.default_sort_key)
    parts = sp.collect(expr, trig, evaluate=False)
    assert set(parts) <= {sp.Integer(1), *trig}, parts
    terms = []
    for key in [sp.Integer(1), *trig]:
        if key not in parts:
            continue
        coefficient = sp.factor(parts[key])
        if key == 1:
            terms.append(text(coefficient))
        elif isinstance(coefficient, sp.Add):
            terms.append(f"({text(coefficient)})*{text(key)}")
        else:
            terms.append(f"{text(coefficient)}*{text(key)}")
    out = terms[0]
    for term in terms[1:]:
        out += f" - {term[1:]}" if term.startswith("-") else f" + {term}"
    # Check the string is the expression (read back with the parameters as symbols).
    scope = {str(s): s for s in expr.free_symbols} | {"sin": sp.sin, "cos": sp.cos}
    assert sp.expand(sp.sympify(out, locals=scope) - expr) == 0, out
    return out


# --- equilibrium -----------------------------------------------------------------------------

DIGITS = 50


def exact(value: float) -> sp.Rational:
    """The exact rational value of a double."""
    return sp.Rational(value)


def double(value: sp.Expr) -> float:
    """The double nearest an exact value (via its DIGITS-digit decimal, which Python parses
    correctly rounded)."""
    return float(str(sp.N(value, DIGITS)))


def equilibrium(psi: tuple[float, float, float]) -> tuple[list[float], list[float]]:
    """Static equilibrium at the link angles ``psi`` [rad] with th1_i = th2_i, in exact
    arithmetic evaluated to DIGITS digits and rounded once to binary64.

    At rest the spring torques carry gravity, rho (T1_i - T2_i) = G_i(psi). With th1 = th2 = th
    (and th1_0 = th2_0 = 0) the compressions are delta1 = delta0 - rho q_i + rho_p th and
    delta2 = delta0 + rho q_i - rho_p th = 2 delta0 - delta1 (q_1 = psi_1 + pi/2, q_i = psi_i
    for the distal joints), so delta1 solves a quadratic. The motors hold the tensions,
    K_m I1 = rho_p T1 and K_m I2 = -rho_p T2; the wheels are at rest with zero current.
    """
    _, _, gravity = mechanics()
    v = {name: exact(value) for name, value in VALUES.items()}
    at = {P[name]: value for name, value in v.items()} | {PSI[i]: exact(psi[i]) for i in range(3)}
    assert v["th1_0"] == 0 and v["th2_0"] == 0
    d = sp.Symbol("d")
    state: list[float] = []
    current: list[float] = []
    for i in range(3):
        torque = gravity[i].subs(at)
        t1 = v["alpha1"] * d**2 + v["beta1"] * d
        t2 = v["alpha2"] * (2 * v["delta0"] - d)**2 + v["beta2"] * (2 * v["delta0"] - d)
        roots = [r for r in sp.solve(sp.expand(v["rho"] * (t1 - t2)) - torque, d)
                 if 0 < sp.N(r, DIGITS) < 2 * v["delta0"]]
        assert len(roots) == 1, roots
        delta1 = roots[0]
        q = exact(psi[i]) + (sp.pi / 2 if i == 0 else 0)
        th = double((delta1 - v["delta0"] + v["rho"] * q) / v["rho_p"])
        # The currents balance the rounded motor angle exactly (then rounded themselves).
        d1 = v["delta0"] - v["rho"] * q + v["rho_p"] * exact(th)
        d2 = v["delta0"] + v["rho"] * q - v["rho_p"] * exact(th)
        tension1 = v["alpha1"] * d1**2 + v["beta1"] * d1
        tension2 = v["alpha2"] * d2**2 + v["beta2"] * d2
        state += [psi[i], 0.0, 0.0, th, th, 0.0, 0.0]
        current += [double(v["rho_p"] * tension1 / v["K_m"]),
                    double(-v["rho_p"] * tension2 / v["K_m"]), 0.0]
    return state, current


# --- reference -------------------------------------------------------------------------------

def smoothstep(tau: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 on [0, 1], clamped outside (as in make_references.py)."""
    s: np.ndarray = np.clip(tau, 0.0, 1.0)
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def start_radians() -> tuple[float, float, float]:
    return tuple(math.radians(a) for a in START)  # type: ignore[return-value]


def reference() -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """t and, per joint, the angle [rad] and its numerical derivative (np.gradient)."""
    t = np.arange(round(DURATION * RATE) + 1) / RATE
    angles, rates = [], []
    for i in range(3):
        value = np.full_like(t, start_radians()[i])
        previous = start_radians()[i]
        for t0, duration, target in MOVES:
            goal = math.radians(target[i])
            tau = (t - t0) / duration
            ramp = previous + (goal - previous) * smoothstep(tau)
            value = np.where(tau >= 1.0, goal, np.where(tau > 0.0, ramp, value))
            previous = goal
        angles.append(value)
        rates.append(np.gradient(value, t))
    return t, angles, rates


def write_reference(path: Path) -> None:
    t, angles, rates = reference()
    header = ["t"]
    columns = [t]
    for i in range(3):
        header += [f"psi_{i + 1}_ref", f"dpsi_{i + 1}_ref"]
        columns += [angles[i], rates[i]]
    lines = [",".join(header)]
    for row in zip(*columns):
        lines.append(",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


# --- model file ------------------------------------------------------------------------------

WIDTH = 96  # wrap long expressions and lists of the model file at this column


def wrapped(key: str, expr: str, indent: int = 2) -> list[str]:
    """``key: expr`` as YAML lines: a long expression is broken after a top-level ``+``/``-``
    (a plain scalar continued on more indented lines reads back joined by single spaces)."""
    pieces, depth, start = [], 0, 0
    for k, ch in enumerate(expr):
        depth += (ch == "(") - (ch == ")")
        if depth == 0 and expr.startswith((" + ", " - "), k):
            pieces.append(expr[start:k + 2])  # the operator stays at the end of the line
            start = k + 3
    pieces.append(expr[start:])
    lines = [" " * indent + f"{key}: {pieces[0]}"]
    for piece in pieces[1:]:
        if len(lines[-1]) + 1 + len(piece) <= WIDTH:
            lines[-1] += " " + piece
        else:
            lines.append(" " * (indent + 4) + piece)
    return lines


def flow(key: str, groups: list[list[str]], indent: int = 2) -> list[str]:
    """``key: [a, b, ...]`` with one group (one joint) per line."""
    head = " " * indent + f"{key}: ["
    body = [", ".join(group) for group in groups]
    lines = [head + body[0]]
    for part in body[1:]:
        lines[-1] += ","
        lines.append(" " * len(head) + part)
    lines[-1] += "]"
    return lines


def joints(items: list[str]) -> list[list[str]]:
    size = len(items) // 3
    return [items[k:k + size] for k in range(0, len(items), size)]


def floats(values: list[float]) -> list[str]:
    return [repr(float(v)) for v in values]


def model_text() -> str:
    mass, coriolis, gravity = mechanics()
    x0, u0 = equilibrium(start_radians())
    states = [s for i in JOINTS for s in (f"psi_{i}", f"dpsi_{i}", f"dzeta_{i}", f"th1_{i}",
                                          f"th2_{i}", f"dth1_{i}", f"dth2_{i}")]
    inputs = [s for i in JOINTS for s in (f"I1_{i}", f"I2_{i}", f"Iw_{i}")]
    out = [
        "# GENERATED by examples/make_vsa_chain3.py -- do not edit; change the script and rerun",
        "#   python examples/make_vsa_chain3.py",
        "#",
        "# A planar chain of three of the paper's variable-stiffness joints in a vertical plane",
        "# (Zhakatayev et al., SLMPC for VSA robots, Section III), every link carrying a reaction",
        "# wheel: the scaling benchmark (21 states, 9 inputs, 6x6 mass matrix). Each joint is",
        "# exactly the joint of vsa_reaction_wheel.yaml: two antagonistic motors pull through",
        "# nonlinear elastic elements T = alpha delta^2 + beta delta (the paper's parameters),",
        "# motor equations with the signs of errata 9. The motors of a joint are modelled as in",
        "# the paper (rotor dynamics decoupled from the link motion; their masses are part of",
        "# the link masses).",
        "#",
        "# psi_1 is link 1's angle from the horizontal (hanging: -pi/2), psi_2 and psi_3 are",
        "# relative joint angles (hanging straight: 0); zeta_i is wheel i's angle relative to",
        "# link i (not a state: nothing depends on it). The mechanics come from the kinetic",
        "# and potential energy of the links and wheels (sympy, see the script): M(q) is",
        "# the Hessian of the kinetic energy, C_i = sum_jk Gamma_ijk dq_j dq_k with the",
        "# Christoffel symbols of M, G_i = dV/dq_i. The wheel rows have no Coriolis or gravity",
        "# term, and each wheel inertia J_wi couples its own rate with the rates of the link",
        "# angles it rides on (link i's absolute angle is psi_1 + ... + psi_i).",
        f"name: {NAME}",
        "description: >-",
        "  Three-joint planar VSA chain with a reaction wheel on every link (21 states, 9 inputs):",
        "  per joint i the link angle psi_i [rad] and rate, the wheel rate dzeta_i, the motor",
        "  angles th1_i, th2_i and rates; inputs the motor currents I1_i, I2_i and the wheel",
        "  current Iw_i [A]. Outputs the link angles and rates.",
        "",
        "parameters:",
    ]
    width = max(len(f"{n}: {v!r}") for n, v, _ in PARAMETERS)
    for name, value, comment in PARAMETERS:
        entry = f"{name}: {value!r}"
        out.append(f"  {entry:<{width}}  # {comment}".rstrip(" #") if comment
                   else f"  {entry}")
    out += ["", *flow("states", joints(states), 0), *flow("inputs", joints(inputs), 0), "",
            "definitions:"]
    for i in JOINTS:
        q = "(psi_1 + pi/2)" if i == 1 else f"psi_{i}"
        out += [
            f"  # joint {i}: NEE compressions [m] (zero {'at hanging' if i == 1 else 'straight'})"
            " and tendon tensions [N]",
            f"  delta1_{i}: delta0 - rho*{q} + rho_p*(th1_{i} - th1_0)",
            f"  delta2_{i}: delta0 + rho*{q} - rho_p*(th2_{i} - th2_0)",
            f"  T1_{i}: alpha1*delta1_{i}**2 + beta1*delta1_{i}",
            f"  T2_{i}: alpha2*delta2_{i}**2 + beta2*delta2_{i}",
        ]
    n = len(DQ)
    names: dict[tuple[int, int], str] = {}
    out.append("  # arm block of the mass matrix [kg m^2] (wheel inertias included)")
    for i in range(n):
        for j in range(i, n):
            e = mass[i, j]
            assert sp.expand(e - mass[j, i]) == 0
            if not (e == 0 or e.is_Symbol):
                names[(i, j)] = f"M{i + 1}{j + 1}"
                out += wrapped(f"M{i + 1}{j + 1}", collected(e))
    out.append("  # Coriolis and centrifugal torques [N m]")
    for i in range(3):
        out += wrapped(f"C{i + 1}", collected(coriolis[i]))
    out.append("  # gravity torques dV/dpsi_i [N m]")
    for i in range(3):
        out += wrapped(f"G{i + 1}", collected(gravity[i]))

    out += ["", "dynamics:"]
    for i in JOINTS:
        out += [
            f"  psi_{i}: dpsi_{i}",
            f"  dpsi_{i}: rho*(T1_{i} - T2_{i}) - b_l{i}*dpsi_{i} - C{i} - G{i}",
            f"  dzeta_{i}: k_w*Iw_{i} - b_w*dzeta_{i}",
            f"  th1_{i}: dth1_{i}",
            f"  th2_{i}: dth2_{i}",
            f"  dth1_{i}: (K_m*I1_{i} - b_m*dth1_{i} - rho_p*T1_{i})/J_m",
            f"  dth2_{i}: (K_m*I2_{i} - b_m*dth2_{i} + rho_p*T2_{i})/J_m",
        ]
    out += ["", "mass_matrix:", f"  states: [{', '.join(str(s) for s in DQ)}]", "  matrix:"]
    for i in range(n):
        row = []
        for j in range(n):
            key = (min(i, j), max(i, j))
            row.append(names.get(key, text(mass[i, j])))
        out.append(f"    - [{', '.join(row)}]")

    out += ["", "outputs:            # per joint, as the paper's y = [psi, dpsi] (errata 1)"]
    for i in JOINTS:
        out += [f"  psi_{i}: psi_{i}", f"  dpsi_{i}: dpsi_{i}"]
    out += ["", "constraints:",
            "  # Per joint, the paper's. In the reference run motor 2 of joint 1 and motor 1 of",
            "  # joint 2 reach their speed limit in the quick first move (7e-4 rad/s over it on",
            "  # the plant); nothing else binds (compressions 0.0022 .. 0.0255 m, wheels below",
            "  # 45 rad/s)."]
    for i in JOINTS:
        out += [
            f"  dzeta_{i}: [-260, 260]       # wheel speed [rad/s]",
            f"  dth1_{i}: [-5, 5]            # actuator speeds [rad/s]",
            f"  dth2_{i}: [-5, 5]",
            f"  delta1_{i}: [0.001, 0.035]   # NEE compressions [m]",
            f"  delta2_{i}: [0.001, 0.035]",
        ]
    out += ["", "input_bounds:       # per joint, the paper's"]
    for i in JOINTS:
        out += [f"  I1_{i}: [-3.1, 3.1]", f"  I2_{i}: [-3.1, 3.1]", f"  Iw_{i}: [-1.2, 1.2]"]
    out += [
        "",
        "mpc:",
        "  sample_time: 0.01",
        "  horizon: 20",
        "  output_weights: [" + ", ".join(["100", "0.1"] * 3) + "]",
        "  input_rate_weights: [" + ", ".join(["1.0e-3", "1.0e-3", "0.1"] * 3) + "]",
        "",
        "solver:",
        "  # The one-joint file's settings; the reference run needs at most 400 OSQP iterations",
        "  # (median 25).",
        "  max_iter: 4000",
        "  eps_abs: 1.0e-5",
        "  eps_rel: 1.0e-5",
        "",
        "simulation:",
        "  # Static equilibrium at the first reference sample, psi = "
        f"({', '.join(f'{a:g}' for a in START)}) deg,",
        "  # at rest with th1_i = th2_i (delta1_i + delta2_i = 2 delta0); computed exactly by the",
        "  # script and rounded once, tests check |F(x0, u0)| < 1e-9.",
        *flow("initial_state", joints(floats(x0))),
        *flow("initial_input", joints(floats(u0))),
    ]
    return "\n".join(out) + "\n"


def main() -> None:
    (HERE / f"{NAME}.yaml").write_text(model_text(), encoding="utf-8")
    write_reference(HERE / f"{NAME}_reference.csv")


if __name__ == "__main__":
    main()
