# The paper's robot: a single link driven antagonistically by two motors through nonlinear
# elastic elements (NEEs), augmented with a reaction wheel (Zhakatayev et al., SLMPC for VSA
# robots, Section III). Parameters from Section III-A; delta0 and the motor offsets are not given
# by the paper and follow the errata note (delta0 = 0.015 m, theta_i^0 = 0).
name: vsa_reaction_wheel
description: >-
  Reaction-wheel augmented VSA link (7 states, 3 inputs): link angle psi [rad] and rate, wheel
  rate dzeta, motor angles th1, th2 and rates; inputs are the motor currents I1, I2 and the wheel
  current Iw [A].

parameters:
  m_l: 0.559        # link mass [kg]
  m_w: 0.277        # wheel mass [kg]
  J_l: 9.64e-3      # link inertia about its centre of mass [kg m^2]
  J_w: 0.35e-3      # wheel inertia [kg m^2]
  L_l: 0.166        # pivot to link centre of mass [m]
  L_w: 0.100        # pivot to wheel centre [m]
  b_l: 6.2e-3       # link viscous friction [N m s]
  b_w: 1.5e-4       # wheel viscous friction [N m s]
  rho: 0.013        # joint pulley radius [m]
  rho_p: 0.022      # actuator pulley radius [m]
  alpha1: 12400     # NEE 1: T1 = alpha1 delta1^2 + beta1 delta1 [N/m^2]
  beta1: 1360       # [N/m]
  alpha2: 13600     # NEE 2 [N/m^2]
  beta2: 1350       # [N/m]
  k_w: 0.131        # wheel motor torque constant [N m/A]
  J_m: 1.39e-3      # actuator rotor inertia (through the gearbox) [kg m^2]
  b_m: 0.02         # actuator damping [N m s]
  K_m: 0.972        # actuator torque constant [N m/A]
  g: 9.81           # gravity [m/s^2]
  delta0: 0.015     # initial NEE compression [m] (errata 8)
  th1_0: 0.0        # actuator offsets [rad] (errata 8)
  th2_0: 0.0

states: [psi, dpsi, dzeta, th1, th2, dth1, dth2]
inputs: [I1, I2, Iw]

definitions:
  delta1: delta0 - rho*(psi + pi/2) + rho_p*(th1 - th1_0)   # NEE compressions [m]
  delta2: delta0 + rho*(psi + pi/2) - rho_p*(th2 - th2_0)
  T1: alpha1*delta1**2 + beta1*delta1                       # tendon tensions [N]
  T2: alpha2*delta2**2 + beta2*delta2
  M11: m_l*L_l**2 + m_w*L_w**2 + J_l + J_w

dynamics:
  psi: dpsi
  # link and wheel: M [dd psi, dd zeta] = [rho (T1 - T2), k_w Iw] - diag(b_l, b_w) [d psi, d zeta] - N
  dpsi: rho*(T1 - T2) - b_l*dpsi - g*(m_l*L_l + m_w*L_w)*cos(psi)
  dzeta: k_w*Iw - b_w*dzeta
  th1: dth1
  th2: dth2
  # actuators (errata 9 for the signs)
  dth1: (K_m*I1 - b_m*dth1 - rho_p*T1)/J_m
  dth2: (K_m*I2 - b_m*dth2 + rho_p*T2)/J_m

mass_matrix:
  states: [dpsi, dzeta]
  matrix: [[M11, J_w], [J_w, J_w]]

outputs:            # errata 1: y = [psi, dpsi]
  psi: psi
  dpsi: dpsi

constraints:
  dzeta: [-260, 260]     # wheel speed [rad/s]
  dth1: [-5, 5]          # actuator speeds [rad/s]
  dth2: [-5, 5]
  delta1: [0.001, 0.035] # NEE compressions [m]
  delta2: [0.001, 0.035]

input_bounds:
  I1: [-3.1, 3.1]
  I2: [-3.1, 3.1]
  Iw: [-1.2, 1.2]

mpc:
  sample_time: 0.01
  horizon: 20
  output_weights: [100, 0.1]
  input_rate_weights: [1.0e-3, 1.0e-3, 0.1]

solver:
  # OSQP needs up to ~3500 iterations on a few steps of this run at eps 1e-5 (median 25).
  max_iter: 4000
  eps_abs: 1.0e-5
  eps_rel: 1.0e-5

simulation:
  # Static equilibrium at the first reference sample (psi = -105 deg) with th1 = th2 (the
  # co-contraction that keeps delta1 + delta2 = 2 delta0); tests check F(x0, u0) = 0.
  initial_state: [-1.8325957145940459, 0, 0, -0.45894268956799794, -0.45894268956799794, 0, 0]
  initial_input: [0.275060067247136, -0.8077122650060985, 0]

# Labels for the header comments, tables and figures; they change no number the C computes.
units:
  time: s
  psi: rad
  dpsi: rad/s
  dzeta: rad/s
  th1: rad
  th2: rad
  dth1: rad/s
  dth2: rad/s
  I1: A
  I2: A
  Iw: A
  delta1: m
  delta2: m
  T1: N
  T2: N

# Tables and figures show the link in degrees (the paper's and the README's unit); the C, the
# trajectory CSV and the reference CSV stay in the model's units (rad).
display:
  psi: deg
  dpsi: deg/s
