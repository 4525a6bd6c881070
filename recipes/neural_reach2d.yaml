# Neural cost on the reach2d demos (python -m torchikkt.train.datasets reach2d makes them):
# a 2-D point reaches a goal given by the scene y (equality at T) above a floor
# (inequality), under a hidden cost of unit acceleration plus a pull to a fixed via point
# during steps 8-12. The learned cost is a unit acceleration term (fixed, known: it sets the
# scale and rules out the zero cost) plus the squares of an MLP's features of (x_t, t),
# trained with Adam on the KKT loss. Two demos are held out; at the end the held-out scenes
# are planned with the learned cost and compared with their demos.
#   torchikkt fit --config recipes/neural_reach2d.yaml
seed_everything: 0
model:
  class_path: torchikkt.train.NeuralCostModule
  init_args:
    problem:
      features: [{type: acceleration, from_rest: true}]  # fixed known terms (weights: fixed_weights)
      equalities: [{type: final_state, name: goal, y_slice: [0, 2]}]
      inequalities:
        - {type: state_target, name: floor, indices: [1], target: [-0.3], scale: -1.0, times: all}
    fixed_weights: 1.0
    hidden: [32, 32]
    features: 2
    order: 0
    structure: mlp
    scene_inputs: false
    init_scale: 0.1
    seed: 0
    lr: 0.003
    weight_decay: 0.1
data:
  demos: data/reach2d/demos.npz
  val_demos: 2
trainer:
  max_epochs: 300
  check_val_every_n_epoch: 50
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args: {save_dir: runs, name: neural_reach2d}
