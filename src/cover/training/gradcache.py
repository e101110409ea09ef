"""Gradient caching (Gao et al. 2021, "Scaling Deep Contrastive Learning Batch Size under Memory Limited Setup").

Paper-scale batches (2k-32k pairs, §4.1) do not fit one forward with activations, but plain gradient
accumulation would shrink the negatives to a micro-batch. GradCache keeps ALL of them:
  1. embed every micro-batch without grad (activations freed at once);
  2. compute the loss on the full batch of embeddings and backprop it to the embeddings only;
  3. re-forward each micro-batch with grad and backprop its slice of those cached embedding gradients.
The parameter gradients equal the full-batch ones because the loss depends on parameters only through the
embeddings (plus the logit scale, which step 2 reaches directly). Each micro-batch's RNG state is replayed in
step 3, so dropout draws the same masks in both passes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import torch

MicroBatch = TypeVar("MicroBatch")
# micro-batch -> embeddings, e.g. (context (b, D), actions (b, D)) or (context, actions, extra (b, N, D)); every
# tensor's first dimension is the micro-batch's rows
Embed = Callable[[MicroBatch], tuple[torch.Tensor, ...]]
LossFn = Callable[..., torch.Tensor]  # the full batch's embeddings, in Embed's order -> scalar


def _rng_state(device: torch.device | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    cuda = torch.cuda.get_rng_state(device) if device is not None and device.type == "cuda" else None
    return torch.get_rng_state(), cuda


def _set_rng_state(state: tuple[torch.Tensor, torch.Tensor | None], device: torch.device | None) -> None:
    torch.set_rng_state(state[0])
    if state[1] is not None:
        torch.cuda.set_rng_state(state[1], device)


def grad_cache_step(
    embed: Embed,
    micro_batches: Sequence[MicroBatch],
    loss_fn: LossFn,
    device: torch.device | None = None,
) -> tuple[torch.Tensor, ...]:
    """Accumulate full-batch parameter gradients in .grad; returns (loss, *embeddings of the full batch) detached."""
    if not micro_batches:
        raise ValueError("grad_cache_step needs at least one micro-batch")
    if len(micro_batches) == 1:  # nothing to cache: one ordinary forward/backward
        parts = embed(micro_batches[0])
        loss = loss_fn(*parts)
        loss.backward()
        return (loss.detach(), *(p.detach() for p in parts))

    # 1. no-grad embeddings, remembering the RNG state each micro-batch started from
    states, outputs = [], []
    with torch.no_grad():
        for mb in micro_batches:
            states.append(_rng_state(device))
            outputs.append(embed(mb))
    after = _rng_state(device)

    # 2. full-batch loss; gradients stop at the embeddings (and the loss's own parameters, e.g. logit scale)
    full = [torch.cat(group).requires_grad_() for group in zip(*outputs)]
    loss = loss_fn(*full)
    loss.backward()
    sizes = [out[0].shape[0] for out in outputs]
    grads = [t.grad.split(sizes) if t.grad is not None else [None] * len(sizes) for t in full]

    # 3. re-forward with grad and push the cached embedding gradients through each micro-batch
    for i, (mb, state) in enumerate(zip(micro_batches, states)):
        _set_rng_state(state, device)
        parts = embed(mb)
        pairs = [(p, g[i].to(p.dtype)) for p, g in zip(parts, grads) if g[i] is not None]
        torch.autograd.backward([p for p, _ in pairs], [g for _, g in pairs])
    _set_rng_state(after, device)  # continue as if only the first pass had drawn random numbers
    return (loss.detach(), *(t.detach() for t in full))
