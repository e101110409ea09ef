"""Contrastive losses for the verifier (paper §3.2, Alg. 1 stage 2): bidirectional InfoNCE and a sigmoid variant.

Both take L2-normalised embeddings of the LOCAL batch. Under an initialised torch.distributed group with more
than one process, the embeddings are all-gathered so every rank scores its rows against the GLOBAL batch of
negatives; the gather is autograd-aware, so each rank's gradient includes the terms other ranks' losses
contribute through its embeddings, and averaging gradients over ranks (data parallel) yields exactly the
gradient of the full-batch loss. Every rank must pass the same local batch size.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F


def _world() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside an initialised process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class _GatherWithGrad(torch.autograd.Function):
    """all_gather whose backward sums every rank's gradient for this rank's slice (a reduce-scatter)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts, dim=0)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        # Rank r's rows enter every rank's loss as negatives; the gradient it needs is the sum over ranks.
        # all_reduce + slice is a reduce-scatter that every backend (gloo included) supports.
        grad = grad.contiguous()
        dist.all_reduce(grad)
        batch = grad.shape[0] // dist.get_world_size()
        return grad[dist.get_rank() * batch : (dist.get_rank() + 1) * batch]


def gather_batch(x: torch.Tensor) -> torch.Tensor:
    """(B, ...) local -> (W*B, ...) global, rank-major; gradients flow back to each rank's own slice."""
    _, world = _world()
    if world == 1:
        return x
    if x.requires_grad:
        # A no-grad gather would silently drop d(loss_k)/d(x_r) for k != r: the cross-rank negative terms.
        return _GatherWithGrad.apply(x)
    parts = [torch.empty_like(x) for _ in range(world)]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def _wide(x: torch.Tensor) -> torch.Tensor:
    """Similarities in at least float32: bf16 logits lose the small margins InfoNCE learns from."""
    return x.to(torch.promote_types(x.dtype, torch.float32))


