# A 7-DoF arm (the shipped iiwa7) reaches down and touches a table at a point given by
# the scene (y = the touch point), passing a hover point 8 cm above it, the tool pointing
# down. The touch is an equality at T, the joint limits are inequalities. The demos in
# data/reach_touch/ were planned with the hidden `truth` weights
# (`torchikkt make-demos --config recipes/reach_touch.yaml`); `fit` recovers them and
# `plan` plans new touch points, drawing end-effector paths and joint trajectories.
name: reach_touch
demos: data/reach_touch/demos.npz
output: runs/reach_touch
horizon: 16
robot:
  model: iiwa7
  tip: ee
  ee: {link: ee, point: [0, 0, 0.1]}                # the tool tip, 10 cm beyond the flange
  frames:
    touch: {scene: translation, y_slice: [0, 3]}    # the touch point, read from y
problem:
  features:
    - {type: acceleration, from_rest: false}
    - {type: velocity}
    - {type: position, name: hover, body: ee, point: [0, 0, 0.1], relative_to: touch,
       target: [0, 0, 0.08], times: [12], scale: 100}
    - {type: axis_alignment, name: down, body: ee, direction: [0, 0, -1], scale: 10}
    - {type: state_target, name: posture, indices: robot, target: [0, 0.5, 0, -1.5, 0, 1.1, 0], times: all}
  equalities:
    - {type: position, name: touch, body: ee, point: [0, 0, 0.1], y_slice: [0, 3], times: final}
  inequalities:
    - {type: joint_limits, margin: 0.05}
weights: {default: shared, hover: direct}
truth: {acceleration: 1.0, velocity: 0.1, hover: 30.0, down: 0.2, posture: 0.01}
fit: {tol: 1.0e-9, nonneg: true, identifiability: true}
demo_scenes:
  names: [left, center, right, far]
  y_fields: {touch: 3}
  x0:
    - [0.3, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0]
    - [0.0, 0.4, 0.0, -1.6, 0.0, 1.0, 0.0]
    - [-0.3, 0.5, 0.1, -1.5, 0.0, 1.1, 0.0]
    - [0.0, 0.6, -0.1, -1.3, 0.0, 1.2, 0.0]
  y:
    - [0.50, 0.20, 0.15]
    - [0.60, 0.00, 0.10]
    - [0.55, -0.25, 0.15]
    - [0.70, 0.05, 0.20]
scenes:
  x0:
    - [0.2, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0]
    - [-0.1, 0.45, 0.0, -1.55, 0.0, 1.05, 0.0]
    - [0.0, 0.55, 0.0, -1.4, 0.0, 1.15, 0.0]
  y:
    - [0.55, 0.15, 0.12]
    - [0.62, -0.15, 0.18]
    - [0.48, 0.02, 0.14]
plan: {}
