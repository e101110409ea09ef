"""Offline verifier evaluation on held-out windows (paper appendix "Verifier Performance Analysis").

Given a verifier, optionally a base policy, and held-out windows (unseen layouts; instructions replaced by
held-out phrasings where given), computes:
  top-1 retrieval  the ground-truth action window against 63 from other episodes (pool of 64);
  P / R / F1       ground-truth vs random (other-episode) action windows, threshold fixed on a validation
                   half of the episodes and reported on the other half;
  selected RMSE    RMSE of the verifier's pick among n policy candidates, n in (1, 2, 4, 16), with the
                   oracle (best of n) beside it, and the gap closure G = (RMSE_1 - RMSE_sel) / (RMSE_1 - RMSE_oracle);
  same-scene top-1 the true chunk against wrong chunks of the SAME scene (counterfactual, time-shifted, policy
                   samples): what test-time selection among one scene's candidates needs (§3.3).
  instruction following (`instruction_following`) whether the choice between the true chunk and the expert's
                   chunk toward another object follows the instruction: the swap test behind CoVer's rephrase
                   choice (§3.3 picks the rephrase whose candidates score best against the user's instruction).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from cover import metrics
from cover.data.windows import WindowDataset
from cover.policies.base import ChunkPolicy
from cover.verifier import encode_context_at


class VerifierLike(Protocol):
    """The part of the verifier contract (docs/architecture.md) the evaluation uses. A verifier whose context
    reads the proprio state also has `state_dim` > 0 and takes `encode_context(images, instructions, states)`."""

    def encode_context(self, images: torch.Tensor, instructions: list[str]) -> torch.Tensor: ...

    def encode_actions(
        self, histories: torch.Tensor, chunks: torch.Tensor, history_mask: torch.Tensor, chunk_mask: torch.Tensor
    ) -> torch.Tensor: ...

    def score(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class OfflineConfig:
    """What the offline evaluation measures."""

    pool_size: int = 64  # retrieval pool: ground truth + 63 distractors (paper appendix)
    max_queries: int = 1000  # held-out windows evaluated (paper: 1,000 tuples)
    candidate_ns: tuple[int, ...] = (1, 2, 4, 16)  # policy candidates for the selected-RMSE table
    max_policy_queries: int = 200  # windows for the policy-candidate table (it costs max(ns) samples each)
    batch_size: int = 64  # windows per encoder call
    seed: int = 0  # query subsampling, pools, negatives, policy noise


QUICK = OfflineConfig(max_queries=256, max_policy_queries=48)
FULL = OfflineConfig(max_queries=1000, max_policy_queries=200)


def _batches(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


@torch.no_grad()
def encode_windows(verifier: VerifierLike, data: WindowDataset, instructions: Sequence[str], batch_size: int = 64):
    """(N, D) context and (N, D) action embeddings of every window, under the given instructions."""
    ctx, act = [], []
    for sl in _batches(len(data), batch_size):
        ctx.append(encode_context_at(verifier, torch.from_numpy(data.images[sl]), list(instructions[sl]), data.states[sl]))
        act.append(
            verifier.encode_actions(
                torch.from_numpy(data.histories[sl]),
                torch.from_numpy(data.chunks[sl]),
                torch.from_numpy(data.history_mask[sl]),
                torch.from_numpy(data.chunk_mask[sl]),
            )
        )
    return torch.cat(ctx), torch.cat(act)


@torch.no_grad()
def retrieval_accuracy(
    verifier: VerifierLike, data: WindowDataset, instructions: Sequence[str], pool_size: int = 64, seed: int = 0,
    batch_size: int = 64,
) -> float:
    """Top-1 action retrieval with a pool of `pool_size` (ground truth + distractors from other episodes)."""
    ctx, act = encode_windows(verifier, data, instructions, batch_size)
    pools = metrics.retrieval_pools(len(data), pool_size, seed, groups=data.episode)
    scores = verifier.score(ctx, act[torch.from_numpy(pools)])  # (N, P)
    return metrics.top1_retrieval(scores)


def _align_chunks(cands: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fit policy chunks (..., Tp, A) to the verifier's window length t: truncate, or zero-pad with mask False."""
    tp = cands.shape[-2]
    mask = torch.ones((*cands.shape[:-2], t), dtype=torch.bool)
    if tp >= t:
        return cands[..., :t, :], mask
    pad = torch.zeros((*cands.shape[:-2], t - tp, cands.shape[-1]), dtype=cands.dtype)
    mask[..., tp:] = False
    return torch.cat([cands, pad], -2), mask


