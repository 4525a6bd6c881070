"""The experiments of ``torchikkt reproduce``: the paper's, LASA's and PDP's, beside the library.

Measured, not shipped: no module of the product packages imports this package. Each module
runs one experiment and returns its table rows, ``run(json_path=None, out_dir=...,
quick=False, **options) -> list[dict]``, registered for ``torchikkt reproduce NAME`` with
:func:`~torchikkt.experiments.registry.register_experiment`:

* :mod:`~torchikkt.experiments.point2d`: Sec. 6.1, IKKT with features / kernel against CIOC.
* :mod:`~torchikkt.experiments.time_profile`: Sec. 6.2, direct / RBF / Gaussian weight maps.
* :mod:`~torchikkt.experiments.noise`: Sec. 6.3, noisy demos, IKKT against a GLS variant.
* :mod:`~torchikkt.experiments.box_slide`: Sec. 6.4, a hand slides a box; IKKT against CMA-ES.
* :mod:`~torchikkt.experiments.door`: Sec. 6.5, a 7-DoF arm unlocks and opens a door.
* :mod:`~torchikkt.experiments.drawer`: Sec. 6.6, a 7-DoF arm closes drawers at 4 heights.
* :mod:`~torchikkt.experiments.lasa`: LASA handwriting, a learned tracking cost against the
  mean demo, a DMP and ``DemoBlend``.
* :mod:`~torchikkt.experiments.pdp_arm`: PDP's two-link arm, cost weights and dynamics learned
  together (variable projection), against PDP's reported figures.

The robot tasks are the product's (:mod:`torchikkt.tasks`); :mod:`.robot_common` holds the
steps the three robot experiments share, :mod:`.common` the tables and figures of all.
"""
