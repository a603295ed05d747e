# Double inverted pendulum on a cart (issue 13): a cart pushed by a horizontal force F carries
# two uniform links in series on passive pivots, both kept upright (an unstable equilibrium)
# while the cart tracks position set points. The model, the masses, lengths, force bound
# (+-4 N), sample time (0.04 s) and horizon (100 steps, 4 s) are those of do-mpc's example
# examples/DIP (template_model.py, template_mpc.py); like it, there is no friction. The
# upright equilibrium has the unstable poles +10.63 and +4.47 rad/s (and their mirrors
# -10.63, -4.47, and a double pole at 0: the free cart), so over 100 steps the condensed QP in
# input increments is hopelessly ill-conditioned (its Hessian grows like e^(2 * 10.6 * 4 s):
# slmpcgen check prints cond(P) 2.3e+35 and warns). docs/examples/double_pendulum.md has what
# the condensed controllers then do (they fail) and what the NMPC baseline does (it balances).
#
# Coordinates: the cart position x, the link angles theta1, theta2 from upright, positive when a
# link tips towards +x. Link i has mass m_i, length L_i, its centre of mass at l_i = L_i/2 from
# its lower pivot and the inertia J_i = m_i l_i^2 / 3 about its centre of mass (do-mpc's; for a
# uniform rod it is m_i L_i^2 / 12, the standard value). Centres of mass:
#   c1 = (x + l1 sin theta1, l1 cos theta1)
#   c2 = (x + L1 sin theta1 + l2 sin theta2, L1 cos theta1 + l2 cos theta2)
# Kinetic energy T = 1/2 m0 dx^2 + 1/2 m1 |dc1|^2 + 1/2 J1 dtheta1^2 + 1/2 m2 |dc2|^2
# + 1/2 J2 dtheta2^2, potential V = g (m1 l1 cos theta1 + m2 (L1 cos theta1 + l2 cos theta2)).
# With the constants (do-mpc's names)
#   h1 = m0 + m1 + m2          h2 = m1 l1 + m2 L1        h3 = m2 l2
#   h4 = m1 l1^2 + m2 L1^2 + J1                          h5 = m2 l2 L1
#   h6 = m2 l2^2 + J2          h7 = (m1 l1 + m2 L1) g    h8 = m2 l2 g
# the Lagrange equations of q = [x, theta1, theta2], c12 = cos(theta1 - theta2),
# s12 = sin(theta1 - theta2), are
#   [h1           h2 cos th1   h3 cos th2] [dd x     ]   [F + h2 sin th1 dth1^2 + h3 sin th2 dth2^2]
#   [h2 cos th1   h4           h5 c12    ] [dd theta1] = [h7 sin th1 - h5 s12 dth2^2               ]
#   [h3 cos th2   h5 c12       h6        ] [dd theta2]   [h8 sin th2 + h5 s12 dth1^2               ]
# The mass matrix is the kinetic energy's Hessian in dq, positive definite at every state (the
# links have inertia), so it is never singular.
name: double_pendulum
description: >-
  Double inverted pendulum on a cart (6 states, 1 input): cart position x [m], link angles
  theta1, theta2 from upright [rad] and their rates; the input is the horizontal force F [N] on
  the cart. Outputs x (tracked), theta1 and theta2 (tracked to 0). do-mpc's DIP example.

parameters:
  m0: 0.6           # cart mass [kg]
  m1: 0.2           # first (lower) link mass [kg]
  m2: 0.2           # second (upper) link mass [kg]
  L1: 0.5           # first link length, pivot to pivot [m]
  L2: 0.5           # second link length [m]
  l1: 0.25          # pivot to the first link's centre of mass, L1/2 [m]
  l2: 0.25          # pivot to the second link's centre of mass, L2/2 [m]
  J1: 0.004166666666666667      # first link's inertia about its centre of mass, m1 l1^2 / 3 [kg m^2]
  J2: 0.004166666666666667      # second link's, m2 l2^2 / 3 [kg m^2]
  g: 9.80665        # gravity [m/s^2]

states: [x, theta1, theta2, dx, dtheta1, dtheta2]
inputs: [F]

definitions:
  h1: m0 + m1 + m2
  h2: m1*l1 + m2*L1
  h3: m2*l2
  h4: m1*l1**2 + m2*L1**2 + J1
  h5: m2*l2*L1
  h6: m2*l2**2 + J2
  h7: (m1*l1 + m2*L1)*g
  h8: m2*l2*g

dynamics:
  x: dx
  theta1: dtheta1
  theta2: dtheta2
  dx: F + h2*sin(theta1)*dtheta1**2 + h3*sin(theta2)*dtheta2**2
  dtheta1: h7*sin(theta1) - h5*sin(theta1 - theta2)*dtheta2**2
  dtheta2: h8*sin(theta2) + h5*sin(theta1 - theta2)*dtheta1**2

mass_matrix:
  states: [dx, dtheta1, dtheta2]
  matrix:
    - [h1, h2*cos(theta1), h3*cos(theta2)]
    - [h2*cos(theta1), h4, h5*cos(theta1 - theta2)]
    - [h3*cos(theta2), h5*cos(theta1 - theta2), h6]

outputs:
  x: x
  theta1: theta1
  theta2: theta2

constraints:
  x: [-1.0, 1.0]        # track limits [m]

input_bounds:
  F: [-4.0, 4.0]        # motor force [N], do-mpc's bound

mpc:
  sample_time: 0.04     # [s], do-mpc's t_step
  horizon: 100          # 4 s of preview, do-mpc's n_horizon
  # x 10 per m^2, each angle 1 per rad^2 (the links must tilt to move the cart), force rate 0.1
  # per N^2 (do-mpc's rterm). With these the NMPC baseline on the reference balances through
  # both moves: x RMSE 4.3 mm, every step solved, links within 5.4 deg, |F| <= 1.2 N.
  output_weights: [10.0, 1.0, 1.0]
  input_rate_weights: [0.1]

simulation:
  # At rest upright at the track centre: an equilibrium with F = 0 (tests check F(x0, u0) = 0).
  initial_state: [0, 0, 0, 0, 0, 0]
  initial_input: [0]

# Labels for the header comments, tables and figures (they change no number the C computes);
# the tables and figures show the link angles in degrees.
units:
  x: m
  theta1: rad
  theta2: rad
  dx: m/s
  dtheta1: rad/s
  dtheta2: rad/s
  F: N
display:
  theta1: deg
  theta2: deg
  dtheta1: deg/s
  dtheta2: deg/s
