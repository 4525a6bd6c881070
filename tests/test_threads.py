"""torch_threads: the count inside the block, and the previous count restored after it."""

import pytest
import torch

from torchikkt._threads import torch_threads


def test_torch_threads_sets_and_restores_also_on_error():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError, match="boom"), torch_threads(1):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before
