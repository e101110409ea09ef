"""`torch_threads`: a block of work at a fixed torch intra-op thread count, the caller's count given back after.

Float rounding depends on the thread count (a driven rollout or a training run amplifies it), and too many
threads per process oversubscribe shared cores; every stage that fixes a count for a while goes through here."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Within the block torch runs `n` intra-op threads (None or n <= 0: the caller's count, unchanged); on exit,
    also on error, the caller's count is restored."""
    import torch

    before = torch.get_num_threads()
    if n is not None and n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