@torch.no_grad()
def policy_candidate_table(
    verifier: VerifierLike, policy: ChunkPolicy, data: WindowDataset, instructions: Sequence[str],
    ns: Sequence[int], seed: int = 0, batch_size: int = 8,
) -> dict[str, dict[int, float]]:
    """{"selected": {n: RMSE}, "oracle": {n: RMSE}} over policy candidates scored against each instruction."""
    nmax = max(ns)
    gen = torch.Generator().manual_seed(seed)
    t = data.chunks.shape[1]
    all_scores, all_cands = [], []
    for sl in _batches(len(data), batch_size):
        b = sl.stop - sl.start
        ins = list(instructions[sl])
        imgs = torch.from_numpy(data.images[sl])
        cands = policy.sample_chunks(
            imgs.repeat_interleave(nmax, 0),
            torch.from_numpy(data.states[sl]).repeat_interleave(nmax, 0),
            [s for s in ins for _ in range(nmax)],
            None,
            gen,
        )
        cands, cmask = _align_chunks(cands.float(), t)
        ctx = encode_context_at(verifier, imgs, ins, data.states[sl])
        hist = torch.from_numpy(data.histories[sl]).repeat_interleave(nmax, 0)
        hmask = torch.from_numpy(data.history_mask[sl]).repeat_interleave(nmax, 0)
        emb = verifier.encode_actions(hist, cands, hmask, cmask)
        all_scores.append(verifier.score(ctx, emb.reshape(b, nmax, -1)).numpy())
        all_cands.append(cands.reshape(b, nmax, t, -1).numpy())
    scores, cands = np.concatenate(all_scores), np.concatenate(all_cands)
    target, mask = data.chunks, data.chunk_mask
    selected = metrics.selected_rmse(scores, cands, target, ns, mask)
    oracle = {}
    for n in ns:
        err = ((cands[:, :n] - target[:, None]) ** 2 * mask[:, None, :, None]).sum((-2, -1))
        pick = err.argmin(1)
        oracle[int(n)] = metrics.rmse(cands[np.arange(len(cands)), pick], target, mask)
    closure = {int(n): gap_closure(selected[1], selected[int(n)], oracle[int(n)]) for n in ns if n > 1}
    return {"selected": selected, "oracle": oracle, "gap_closure": closure}


def gap_closure(rmse_one: float, rmse_selected: float, rmse_oracle: float) -> float:
    """G = (RMSE_1 - RMSE_selected) / (RMSE_1 - RMSE_oracle): the share of the best-of-n gain the verifier gets
    (1 = it always picks the best candidate, 0 = no better than one sample, < 0 = worse); NaN without a gap."""
    gap = rmse_one - rmse_oracle
    return float((rmse_one - rmse_selected) / gap) if gap > 0 else float("nan")


@torch.no_grad()
def same_scene_retrieval(
    verifier: VerifierLike,
    data: WindowDataset,
    instructions: Sequence[str],
    bank: Any,
    batch_size: int = 64,
) -> dict[str, Any]:
    """Top-1 of the true chunk among same-scene wrong chunks (`cover.training.negatives.NegativeBank`:
    counterfactual, time-shifted, policy samples; near-duplicates excluded), each scored with the window's own
    context and history, plus the pairwise accuracy against each kind. Ties count as misses."""
    from cover.training.negatives import KINDS

    true_scores, extra_scores = [], []
    q = bank.chunks.shape[1]
    for sl in _batches(len(data), batch_size):
        b = sl.stop - sl.start
        ctx = encode_context_at(verifier, torch.from_numpy(data.images[sl]), list(instructions[sl]), data.states[sl])
        hist, hmask = torch.from_numpy(data.histories[sl]), torch.from_numpy(data.history_mask[sl])
        act = verifier.encode_actions(hist, torch.from_numpy(data.chunks[sl]), hmask, torch.from_numpy(data.chunk_mask[sl]))
        extra = verifier.encode_actions(
            hist.repeat_interleave(q, 0),
            torch.from_numpy(bank.chunks[sl]).flatten(0, 1),
            hmask.repeat_interleave(q, 0),
            torch.from_numpy(bank.chunk_mask[sl]).flatten(0, 1),
        )
        true_scores.append(verifier.score(ctx, act[:, None]).squeeze(1).numpy())
        extra_scores.append(verifier.score(ctx, extra.reshape(b, q, -1)).numpy())
    pos, neg = np.concatenate(true_scores), np.concatenate(extra_scores)
    valid = bank.valid
    beaten = (neg >= pos[:, None]) & valid  # ties are misses
    rows = valid.any(1)
    out: dict[str, Any] = {
        "top1": float((~beaten.any(1))[rows].mean()) if rows.any() else float("nan"),
        "windows": int(rows.sum()),
        "mean_pool": float(valid.sum(1)[rows].mean() + 1) if rows.any() else 0.0,
        "pairwise": {},
    }
    for k in np.unique(bank.kind):
        cols = bank.kind == k
        v = valid[:, cols]
        out["pairwise"][KINDS[int(k)]] = float((~beaten[:, cols])[v].mean()) if v.any() else float("nan")
    return out


