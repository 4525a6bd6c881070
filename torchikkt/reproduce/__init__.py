"""Reproductions of experiments: each module runs one benchmark and returns its table rows.

* :mod:`torchikkt.reproduce.lasa`: LASA handwriting, Inverse KKT against a DMP baseline.
"""
