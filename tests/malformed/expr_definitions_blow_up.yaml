# expect: definitions.d12 | more than 20000 terms once the definitions it uses are substituted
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
  d0: x + v
  d1: d0*cos(d0) + 1
  d2: d1*cos(d1) + 1
  d3: d2*cos(d2) + 1
  d4: d3*cos(d3) + 1
  d5: d4*cos(d4) + 1
  d6: d5*cos(d5) + 1
  d7: d6*cos(d6) + 1
  d8: d7*cos(d7) + 1
  d9: d8*cos(d8) + 1
  d10: d9*cos(d9) + 1
  d11: d10*cos(d10) + 1
  d12: d11*cos(d11) + 1
  d13: d12*cos(d12) + 1
  d14: d13*cos(d13) + 1
  d15: d14*cos(d14) + 1
  d16: d15*cos(d15) + 1
  d17: d16*cos(d16) + 1
  d18: d17*cos(d17) + 1
  d19: d18*cos(d18) + 1
  d20: d19*cos(d19) + 1
  d21: d20*cos(d20) + 1
  d22: d21*cos(d21) + 1
  d23: d22*cos(d22) + 1
  d24: d23*cos(d23) + 1
  d25: d24*cos(d24) + 1
  d26: d25*cos(d25) + 1
  d27: d26*cos(d26) + 1
  d28: d27*cos(d27) + 1
  d29: d28*cos(d28) + 1
  d30: d29*cos(d29) + 1
dynamics:
  x: v
  v: f - c*v + d30
mass_matrix:
  states: [v]
  matrix: [[m]]
outputs:
  x: x
constraints:
  v: [-1, 1]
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