@torch.no_grad()
def instruction_following(
    verifier: VerifierLike,
    data: WindowDataset,
    named: Sequence[str],
    swapped: Sequence[str],
    counterfactual: int = 0,
    history: bool = True,
    batch_size: int = 64,
) -> dict[str, Any]:
    """Does the verifier's choice between a window's true chunk and its counterfactual chunk `counterfactual` (the
    expert's chunk from the same state toward another object) follow the instruction?

    Over the windows where that counterfactual exists: "named", the share where the true chunk scores above it
    under `named[i]` (the instruction naming the window's own target); "swapped", the share where the
    counterfactual scores above the true chunk under `swapped[i]` (the instruction naming the counterfactual's
    object); "following", their mean: 1.0 for a verifier that goes where the instruction says, 0.5 for one that
    ignores it (whatever it prefers); "per_episode", each episode's "following" over its windows (for intervals
    that resample episodes). Both chunks are scored with the window's own history, or with it masked
    (`history=False`: the first decision of an episode has none). Ties count as misses.

    The shares say which chunk wins; two mean score margins say why. With m = s(true) − s(counterfactual) under
    each instruction: "prior", the mean of (m_named + m_swapped) / 2, what the verifier prefers whatever the words
    (> 0: the true chunk); "sensitivity", the mean of m_named − m_swapped, how far naming the target instead of
    the other object moves the choice toward it (> 0 follows the words, 0 ignores them, < 0 goes against them)."""
    if data.counterfactuals is None or data.counterfactual_mask is None:
        raise ValueError("instruction_following needs windows with counterfactual chunks (scene labels); this "
                         "dataset has none: generate it with `cover data generate --scene-labels`")
    if not 0 <= counterfactual < data.counterfactuals.shape[1]:
        raise ValueError(f"counterfactual must be in [0, {data.counterfactuals.shape[1]}), got {counterfactual}")
    if len(named) != len(data) or len(swapped) != len(data):
        raise ValueError(f"named and swapped need one instruction per window ({len(data)}), got {len(named)} and "
                         f"{len(swapped)}")
    keep = np.flatnonzero(data.counterfactual_mask[:, counterfactual])
    wins: dict[str, list[np.ndarray]] = {"named": [], "swapped": []}
    margins: dict[str, list[np.ndarray]] = {"named": [], "swapped": []}
    for sl in _batches(len(keep), batch_size):
        idx = keep[sl]
        images = torch.from_numpy(data.images[idx])
        hist = torch.from_numpy(data.histories[idx])
        hmask = torch.from_numpy(data.history_mask[idx])
        if not history:
            hmask = torch.zeros_like(hmask)
        cmask = torch.from_numpy(data.chunk_mask[idx])
        true = verifier.encode_actions(hist, torch.from_numpy(data.chunks[idx]), hmask, cmask)
        other = verifier.encode_actions(hist, torch.from_numpy(data.counterfactuals[idx, counterfactual]), hmask, cmask)
        for key, texts, want_true in (("named", named, True), ("swapped", swapped, False)):
            ctx = encode_context_at(verifier, images, [texts[i] for i in idx], data.states[idx])
            s_true = verifier.score(ctx, true[:, None]).squeeze(1).numpy()
            s_other = verifier.score(ctx, other[:, None]).squeeze(1).numpy()
            wins[key].append(s_true > s_other if want_true else s_other > s_true)
            margins[key].append(s_true - s_other)
    out: dict[str, Any] = {"windows": int(len(keep))}
    for key, parts in wins.items():
        out[key] = float(np.concatenate(parts).mean()) if len(keep) else float("nan")
    out["following"] = (out["named"] + out["swapped"]) / 2
    m_named, m_swapped = (np.concatenate(margins[k]) if len(keep) else np.full(1, np.nan) for k in ("named", "swapped"))
    out["prior"] = float(((m_named + m_swapped) / 2).mean())
    out["sensitivity"] = float((m_named - m_swapped).mean())
    # per episode (windows of one episode are not independent: intervals resample episodes)
    both = (np.concatenate(wins["named"]).astype(float) + np.concatenate(wins["swapped"])) / 2 if len(keep) else np.zeros(0)
    episodes = data.episode[keep]
    ids = np.unique(episodes)
    out["per_episode"] = {"episode": ids.tolist(),
                          "following": [float(both[episodes == e].mean()) for e in ids]}
    return out


