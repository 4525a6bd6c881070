# Nonparametric inverse KKT (paper Sec. 4) on the reach2d demos: an RBF kernel on the
# window (x_{t-1}, x_t) centered on the 10 training demos, alpha by the exact
# equality-constrained QP (closed form), the width chosen by leave-one-demo-out
# cross-validation on the trajectory error of the held-out demo's plan. The goal and the
# floor are constraints; the cost carries the rest. Two demos are held out and planned.
#   torchikkt fit --config recipes/kernel_reach2d.yaml
seed_everything: 0
model:
  class_path: torchikkt.train.KernelCostModule
  init_args:
    problem:
      equalities: [{type: final_state, name: goal, y_slice: [0, 2]}]
      inequalities:
        - {type: state_target, name: floor, indices: [1], target: [-0.3], scale: -1.0, times: all}
    widths: [1.0, 2.0, 4.0, 8.0, 16.0]
    criterion: trajectory
    order: 1
    alpha_nonneg: false
data:
  demos: data/reach2d/demos.npz
  val_demos: 2
trainer:
  max_epochs: 1
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args: {save_dir: runs, name: kernel_reach2d}
