# The parametric inverse KKT fit of the reach2d demos through Lightning: squared features
# (acceleration, velocity, a via-point target) with weight maps, solved exactly by PIQP in
# on_fit_start (solve_exact: true); the training step only logs the KKT loss. Reports the
# error to the hidden weights and plans the two held-out scenes.
#   torchikkt fit --config recipes/linear_lightning_reach2d.yaml
seed_everything: 0
model:
  class_path: torchikkt.train.LinearCostModule
  init_args:
    problem:
      features:
        - {type: acceleration, from_rest: true}
        - {type: velocity}
        - {type: state_target, name: via, target: [1.5, 1.0], times: [8, 9, 10, 11, 12]}
      equalities: [{type: final_state, name: goal, y_slice: [0, 2]}]
      inequalities:
        - {type: state_target, name: floor, indices: [1], target: [-0.3], scale: -1.0, times: all}
    weights: {default: direct, acceleration: shared, velocity: shared}
    solve_exact: true
    nonneg: true
    truth: {acceleration: 1.0, velocity: 0.0, via: [1.0, 3.0, 5.0, 3.0, 1.0]}
data:
  demos: data/reach2d/demos.npz
  val_demos: 2
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args: {save_dir: runs, name: linear_lightning_reach2d}
