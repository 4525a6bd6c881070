"""Reproductions of experiments: each module runs one benchmark and returns its table rows.

Each has ``run(json_path=None, out_dir=..., quick=False) -> list[dict]``, registered for
``torchikkt reproduce NAME`` with :func:`~torchikkt.reproduce.registry.register_experiment`:

* :mod:`~torchikkt.reproduce.point2d`: Sec. 6.1, IKKT with features / kernel against CIOC.
* :mod:`~torchikkt.reproduce.time_profile`: Sec. 6.2, direct / RBF / Gaussian weight maps.
* :mod:`~torchikkt.reproduce.noise`: Sec. 6.3, noisy demos, IKKT against a GLS variant.
* :mod:`~torchikkt.reproduce.box_slide`: Sec. 6.4, a hand slides a box; IKKT against CMA-ES.
* :mod:`~torchikkt.reproduce.door`: Sec. 6.5, a 7-DoF arm unlocks and opens a door.
* :mod:`~torchikkt.reproduce.drawer`: Sec. 6.6, a 7-DoF arm closes drawers at 4 heights.
* :mod:`~torchikkt.reproduce.scenes`: the robot tasks these three share.
* :mod:`~torchikkt.reproduce.lasa`: LASA handwriting, a learned tracking cost against the mean
  demo and a DMP.
* :mod:`~torchikkt.reproduce.pdp_arm`: PDP's two-link arm, cost weights and dynamics learned
  together (variable projection), against PDP's reported figures.
"""
