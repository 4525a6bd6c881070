"""Caches of tensors keep only what was made outside a torch.func transform."""

from __future__ import annotations

import torch
from torch.func import hessian, vmap

from torchikkt.problem import Velocity
from torchikkt.problem.reuse import made_in_transform


def test_made_in_transform_tells_a_tensor_made_inside_vmap_or_hessian():
    seen = []

    def f(x):
        seen.append(torch.arange(3, dtype=x.dtype))  # a constant, made inside the transform
        return (x * seen[-1]).sum()

    vmap(hessian(f))(torch.ones(2, 3, dtype=torch.float64))
    assert made_in_transform(seen[0])
    assert not made_in_transform(torch.arange(3), None)
    assert made_in_transform(torch.arange(3), seen[0])


def test_window_data_made_inside_a_transform_is_not_cached_and_works_after():
    term = Velocity("v", times=[2, 3])
    x = torch.randn(2, 5, 2, dtype=torch.float64)

    def total(z):
        return term.evaluate(z[None], torch.zeros(1, 0, dtype=z.dtype), jacobian=False).values.sum()

    vmap(hessian(total))(x)
    assert not term.__dict__.get("_window_cache")  # nothing of the transform was kept
    steps, index, _ = term.window_data(4, x.device, x.dtype)
    assert steps.tolist() == [2, 3] and index.tolist() == [[1, 2], [2, 3]]
    assert term.__dict__["_window_cache"]  # outside a transform it is kept
    vmap(hessian(total))(x)  # and the kept one serves inside one


def test_bounded_cache_drops_the_least_recently_used_and_clears():
    from torchikkt.problem.reuse import BoundedCache

    cache = BoundedCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # a is now the most recent
    cache.put("c", 3)
    assert cache.get("b") is None and cache.get("a") == 1 and len(cache) == 2
    cache.clear()
    assert len(cache) == 0


def test_clear_caches_empties_the_module_caches():
    from torchikkt.problem.reuse import clear_caches
    from torchikkt.problem.windows import ROW_INDICES, repeat_rows
    from torchikkt.robot.derivatives import LINK_PLANS

    y = torch.arange(6.0).reshape(3, 2)
    assert repeat_rows(y, 2).tolist() == [[0, 1], [0, 1], [2, 3], [2, 3], [4, 5], [4, 5]]
    assert len(ROW_INDICES) >= 1
    clear_caches()
    assert len(ROW_INDICES) == 0 and len(LINK_PLANS) == 0
    assert repeat_rows(y, 2).shape == (6, 2)  # rebuilt on demand


def test_a_term_value_without_its_jacobian_says_which_term():
    import pytest

    from torchikkt.errors import ShapeError
    from torchikkt.problem import TermValue

    term = Velocity("v")
    value = TermValue(term, torch.arange(1, 3), torch.zeros(1, 2, 2), None)
    with pytest.raises(ShapeError, match=r"term 'v' \(Velocity\) gave no Jacobian"):
        value.required_jacobian()