def _excluded_pairs(
    batch: int,
    offset: int,
    same_target: torch.Tensor | None,
    window_ids: torch.Tensor | None,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(f->a, a->f) masks, each (B, G) bool: True where local row i and global column j share a target off the diagonal."""
    if same_target is not None and window_ids is not None:
        raise ValueError("pass either same_target or window_ids, not both")
    if window_ids is not None:
        if window_ids.shape != (batch,):
            raise ValueError(f"window_ids must be (B,) = ({batch},), got {tuple(window_ids.shape)}")
        same_fa = window_ids[:, None] == gather_batch(window_ids.detach())[None, :]
        same_af = same_fa  # equal ids are symmetric
    elif same_target is not None:
        global_batch = batch * _world()[1]
        if same_target.shape != (global_batch, global_batch):
            raise ValueError(
                f"same_target must be (G, G) = ({global_batch}, {global_batch}) for the global batch, "
                f"got {tuple(same_target.shape)}"
            )
        same_target = same_target.to(device=device, dtype=torch.bool)
        same_fa = same_target[offset : offset + batch]  # this rank's context rows
        same_af = same_target[:, offset : offset + batch].T  # this rank's action columns, as rows
    else:
        return None
    rows = torch.arange(batch, device=device)
    masks = []
    for same in (same_fa, same_af):
        same = same.clone()
        same[rows, rows + offset] = False  # the diagonal stays the positive
        masks.append(same)
    return masks[0], masks[1]


def _check(context: torch.Tensor, actions: torch.Tensor) -> None:
    if context.ndim != 2 or context.shape != actions.shape:
        raise ValueError(
            f"context and actions must both be (B, D), got {tuple(context.shape)} and {tuple(actions.shape)}"
        )


def _check_extra(extra: torch.Tensor, context: torch.Tensor, name: str = "extra_actions") -> torch.Tensor:
    if extra.ndim != 3 or extra.shape[0] != context.shape[0] or extra.shape[2] != context.shape[1]:
        raise ValueError(
            f"{name} must be (B, N, D) = ({context.shape[0]}, N, {context.shape[1]}), got {tuple(extra.shape)}"
        )
    return extra


def chunk_distance(positive: torch.Tensor, extras: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, N) RMS distance of extra chunk n of row b from row b's true chunk, over its real steps and dimensions.

    positive (B, T, A) and extras (B, N, T, A) in the verifier's normalised action units; mask (B, T) marks the
    real steps of the true chunk.
    """
    if extras.ndim != 4 or extras.shape[0] != positive.shape[0] or extras.shape[2:] != positive.shape[1:]:
        raise ValueError(f"extras must be (B, N, T, A) matching positive {tuple(positive.shape)}, got {tuple(extras.shape)}")
    w = mask.to(extras.dtype)[:, None, :, None]  # (B, 1, T, 1)
    sq = ((extras - positive[:, None]) ** 2 * w).sum(dim=(2, 3))
    count = (w.sum(dim=(2, 3)) * extras.shape[-1]).clamp(min=1)
    return (sq / count).sqrt()


def near_duplicates(
    positive: torch.Tensor, extras: torch.Tensor, mask: torch.Tensor, threshold: float
) -> torch.Tensor:
    """(B, N) bool, True where extra chunk n of row b is within `threshold` of row b's true chunk
    (`chunk_distance`). Such a chunk is a correct action, not a negative, so it leaves the denominator (the same
    reason rephrases of one window do)."""
    return chunk_distance(positive, extras, mask) < threshold


def info_nce(
    context: torch.Tensor,
    actions: torch.Tensor,
    logit_scale: torch.Tensor | float,
    same_target: torch.Tensor | None = None,
    *,
    window_ids: torch.Tensor | None = None,
    extra_actions: torch.Tensor | None = None,
    extra_mask: torch.Tensor | None = None,
    extra_contexts: torch.Tensor | None = None,
    extra_context_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Bidirectional InfoNCE of paper Alg. 1 (lines 11-14): mean over rows of (L^{f->a} + L^{a->f}) / 2.

    context, actions: (B, D) L2-normalised local embeddings; logit_scale: multiplier on cosines (already
    exponentiated, CLIP style). same_target: (G, G) or (B, G) bool, True for pairs that are NOT negatives (one
    action window under two rephrases), for the global batch G = W*B; window_ids: (B,) int, the same mask derived
    as equal ids. Those off-diagonal logits leave both softmax denominators. Returns the local-row mean (B rows vs
    G columns); its mean over ranks is the full-batch loss.

    extra_actions: (B, N, D) row-specific negatives — action windows that are wrong *in row i's own scene*
    (counterfactual, time-shifted or policy-sampled chunks, `cover.training.negatives`) — appended to row i's
    f->a denominator beside the in-batch columns; extra_mask: (B, N) bool, False for slots that are not negatives
    (padding, or near-duplicates of the true chunk, `near_duplicates`). In-batch negatives come from other scenes,
    so the paper's loss never has to separate the right chunk from a plausible wrong one in the same scene; these
    do. The a->f direction is unchanged by them (an extra chunk has no context of its own).

    extra_contexts: (B, N', D) row-specific context negatives — row i's own image under an instruction naming
    another object of its scene (`cover.training.negatives.swapped_instructions`) — appended to row i's a->f
    denominator; extra_context_mask: (B, N') bool, False for slots that are not negatives. In-batch contexts
    differ in image and instruction at once, so the a->f loss can be met from the image alone; these differ only
    in the object the instruction names, so the text has to decide.
    """
    _check(context, actions)
    rank, _ = _world()
    batch = context.shape[0]
    ctx_all, act_all = gather_batch(context), gather_batch(actions)  # (G, D)
    offset = rank * batch
    logits_fa = logit_scale * _wide(context) @ _wide(act_all).T  # (B, G): local contexts vs global actions
    logits_af = logit_scale * _wide(actions) @ _wide(ctx_all).T  # (B, G): local actions vs global contexts
    excluded = _excluded_pairs(batch, offset, same_target, window_ids, context.device)
    if excluded is not None:
        # A rephrase of the same window is a correct match, not a negative: drop it from the denominators
        # (a -inf logit contributes exp(-inf) = 0) instead of pushing it away.
        logits_fa = logits_fa.masked_fill(excluded[0], float("-inf"))
        logits_af = logits_af.masked_fill(excluded[1], float("-inf"))
    if extra_actions is not None:
        extra = logit_scale * torch.einsum("bd,bnd->bn", _wide(context), _wide(_check_extra(extra_actions, context)))
        if extra_mask is not None:
            if extra_mask.shape != extra.shape:
                raise ValueError(f"extra_mask must be (B, N) = {tuple(extra.shape)}, got {tuple(extra_mask.shape)}")
            extra = extra.masked_fill(~extra_mask.to(device=extra.device, dtype=torch.bool), float("-inf"))
        logits_fa = torch.cat([logits_fa, extra], dim=1)  # (B, G + N); the target column index is unchanged
    if extra_contexts is not None:
        extra = logit_scale * torch.einsum("bd,bnd->bn", _wide(actions), _wide(_check_extra(extra_contexts, actions, "extra_contexts")))
        if extra_context_mask is not None:
            if extra_context_mask.shape != extra.shape:
                raise ValueError(
                    f"extra_context_mask must be (B, N) = {tuple(extra.shape)}, got {tuple(extra_context_mask.shape)}"
                )
            extra = extra.masked_fill(~extra_context_mask.to(device=extra.device, dtype=torch.bool), float("-inf"))
        logits_af = torch.cat([logits_af, extra], dim=1)  # (B, G + N')
    targets = torch.arange(batch, device=context.device) + offset
    return (F.cross_entropy(logits_fa, targets) + F.cross_entropy(logits_af, targets)) / 2


def sigmoid_loss(
    context: torch.Tensor,
    actions: torch.Tensor,
    logit_scale: torch.Tensor | float,
    logit_bias: torch.Tensor | float,
    same_target: torch.Tensor | None = None,
    *,
    window_ids: torch.Tensor | None = None,
) -> torch.Tensor:
    """SigLIP pairwise sigmoid loss (Zhai et al. 2023), the alternative to Alg. 1's softmax objective.

    Every (context_i, action_j) pair is an independent binary problem with logit scale * cos + bias; the label is
    +1 on the diagonal and on same-target pairs (another rephrase of the same window IS a correct match), -1
    elsewhere. Returns the local-row loss summed over the G columns and divided by B, so the mean over ranks is the
    full-batch loss. Shapes as in `info_nce`; logit_bias: learnable scalar (SigLIP initialises it at -10).
    """
    _check(context, actions)
    rank, _ = _world()
    batch = context.shape[0]
    act_all = gather_batch(actions)  # (G, D); one direction suffices: the pairwise loss is symmetric
    offset = rank * batch
    logits = logit_scale * _wide(context) @ _wide(act_all).T + logit_bias  # (B, G)
    labels = -torch.ones_like(logits)
    rows = torch.arange(batch, device=context.device)
    labels[rows, rows + offset] = 1.0
    excluded = _excluded_pairs(batch, offset, same_target, window_ids, context.device)
    if excluded is not None:
        labels = labels.masked_fill(excluded[0], 1.0)
    # Sigmoid instead of softmax: no normalisation over the batch, so the loss needs no global denominator
    # and a large initial negative bias keeps the many easy negatives from dominating early training.
    return -F.logsigmoid(labels * logits).sum() / batch


def same_scene_ranking(
    context: torch.Tensor,
    actions: torch.Tensor,
    extra_actions: torch.Tensor,
    logit_scale: torch.Tensor | float,
    distance: torch.Tensor,
    rankable: torch.Tensor,
    temperature: float,
    include_true: bool = True,
) -> torch.Tensor:
    """Listwise ranking of one scene's chunks: mean over rows of CE(q_i, softmax(scale * cos(f_i, ·))).

    Row i's list is its true chunk (distance 0) and its extra chunks (B, N, D) at `distance` (B, N) from it
    (RMS, normalised action units); `rankable` (B, N) bool drops padding slots. The target q_i ∝ exp(-d /
    temperature) prefers a chunk the closer it is to the expert's, so, unlike InfoNCE, two wrong chunks get an
    order: what selecting among a policy's own samples needs (§3.3), where the true chunk is never a candidate.
    Rows are local (a per-row loss needs no gather).

    include_true=False ranks the extra chunks among themselves (the true chunk leaves the list; rows with no
    rankable slot leave the mean). With it in the list, slots far from the expert's chunk (at the policy's own
    states typically ~1.3 normalised units, against a temperature of 0.2) get almost no target weight, and the
    term barely orders them.
    """
    _check(context, actions)
    extra = _check_extra(extra_actions, context)
    if distance.shape != extra.shape[:2] or rankable.shape != extra.shape[:2]:
        raise ValueError(
            f"distance and rankable must be (B, N) = {tuple(extra.shape[:2])}, got {tuple(distance.shape)} and "
            f"{tuple(rankable.shape)}"
        )
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    true_kept = torch.full_like(rankable[:, :1], include_true, dtype=torch.bool)
    keep = torch.cat([true_kept, rankable.to(torch.bool)], dim=1)  # (B, 1 + N)
    rows = keep.any(1)
    if not rows.any():
        return context.sum() * 0.0  # no row has a list: nothing to rank (keeps the graph)
    keep = keep[rows]
    pool = torch.cat([_wide(actions)[:, None], _wide(extra)], dim=1)[rows]  # (B', 1 + N, D)
    logits = logit_scale * torch.einsum("bd,bnd->bn", _wide(context)[rows], pool)
    dist = torch.cat([torch.zeros_like(distance[:, :1]), distance], dim=1)[rows].to(logits.dtype)
    target = torch.softmax((-dist / temperature).masked_fill(~keep, float("-inf")), dim=1)
    log_p = torch.log_softmax(logits.masked_fill(~keep, float("-inf")), dim=1)
    return -(target * log_p.masked_fill(~keep, 0.0)).sum(1).mean()


@torch.no_grad()
def batch_top1(
    context: torch.Tensor, actions: torch.Tensor, same_target: torch.Tensor | None = None
) -> tuple[float, float]:
    """In-batch top-1 (context->action, action->context) over a (B, D) local batch; same-target hits count as correct."""
    _check(context, actions)
    sims = _wide(context) @ _wide(actions).T  # (B, B)
    rows = torch.arange(sims.shape[0], device=sims.device)
    correct = torch.zeros_like(sims, dtype=torch.bool)
    correct[rows, rows] = True
    if same_target is not None:
        correct |= same_target.to(device=sims.device, dtype=torch.bool)
    f2a = correct[rows, sims.argmax(1)].float().mean().item()
    a2f = correct[sims.argmax(0), rows].float().mean().item()
    return f2a, a2f
