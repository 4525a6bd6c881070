# PDP's two-link arm (g = 0, uniform rods, explicit Euler dt = 0.1, T = 35): the cost
# weights AND the arm's lengths and masses are learned from the 4 demos. The state of the
# trajectory is z_t = (q1, q2, dq1, dq2, u1, u2): the joint state and the torque that led to
# it. The demos in data/pdp_arm/ were planned by torchikkt.plan with the benchmark's true
# weights (the `truth` below) and parameters l1 = m1 = l2 = m2 = 1
# (torchikkt.reproduce.pdp_arm.plan_demos()); `params` is the start of the fit, 35-40 % off.
# With g = 0 only m1 l1², m2 l1², m2 l2² are determined: the fit reports that (report.json,
# constraint_parameters.identifiability) and warns; `torchikkt reproduce pdp-arm` scores it.
name: pdp_arm
demos: data/pdp_arm/demos.npz
output: runs/pdp_arm
horizon: 35
state_dim: 6
problem:
  features:
    - {type: state_target, name: q1, indices: [0], target: [1.5707963267948966], times: all}
    - {type: state_target, name: q2, indices: [1], target: [0.0], times: all}
    - {type: state_target, name: dq1, indices: [2], target: [0.0], times: all}
    - {type: state_target, name: dq2, indices: [3], target: [0.0], times: all}
    - {type: state_target, name: u, indices: [4, 5], target: [0.0, 0.0], times: all}
  equalities:
    - type: discrete_dynamics
      f: torchikkt.reproduce.pdp_arm:arm_dynamics
      state_dim: 4
      control_dim: 2
      dt: 0.1
      params: [1.35, 0.65, 1.4, 0.6]
      param_names: [l1, m1, l2, m2]
      learn: true
weights:
  default: shared
truth:
  q1: 1.0
  q2: 1.0
  dq1: 0.5
  dq2: 0.5
  u: 0.01
fit: {}
scenes:
  x0:
    - [-1.5707963267948966, 0.0, 0.0, 0.0, 0.0, 0.0]
    - [-2.356194490192345, -1.5707963267948966, 0.0, 0.0, 0.0, 0.0]
    - [-0.7853981633974483, 1.5707963267948966, 0.0, 0.0, 0.0, 0.0]
    - [-1.5707963267948966, 3.141592653589793, 0.0, 0.0, 0.0, 0.0]
  y: [[], [], [], []]
plan: {tol_stationarity: 1.0e-12}
