"""Training compute accounting (paper appendix "Training Computational Cost Analysis").

Where the paper estimates C ≈ 6ND, this counts the FLOPs of the runs actually made: one training step
is run under `torch.utils.flop_counter.FlopCounterMode`, divided by its batch size to get FLOPs per
sample, and multiplied by the samples the run saw. The verifier adds the one-time forward pass of the
frozen towers that fills the feature cache (no backward through them: they are frozen).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch.utils.flop_counter import FlopCounterMode


def count_flops(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, int]:
    """Run fn(*args, **kwargs) once under the FLOP counter; returns (its result, total FLOPs)."""
    with FlopCounterMode(display=False) as counter:
        out = fn(*args, **kwargs)
    return out, int(counter.get_total_flops())


@dataclass(frozen=True)
class TrainingCost:
    """FLOPs of one training run."""

    name: str  # row label
    flops_per_sample: float  # forward + backward of the trainable part, per training sample
    samples_seen: int  # training samples processed (steps × batch, augmented pairs included)
    one_time_flops: float = 0.0  # e.g. the frozen-tower forward that fills the feature cache
    note: str = ""  # how the numbers were obtained

    @property
    def total(self) -> float:
        return self.flops_per_sample * self.samples_seen + self.one_time_flops


def cost_table(costs: list[TrainingCost]) -> list[dict[str, Any]]:
    """Rows {name, total_flops, relative} with the cost relative to the first entry (the base policy)."""
    if not costs:
        return []
    ref = costs[0].total
    if ref <= 0:
        raise ValueError(f"the reference run {costs[0].name!r} has no FLOPs; cannot compute relative costs")
    return [
        {
            "name": c.name,
            "flops_per_sample": c.flops_per_sample,
            "samples_seen": c.samples_seen,
            "one_time_flops": c.one_time_flops,
            "total_flops": c.total,
            "relative": c.total / ref,
            "note": c.note,
        }
        for c in costs
    ]
