"""Held-out top-1 action retrieval during training (paper appendix "Verifier Scaling Details": pool of 64).

Uses the pools and the tie-as-miss rule of `cover.metrics`, so the number logged while training is the one
`cover eval offline` reports; the embeddings come from a `ContextSource`, so cached features are reused.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from cover.ensemble import Combine, combine_embeddings
from cover.metrics import retrieval_pools, top1_retrieval
from cover.training.inputs import ActionTensors, ContextSource
from cover.verifier import VerifierHead, cosine_scores

log = logging.getLogger(__name__)


def feasible_pool(episode: np.ndarray, pool: int) -> int:
    """Largest pool <= `pool` for which every window has enough distractors from OTHER episodes."""
    _, counts = np.unique(episode, return_counts=True)
    return int(min(pool, len(episode) - counts.max() + 1))


@torch.no_grad()
def heldout_top1(
    heads: list[VerifierHead],
    source: ContextSource,
    actions: ActionTensors,
    pool: int = 64,
    seed: int = 0,
    batch_size: int = 256,
    combine: Combine = "embeddings",
) -> tuple[float, int]:
    """(top-1 retrieval of the heads' combined embeddings (`cover.ensemble`), pool used) over every window of
    `source.data`.

    Each window's context (its frame + template instruction) scores its own action window against pool-1
    windows from other episodes; a smaller pool is used (and logged) when the held-out set is too small.
    """
    data = source.data
    used = feasible_pool(data.episode, pool)
    if used < 2:
        raise ValueError("held-out retrieval needs windows from at least 2 episodes")
    if used < pool:
        log.warning("held-out set too small for a pool of %d; using %d", pool, used)
    modes = [h.training for h in heads]
    for h in heads:
        h.eval()
    try:
        contexts, acts = [], []
        for start in range(0, len(data), batch_size):
            rows = np.arange(start, min(len(data), start + batch_size))
            inputs = source.context(rows, [data.instruction(i) for i in rows])
            index = torch.from_numpy(rows).to(actions.histories.device)
            contexts.append(combine_embeddings([h.fuse(*inputs) for h in heads], combine).float())
            acts.append(combine_embeddings([h.encode_actions(*actions.rows(index)) for h in heads], combine).float())
        context, action = torch.cat(contexts), torch.cat(acts)
        pools = torch.from_numpy(retrieval_pools(len(data), used, seed, groups=data.episode)).to(
            action.device
        )
        return top1_retrieval(cosine_scores(context, action[pools]).cpu()), used
    finally:
        for h, mode in zip(heads, modes):
            h.train(mode)
