"""Make the in-repo ``torchikkt`` importable when the package is not installed; the
``numerics`` marker and the input jitter of the numerically sensitive tests.

Tests marked ``@pytest.mark.numerics`` assert results that must not depend on the BLAS
kernel, the CPU or the order of sums. ``.ci/run`` runs them a second time under another
OpenBLAS kernel (``OPENBLAS_CORETYPE``) and with ``--jitter 1e-15`` (or the environment
variable ``TORCHIKKT_TEST_JITTER``): the ``jitter`` fixture then multiplies the inputs a test
passes through it by ``1 + ε N(0, 1)`` (seeded), so an answer that flips under a relative
1e-15 change of the data fails in CI, not on a user's machine.

Under pytest-xdist (``-n N``, the README's test command) each worker runs one thread.
"""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One thread per worker under ``pytest -n N`` (pytest-xdist): N workers with the default
    # thread count each would oversubscribe the cores. Set before torch and the BLAS load;
    # a count the caller set stays.
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")


def pytest_addoption(parser):
    parser.addoption(
        "--jitter",
        type=float,
        default=None,
        help="relative input jitter of the numerics tests (default: $TORCHIKKT_TEST_JITTER or 0)",
    )


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "numerics: results that must not depend on the BLAS kernel, CPU or summation order "
        "(rerun by .ci/run under a second OpenBLAS kernel and with --jitter 1e-15)",
    )


def jitter_level(config) -> float:
    """The relative jitter of this run (``--jitter``, else ``$TORCHIKKT_TEST_JITTER``, else 0)."""
    value = config.getoption("--jitter")
    if value is None:
        value = float(os.environ.get("TORCHIKKT_TEST_JITTER", "0") or 0.0)
    return float(value)


@pytest.fixture
def jitter(request):
    """``jitter(x)``: ``x`` times ``1 + ε N(0, 1)`` under ``--jitter ε`` (else ``x`` itself).

    Works on torch tensors and numpy arrays; each call draws from one generator seeded by the
    test's name, so a failure reproduces.
    """
    import zlib

    import numpy as np
    import torch

    eps = jitter_level(request.config)
    rng = np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))

    def apply(x):
        if eps == 0.0:
            return x
        noise = rng.standard_normal(tuple(x.shape))
        if isinstance(x, torch.Tensor):
            return x * (1 + eps * torch.as_tensor(noise, dtype=x.dtype, device=x.device))
        return np.asarray(x) * (1 + eps * noise)

    apply.eps = eps  # type: ignore[attr-defined]
    return apply
