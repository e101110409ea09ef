"""Offline verifier and action metrics as pure functions: arrays in, numbers out.

Paper appendix "Verifier Scaling Details" (top-1 retrieval with a pool of 64), "Binary Classification
Performance" (precision / recall / F1 of ground truth vs random actions), "Ablation Over Number of Samples"
(RMSE of the verifier-selected action vs the number of candidates) and §3 (oracle NRMSE, best of k).

NRMSE convention: every action dimension is divided by its range (max - min over the real steps of a
reference dataset) before the root-mean-square is taken, so translation, rotation and gripper dimensions
weigh alike and a value of 1.0 means "off by the full range of that dimension". Ranges are floored at
`MIN_RANGE` so a constant dimension never divides by zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

MIN_RANGE = 1e-3  # floor on a dimension's range in NRMSE (constant dimensions)


def _np(x: Any, dtype: Any = np.float64) -> np.ndarray:
    """numpy view of an array or a (CPU, detached) torch tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def retrieval_pools(n: int, pool_size: int = 64, seed: int = 0, groups: Any = None) -> np.ndarray:
    """(n, pool_size) int64 window indices; column 0 is the window itself, the rest 63 other windows.

    Distractors are drawn without replacement from windows other than the query; with `groups` (n,) (e.g.
    episode ids) they are drawn from other groups only, so a neighbouring frame of the same episode, whose
    action is nearly identical, never counts as a wrong answer.
    """
    if pool_size < 2:
        raise ValueError(f"pool_size must be >= 2 (the ground truth plus distractors), got {pool_size}")
    if n < pool_size:
        raise ValueError(f"a pool of {pool_size} needs at least {pool_size} windows, got {n}; lower pool_size")
    rng = np.random.default_rng(seed)
    group = None if groups is None else _np(groups, np.int64)
    if group is not None and group.shape != (n,):
        raise ValueError(f"groups must have shape ({n},), got {group.shape}")
    pools = np.empty((n, pool_size), dtype=np.int64)
    everyone = np.arange(n)
    for i in range(n):
        others = everyone[group != group[i]] if group is not None else np.delete(everyone, i)
        if len(others) < pool_size - 1:
            raise ValueError(
                f"window {i} has only {len(others)} candidate distractors outside its group; "
                f"need {pool_size - 1} (use more held-out episodes or a smaller pool)"
            )
        pools[i, 0] = i
        pools[i, 1:] = rng.choice(others, size=pool_size - 1, replace=False)
    return pools


def top1_retrieval(scores: Any, target: int = 0) -> float:
    """Fraction of rows (B, P) whose ground-truth column `target` scores strictly above every other column.

    Ties count as misses, so a verifier that scores everything alike gets 0, not 1.
    """
    s = _np(scores)
    if s.ndim != 2 or s.shape[1] < 2:
        raise ValueError(f"scores must be (B, P) with P >= 2, got shape {s.shape}")
    gt = s[:, target]
    rest = np.delete(s, target, axis=1)
    return float(np.mean(gt > rest.max(axis=1)))


def precision_recall_f1(pos_scores: Any, neg_scores: Any, threshold: float) -> tuple[float, float, float]:
    """Binary classification at `threshold`: positives (ground-truth actions) should score >= threshold."""
    pos, neg = _np(pos_scores).ravel(), _np(neg_scores).ravel()
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError("precision/recall need at least one positive and one negative score")
    tp = float(np.sum(pos >= threshold))
    fp = float(np.sum(neg >= threshold))
    fn = float(len(pos) - tp)
    precision = tp / (tp + fp) if tp + fp > 0 else 0.0
    recall = tp / (tp + fn)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def choose_threshold(pos_scores: Any, neg_scores: Any) -> float:
    """The threshold maximising F1 on (validation) scores; fixed afterwards for the test split."""
    pos, neg = _np(pos_scores).ravel(), _np(neg_scores).ravel()
    candidates = np.unique(np.concatenate([pos, neg]))
    if len(candidates) == 0:
        raise ValueError("choose_threshold needs at least one score")
    best_t, best_f1 = float(candidates[0]), -1.0
    for t in candidates:
        f1 = precision_recall_f1(pos, neg, float(t))[2]
        if f1 > best_f1:
            best_t, best_f1 = float(t), f1
    return best_t


