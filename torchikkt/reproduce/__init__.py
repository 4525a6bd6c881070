"""Reproductions of experiments: each module runs one benchmark and returns its table rows.

Each has ``run(json_path=None, out_dir=..., quick=False) -> list[dict]``:

* :mod:`~torchikkt.reproduce.point2d`: Sec. 6.1, IKKT with features / kernel against CIOC.
* :mod:`~torchikkt.reproduce.time_profile`: Sec. 6.2, direct / RBF / Gaussian weight maps.
* :mod:`~torchikkt.reproduce.noise`: Sec. 6.3, noisy demos, IKKT against a GLS variant.
* :mod:`~torchikkt.reproduce.lasa`: LASA handwriting, Inverse KKT against a DMP baseline.
"""
