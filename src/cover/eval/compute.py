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


def verifier_train_cost(
    verifier: Any, images: Any, histories: Any, chunks: Any, history_mask: Any, chunk_mask: Any,
    instructions: list[str], num_images: int, num_texts: int, pairs_seen: int, members: int, name: str = "CoVer verifier",
) -> TrainingCost:
    """Measured training FLOPs of a cached-feature verifier run (paper appendix "Training Computational Cost").

    A probe batch (B windows: images (B,H,W,3) uint8, histories (B,C,A), chunks (B,T,A), masks, B instructions)
    gives: the frozen image / text towers' forward per item (run once over `num_images` frames and `num_texts`
    strings to fill the cache) and one head's forward + InfoNCE + backward per pair, times `pairs_seen` pairs
    per member, times `members`.
    """
    import torch

    from cover.loss import info_nce

    backbone = verifier.backbone
    heads = list(getattr(verifier, "heads", [getattr(verifier, "head", None)]))
    if heads[0] is None:
        raise ValueError("verifier_train_cost needs a Verifier (with .head) or a VerifierEnsemble (with .heads)")
    head = heads[0]
    b = int(images.shape[0])
    with torch.no_grad():
        (img_tokens, img_mask), img_flops = count_flops(backbone.encode_images, images)
        (txt_tokens, txt_mask), txt_flops = count_flops(backbone.encode_texts, list(instructions))
    was = [p.requires_grad for p in head.parameters()]
    mode = head.training
    head.train()
    for p in head.parameters():
        p.requires_grad_(True)
    try:
        def step() -> None:
            states = torch.zeros(b, head.state_dim) if head.state_dim else None  # the FLOPs do not depend on values
            f = head.fuse(img_tokens, img_mask, txt_tokens, txt_mask, states)
            a = head.encode_actions(histories, chunks, history_mask, chunk_mask)
            info_nce(f, a, head.logit_scale()).backward()

        _, head_flops = count_flops(step)
    finally:
        head.zero_grad(set_to_none=True)
        for p, r in zip(head.parameters(), was):
            p.requires_grad_(r)
        head.train(mode)
    one_time = img_flops / b * num_images + txt_flops / b * num_texts
    return TrainingCost(
        name=name,
        flops_per_sample=head_flops / b,
        samples_seen=int(pairs_seen) * int(members),
        one_time_flops=float(one_time),
        note=(
            f"measured: head forward+backward per pair × {pairs_seen} pairs × {members} member(s); plus frozen towers "
            f"once over {num_images} frames and {num_texts} strings (cache)"
        ),
    )
