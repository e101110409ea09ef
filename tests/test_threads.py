import pytest
import torch

from cover.threads import torch_threads


def test_torch_threads_sets_the_count_inside_and_restores_the_callers_after():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with torch_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError, match="inside"), torch_threads(1):
            raise RuntimeError("inside")
        assert torch.get_num_threads() == 2  # restored on error too
        for unset in (None, 0, -1):  # the caller's count, unchanged
            with torch_threads(unset):
                assert torch.get_num_threads() == 2
            assert torch.get_num_threads() == 2
        with torch_threads(1):
            torch.set_num_threads(3)  # work inside that changes the count does not leak out
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