def _split_episodes(data: WindowDataset, seed: int) -> tuple[np.ndarray, np.ndarray]:
    eps = np.unique(data.episode)
    rng = np.random.default_rng(seed)
    val_eps = rng.choice(eps, size=max(1, len(eps) // 2), replace=False)
    is_val = np.isin(data.episode, val_eps)
    return np.flatnonzero(is_val), np.flatnonzero(~is_val)


@torch.no_grad()
def binary_classification(
    verifier: VerifierLike, data: WindowDataset, instructions: Sequence[str], seed: int = 0, batch_size: int = 64
) -> dict[str, float]:
    """P/R/F1 of ground-truth (positive) vs other-episode (negative) actions; threshold fixed on a val half."""
    ctx, act = encode_windows(verifier, data, instructions, batch_size)
    rng = np.random.default_rng(seed + 1)
    n = len(data)
    neg_idx = np.empty(n, dtype=np.int64)
    for i in range(n):
        others = np.flatnonzero(data.episode != data.episode[i])
        neg_idx[i] = rng.choice(others)
    pos = verifier.score(ctx, act[:, None]).squeeze(1).numpy()
    neg = verifier.score(ctx, act[torch.from_numpy(neg_idx)][:, None]).squeeze(1).numpy()
    val, test = _split_episodes(data, seed)
    threshold = metrics.choose_threshold(pos[val], neg[val])
    p, r, f1 = metrics.precision_recall_f1(pos[test], neg[test], threshold)
    return {"precision": p, "recall": r, "f1": f1, "threshold": threshold, "val_windows": len(val), "test_windows": len(test)}


def subsample(data: WindowDataset, max_n: int, seed: int) -> tuple[WindowDataset, np.ndarray]:
    """At most max_n windows, uniformly without replacement (sorted, so episodes stay contiguous)."""
    if len(data) <= max_n:
        return data, np.arange(len(data))
    idx = np.sort(np.random.default_rng(seed).choice(len(data), size=max_n, replace=False))
    return data.subset(idx), idx


def evaluate_offline(
    verifier: VerifierLike,
    data: WindowDataset,
    cfg: OfflineConfig,
    instructions: Sequence[str] | None = None,
    policy: ChunkPolicy | None = None,
    progress: Callable[[str], None] | None = None,
    same_scene: Any = None,
) -> dict[str, Any]:
    """All offline metrics on held-out `data`; `instructions` (N) replaces the templates (held-out phrasings);
    `same_scene`: a `NegativesConfig` for the same-scene pool (None: skipped), its policy samples from `policy`."""
    if len(np.unique(data.episode)) < 2:
        raise ValueError("offline evaluation needs held-out windows from at least 2 episodes")
    ins_all = list(instructions) if instructions is not None else [data.instruction(i) for i in range(len(data))]
    if len(ins_all) != len(data):
        raise ValueError(f"instructions has {len(ins_all)} entries for {len(data)} windows")
    sub, idx = subsample(data, cfg.max_queries, cfg.seed)
    ins = [ins_all[i] for i in idx]
    pool = min(cfg.pool_size, len(sub))
    out: dict[str, Any] = {"num_queries": len(sub), "pool_size": pool}
    out["top1_retrieval"] = retrieval_accuracy(verifier, sub, ins, pool, cfg.seed, cfg.batch_size)
    out["top1_chance"] = 1.0 / pool
    if progress:
        progress("retrieval")
    out["binary"] = binary_classification(verifier, sub, ins, cfg.seed, cfg.batch_size)
    if progress:
        progress("binary classification")
    if policy is not None:
        psub, pidx = subsample(sub, cfg.max_policy_queries, cfg.seed + 2)
        out["candidates"] = policy_candidate_table(
            verifier, policy, psub, [ins[i] for i in pidx], cfg.candidate_ns, cfg.seed
        )
        out["candidates"]["num_queries"] = len(psub)
        if progress:
            progress("policy candidates")
    if same_scene is not None and same_scene.total:
        from cover.training.negatives import build_negative_bank, sample_policy_chunks

        ssub, sidx = subsample(sub, cfg.max_policy_queries, cfg.seed + 3)
        samples = None
        if same_scene.policy and policy is not None:
            samples = sample_policy_chunks(policy, ssub, same_scene.policy * 2, seed=cfg.seed + 4)
        elif same_scene.policy:
            same_scene = dataclasses.replace(same_scene, policy=0)
        if same_scene.counterfactual and getattr(ssub, "counterfactuals", None) is None:
            same_scene = dataclasses.replace(same_scene, counterfactual=0)
        bank = build_negative_bank(ssub, same_scene, ssub.action_stats(), samples)
        if bank is not None:
            out["same_scene"] = same_scene_retrieval(verifier, ssub, [ins[i] for i in sidx], bank, cfg.batch_size)
            out["same_scene"]["config"] = dataclasses.asdict(same_scene)
        if progress:
            progress("same-scene retrieval")
    return out
