# A 2-D point reaches a goal through a via-point window, slides along a line
# (contact equality at steps 12-14) and stays above the line otherwise
# (inequality). The demos in data/point2d/ were planned with the `truth` weights
# (`torchikkt make-demos --config recipes/point2d.yaml` remakes them); the fit
# recovers those weights and reports its relative error.
name: point2d
demos: data/point2d/demos.npz
output: runs/point2d
horizon: 20
state_dim: 2
problem:
  features:
    - {type: acceleration, from_rest: true}
    - {type: velocity}
    - {type: final_state, name: goal, y_slice: [0, 2]}
    - {type: state_target, name: via, y_slice: [2, 4], times: [6, 7, 8]}
  equalities:
    - {type: state_target, name: contact, indices: [1], y_slice: [4, 5], times: [12, 13, 14]}
  inequalities:
    - type: state_target
      name: above_line
      indices: [1]
      y_slice: [4, 5]
      scale: -1.0
      times: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 15, 16, 17, 18, 19, 20]
weights:
  default: direct
  acceleration: shared
  velocity: shared
  goal: shared
truth:
  acceleration: 1.0
  velocity: 0.0
  goal: 30.0
  via: [5.0, 10.0, 5.0]
fit:
  tol: 1.0e-7
  nonneg: true
  identifiability: true       # report the weight directions the demos leave free
# y = [goal x, goal y, via x, via y, line height]
demo_scenes:
  names: [low, mid, high]
  dt: 0.1
  y_fields: {goal: 2, via: 2, line: 1}
  x0: [[0.0, 1.0], [0.0, 1.5], [0.2, 2.0]]
  y:
    - [3.0, 1.0, 0.8, 1.6, 0.0]
    - [3.5, 1.2, 1.0, 2.0, 0.3]
    - [2.8, 0.2, 0.7, 2.4, 0.5]
scenes:
  x0: [[0.0, 1.2], [0.1, 0.8], [-0.2, 1.6], [0.0, 2.2]]
  y:
    - [3.2, 1.1, 0.9, 1.8, 0.2]
    - [2.6, 0.9, 0.6, 1.4, -0.1]
    - [3.8, 1.5, 1.1, 2.2, 0.4]
    - [3.0, 2.0, 0.8, 2.6, 0.6]
plan: {}
