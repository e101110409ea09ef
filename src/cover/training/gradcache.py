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
Embed = Callable[
    [MicroBatch], tuple[torch.Tensor, torch.Tensor]
]  # micro-batch -> (context (b, D), actions (b, D))
LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (context (B, D), actions (B, D)) -> scalar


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
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Accumulate full-batch parameter gradients in .grad; returns (loss, context (B, D), actions (B, D)) detached."""
    if not micro_batches:
        raise ValueError("grad_cache_step needs at least one micro-batch")
    if len(micro_batches) == 1:  # nothing to cache: one ordinary forward/backward
        context, actions = embed(micro_batches[0])
        loss = loss_fn(context, actions)
        loss.backward()
        return loss.detach(), context.detach(), actions.detach()

    # 1. no-grad embeddings, remembering the RNG state each micro-batch started from
    states, contexts, actions = [], [], []
    with torch.no_grad():
        for mb in micro_batches:
            states.append(_rng_state(device))
            c, a = embed(mb)
            contexts.append(c)
            actions.append(a)
    after = _rng_state(device)

    # 2. full-batch loss; gradients stop at the embeddings (and the loss's own parameters, e.g. logit scale)
    context = torch.cat(contexts).requires_grad_()
    action = torch.cat(actions).requires_grad_()
    loss = loss_fn(context, action)
    loss.backward()
    assert context.grad is not None and action.grad is not None
    sizes = [c.shape[0] for c in contexts]
    context_grads = context.grad.split(sizes)
    action_grads = action.grad.split(sizes)

    # 3. re-forward with grad and push the cached embedding gradients through each micro-batch
    for mb, state, g_c, g_a in zip(micro_batches, states, context_grads, action_grads):
        _set_rng_state(state, device)
        c, a = embed(mb)
        torch.autograd.backward([c, a], [g_c.to(c.dtype), g_a.to(a.dtype)])
    _set_rng_state(after, device)  # continue as if only the first pass had drawn random numbers
    return loss.detach(), context.detach(), action.detach()
