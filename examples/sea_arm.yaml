# Two-link planar arm in a vertical plane with series-elastic joints (the flexible-joint model of
# Spong, 1987): each link is driven by a geared motor through a torsional spring. Link angles q1
# (link 1 from the horizontal, up positive) and q2 (link 2 relative to link 1), motor angles th1,
# th2 (reflected through the gearboxes, so th_i = q_i when spring i is relaxed):
#
#   M(q) ddq + c(q, dq) + G(q) + d_l dq = K (th - q)     (links)
#   B ddth + d_m dth + K (th - q) = tau_m                (motors)
#
# with the configuration-dependent 2x2 link inertia M(q) (cos q2 coupling), the Coriolis and
# centrifugal terms c = [-h (2 dq1 dq2 + dq2^2), h dq1^2], h = m2 l1 lc2 sin q2, gravity G(q), and
# the diagonal motor inertias B. Both equations share one block-diagonal 4x4 mass matrix over the
# four velocity states. M(q) is an inertia matrix, positive definite for every q.
name: sea_arm
description: >-
  Two-link arm with series-elastic joints in a vertical plane (8 states, 2 inputs): link angles
  q1, q2 [rad], motor angles th1, th2 [rad] and their rates; inputs are the motor torques tau_m1,
  tau_m2 [N m] after the gearboxes. Outputs q1, q2.

parameters:
  m1: 1.2           # link 1 mass [kg]
  l1: 0.4           # link 1 length [m]
  lc1: 0.2          # joint 1 to link 1 centre of mass [m]
  I1: 0.016         # link 1 inertia about its centre of mass, m1 l1^2 / 12 [kg m^2]
  m2: 0.8           # link 2 mass (with the payload) [kg]
  lc2: 0.15         # joint 2 to link 2 centre of mass (link length 0.3 m) [m]
  I2: 0.006         # link 2 inertia about its centre of mass, m2 (0.3)^2 / 12 [kg m^2]
  B1: 0.08          # motor 1 rotor inertia reflected through the gearbox [kg m^2]
  B2: 0.05          # motor 2 [kg m^2]
  k1: 120.0         # joint 1 spring stiffness [N m/rad]
  k2: 60.0          # joint 2 spring stiffness [N m/rad]
  d1: 0.05          # link-side viscous friction [N m s/rad]
  d2: 0.05
  dm1: 0.2          # motor-side viscous friction (reflected) [N m s/rad]
  dm2: 0.2
  g: 9.81           # gravity [m/s^2]

states: [q1, q2, th1, th2, dq1, dq2, dth1, dth2]
inputs: [tau_m1, tau_m2]

definitions:
  phi1: th1 - q1                 # spring deflections [rad]
  phi2: th2 - q2
  h: m2*l1*lc2*sin(q2)           # Coriolis/centrifugal coefficient [kg m^2]
  M11: I1 + I2 + m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2))
  M12: I2 + m2*(lc2**2 + l1*lc2*cos(q2))
  M22: I2 + m2*lc2**2
  G1: (m1*lc1 + m2*l1)*g*cos(q1) + m2*lc2*g*cos(q1 + q2)   # gravity torques [N m]
  G2: m2*lc2*g*cos(q1 + q2)

dynamics:
  q1: dq1
  q2: dq2
  th1: dth1
  th2: dth2
  dq1: k1*phi1 - d1*dq1 + h*(2*dq1*dq2 + dq2**2) - G1
  dq2: k2*phi2 - d2*dq2 - h*dq1**2 - G2
  dth1: tau_m1 - dm1*dth1 - k1*phi1
  dth2: tau_m2 - dm2*dth2 - k2*phi2

mass_matrix:
  states: [dq1, dq2, dth1, dth2]
  matrix:
    - [M11, M12, 0, 0]
    - [M12, M22, 0, 0]
    - [0, 0, B1, 0]
    - [0, 0, 0, B2]

outputs:
  q1: q1
  q2: q2

constraints:
  # Deflection ranges of the springs [rad]: 0.06 rad is 7.2 N m on joint 1, just above the largest
  # static gravity torque (6.67 N m, arm stretched out horizontally), so the limit binds when
  # the arm brakes its downward last move near the horizontal; joint 2 keeps a wide margin.
  phi1: [-0.06, 0.06]
  phi2: [-0.03, 0.03]
  # Motor speeds after the gearbox [rad/s]: motor 2 saturates in the last move, where the
  # reference asks 1.63 rad/s of joint 2, so q2 lags the reference there by design (most of
  # its RMSE); motor 1 peaks at 1.44.
  dth1: [-1.5, 1.5]
  dth2: [-1.5, 1.5]

input_bounds:
  tau_m1: [-10.0, 10.0]
  tau_m2: [-5.0, 5.0]

mpc:
  # 10 ms resolves the spring modes (about 7 and 11 Hz at the first set point); 0.3 s of preview
  # spans two periods of the slower one.
  sample_time: 0.01
  horizon: 30
  output_weights: [100.0, 100.0]         # per rad^2 of link-angle error
  input_rate_weights: [1.0e-3, 1.0e-3]   # per (N m)^2 of torque increment

# No solver section: OSQP's defaults (max_iter 4000, eps 1e-5) suffice, this run needs at most
# ~1300 iterations on the steps where the speed and deflection limits switch (median 25).

simulation:
  # Static equilibrium at the first reference sample q = (-0.6, 1.2) rad, at rest: the springs
  # carry gravity, k_i (th_i - q_i) = G_i(q), so th_i = q_i + G_i(q) / k_i, and the motors hold the
  # spring torques, tau_m_i = k_i (th_i - q_i) = G_i(q). In binary64:
  #   G1 = (m1 lc1 + m2 l1) g cos(q1) + m2 lc2 g cos(q1 + q2) = 5.505648819939483 N m
  #   G2 = m2 lc2 g cos(q1 + q2)                             = 0.9715850858716734 N m
  #   th1 = -0.6 + G1 / k1 = -0.554119593167171,  th2 = 1.2 + G2 / k2 = 1.216193084764528
  # Rounding th_i to a double leaves |F(x0, u0)| ~ 1e-12 (k_i ulp(th_i) through M^-1); the tests
  # require 1e-9. The reference starts here (make_references.py, SEA_ARM_START).
  initial_state: [-0.6, 1.2, -0.554119593167171, 1.216193084764528, 0, 0, 0, 0]
  initial_input: [5.505648819939483, 0.9715850858716734]

# Labels for the header comments, tables and figures (they change no number the C computes);
# the tables and figures show the link angles in degrees.
units:
  q1: rad
  q2: rad
  th1: rad
  th2: rad
  dq1: rad/s
  dq2: rad/s
  dth1: rad/s
  dth2: rad/s
  tau_m1: N*m
  tau_m2: N*m
  phi1: rad
  phi2: rad
display:
  q1: deg
  q2: deg