def action_range(actions: Any, mask: Any = None) -> np.ndarray:
    """(A,) per-dimension range (max - min) of (..., A) actions over the steps where `mask` (...) is True."""
    a = _np(actions)
    flat = a.reshape(-1, a.shape[-1])
    if mask is not None:
        flat = flat[_np(mask, bool).reshape(-1)]
    if len(flat) == 0:
        raise ValueError("action_range needs at least one valid step")
    return np.maximum(flat.max(0) - flat.min(0), MIN_RANGE)


def _masked_sq_error(pred: np.ndarray, target: np.ndarray, mask: Any) -> tuple[np.ndarray, np.ndarray]:
    """Squared error summed over (T, A) and the count of real entries, per leading index."""
    if pred.shape[-2:] != target.shape[-2:]:
        raise ValueError(f"pred (..., T, A) {pred.shape} and target {target.shape} disagree on (T, A)")
    sq = (pred - target) ** 2
    if mask is None:
        m = np.ones(sq.shape[:-1], dtype=bool)
    else:
        m = np.broadcast_to(_np(mask, bool), sq.shape[:-1])
    sq = sq * m[..., None]
    count = m.sum(-1) * sq.shape[-1]
    return sq.sum((-2, -1)), np.maximum(count, 1)


def rmse(pred: Any, target: Any, mask: Any = None) -> float:
    """Root-mean-square error over every real step of (B, T, A) chunks (mask (B, T), True = real)."""
    sq, count = _masked_sq_error(_np(pred), _np(target), mask)
    return float(np.sqrt(sq.sum() / count.sum()))


def nrmse_per_sample(pred: Any, target: Any, scale: Any, mask: Any = None) -> np.ndarray:
    """(...,) NRMSE of each (..., T, A) chunk against target, dimensions divided by `scale` (A,) (their range)."""
    s = np.maximum(_np(scale), MIN_RANGE)
    sq, count = _masked_sq_error(_np(pred) / s, _np(target) / s, mask)
    return np.sqrt(sq / count)


def nrmse(pred: Any, target: Any, scale: Any, mask: Any = None) -> float:
    """Mean per-sample NRMSE of (B, T, A) chunks; see the module docstring for the normalisation."""
    return float(nrmse_per_sample(pred, target, scale, mask).mean())


def oracle_error_curve(candidates: Any, target: Any, scale: Any, ks: Sequence[int], mask: Any = None) -> np.ndarray:
    """Mean best-of-k NRMSE for each k in `ks` (paper §3, oracle action error).

    candidates (B, N, T, A) in the order they were generated (the first k are the ones k candidates buy),
    target (B, T, A), mask (B, T). Returns (len(ks),).
    """
    c, t = _np(candidates), _np(target)
    if c.ndim != 4 or t.ndim != 3 or c.shape[0] != t.shape[0]:
        raise ValueError(f"candidates must be (B, N, T, A) and target (B, T, A), got {c.shape} and {t.shape}")
    m = None if mask is None else _np(mask, bool)[:, None, :]
    err = nrmse_per_sample(c, t[:, None], scale, m)  # (B, N)
    best = np.minimum.accumulate(err, axis=1)
    out = []
    for k in ks:
        if not 1 <= k <= c.shape[1]:
            raise ValueError(f"k={k} is outside 1..{c.shape[1]} (the number of candidates generated)")
        out.append(best[:, k - 1].mean())
    return np.asarray(out)


def selected_rmse(
    scores: Any, candidates: Any, target: Any, ns: Sequence[int] = (1, 2, 4, 16), mask: Any = None
) -> dict[int, float]:
    """RMSE of the verifier's pick among the first n candidates, for each n (appendix, "# Actions" table).

    scores (B, N), candidates (B, N, T, A), target (B, T, A), mask (B, T). n = 1 is the greedy baseline.
    """
    s, c, t = _np(scores), _np(candidates), _np(target)
    if s.shape != c.shape[:2]:
        raise ValueError(f"scores {s.shape} must be (B, N) matching candidates {c.shape[:2]}")
    out: dict[int, float] = {}
    rows = np.arange(len(s))
    for n in ns:
        if not 1 <= n <= s.shape[1]:
            raise ValueError(f"n={n} is outside 1..{s.shape[1]} (the number of candidates scored)")
        pick = s[:, :n].argmax(1)
        out[int(n)] = rmse(c[rows, pick], t, mask)
    return out
