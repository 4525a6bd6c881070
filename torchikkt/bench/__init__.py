"""Benchmarks: the library against its peers, measured beside the product.

Measured, not shipped: no module of the product packages imports this package. Each module
registers its ``torchikkt bench NAME`` entry (:mod:`.registry`) and prints its table while it
runs; ``--json`` keeps the rows, and ``benchmarks/`` at the repository root keeps dated
results of them.

* :mod:`.plan_ipopt`: ``bench plan``, the planner against CasADi + IPOPT (:mod:`.ipopt`
  translates a problem into CasADi), and the local minima each ends in (``--seeds``).
* :mod:`.plan`: the planner against SLSQP (:mod:`.scipy_reference`), and the banded solver
  backends.
* :mod:`.fit`: ``bench fit``, the exact fit's time and memory, a fresh process per row.
* :mod:`.kinematics`: ``bench kinematics`` (FK and feature Jacobians of the shipped arm)
  and ``bench fk`` (robot terms: analytic derivatives against ``torch.func``).
"""
