import torch
import torchikkt as ik

T, n = 20, 2
features = [
    ik.Acceleration(from_rest=True),                    # the shipped demos were made with it
    ik.FinalState("goal", target=(0, 2)),               # x_T − y[0:2]
    ik.StateTarget("via", target=(2, 4), times=[6, 7, 8]),
]
contact = ik.StateTarget("contact", indices=[1], target=(4, 5), times=[12, 13, 14])
above = ik.StateTarget("above_line", indices=[1], target=(4, 5), scale=-1.0,  # y4 − x1 ≤ 0
                       times=[t for t in range(1, T + 1) if t not in (12, 13, 14)])
problem = ik.Problem(T, n, features, equalities=[contact], inequalities=[above])

demos = ik.DemoSet.load("data/point2d/demos.npz")
cost = ik.SquaredFeatureCost.from_problem(problem, {"acceleration": "shared", "goal": "shared"},
                                          default="direct")
result = ik.fit(cost, problem, demos.x, demos.y, nonneg=True)   # one exact QP (PIQP)
