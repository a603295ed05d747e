# expect: constraints.v.soft | linear and quadratic are both 0
name: dint
description: Double integrator with viscous friction (position x, velocity v, force f).
parameters:
  m: 2.0
  c: 0.1
  x0: 0.5
states: [x, v]
inputs: [f]
definitions:
  e: x - 1
dynamics:
  x: v
  v: f - c*v
mass_matrix:
  states: [v]
  matrix: [[m]]
outputs:
  x: x
constraints:
  v: {bounds: [-1, 1], soft: {linear: 0, quadratic: 0}}
input_bounds:
  f: [-2, 2]
mpc:
  sample_time: 0.1
  horizon: 10
  output_weights: [1.0]
  input_rate_weights: [0.01]
solver:
  max_iter: 100
simulation:
  initial_state: [x0, 0]
  initial_input: [0]
