# Cart-pole on a finite track: a cart pushed by a horizontal force carries a pole on a passive
# pivot. The pole is kept upright (unstable equilibrium) while the cart tracks position set points
# (non-minimum phase: to move right the cart first steps left to tip the pole over). The cart
# position is a free integrator (nothing depends on p), so A_c is singular at every operating
# point: the exact augmented-exponential discretization must handle it (errata 3).
#
# Lagrange equations with q = [p, theta], theta from upright, positive when the pole tips to +p:
#   [m_c + m_p,            m_p l cos(theta)] [dd p    ]   [F - b_c dp + m_p l sin(theta) dtheta^2]
#   [m_p l cos(theta),     J_p + m_p l^2   ] [dd theta] = [m_p g l sin(theta) - b_p dtheta       ]
# The mass matrix has determinant (m_c + m_p)(J_p + m_p l^2) - (m_p l cos theta)^2 > 0 for every
# theta, so it is never singular.
name: cartpole
description: >-
  Cart-pole (4 states, 1 input): cart position p [m], pole angle theta from upright [rad] and
  their rates; the input is the horizontal force F [N] on the cart. Outputs p and theta.

parameters:
  m_c: 1.0          # cart mass [kg]
  m_p: 0.2          # pole mass [kg]
  l: 0.25           # pivot to pole centre of mass (uniform pole of length 0.5 m) [m]
  J_p: 0.004166666666666667     # pole inertia about its centre of mass, m_p (2 l)^2 / 12 [kg m^2]
  b_c: 0.3          # cart viscous friction [N s/m]
  b_p: 2.0e-3       # pivot viscous friction [N m s]
  g: 9.81           # gravity [m/s^2]

states: [p, theta, dp, dtheta]
inputs: [F]

dynamics:
  p: dp
  theta: dtheta
  dp: F - b_c*dp + m_p*l*sin(theta)*dtheta**2
  dtheta: m_p*g*l*sin(theta) - b_p*dtheta

mass_matrix:
  states: [dp, dtheta]
  matrix: [[m_c + m_p, m_p*l*cos(theta)], [m_p*l*cos(theta), J_p + m_p*l**2]]

outputs:
  p: p
  theta: theta

constraints:
  p: [-1.0, 1.0]        # track limits [m]
  dp: [-1.0, 1.0]       # cart speed [m/s]: active during the 0.8 m move (reference peak 1 m/s)

input_bounds:
  F: [-10.0, 10.0]      # motor force [N]

mpc:
  sample_time: 0.02
  # 0.8 s of preview: the upright pole has an unstable pole at 5.7 rad/s and the cart must first
  # move the wrong way, so a short horizon loses the pole (0.4 s does: a few QPs turn primal
  # infeasible at the speed bound and the pole falls); 0.6 s tracks p about 4x worse.
  horizon: 40
  output_weights: [100.0, 1.0]
  input_rate_weights: [1.0e-3]

# No solver section: OSQP's defaults (max_iter 4000, eps 1e-5) suffice, this run needs at most
# ~100 iterations per QP (median 25).

simulation:
  # At rest upright at the track centre: an equilibrium with F = 0 (tests check F(x0, u0) = 0).
  initial_state: [0, 0, 0, 0]
  initial_input: [0]

# Labels for the header comments, tables and figures (they change no number the C computes);
# the tables and figures show the pole angle in degrees.
units:
  p: m
  theta: rad
  dp: m/s
  dtheta: rad/s
  F: N
display:
  theta: deg
  dtheta: deg/s
