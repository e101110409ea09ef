"""Selection rules over a (K, M) grid of verifier scores (paper §3.3, Alg. 2 steps 3-4).

Row k holds the scores s_{k,j} of the M action chunks sampled under rephrase l'_k, all scored against the
user's original instruction l'. Every rule returns (k, j) indices into that grid. Ties break towards the
lowest index, so row 0 (the user's own instruction) wins a tie and results are reproducible.
"""

from __future__ import annotations

import numpy as np
import torch


def _as_grid(scores: torch.Tensor) -> torch.Tensor:
    """Validate a (K, M) score grid and return it as float64 (exact ties stay exact)."""
    grid = torch.as_tensor(scores).detach().to("cpu", torch.float64)
    if grid.ndim != 2 or grid.shape[0] < 1 or grid.shape[1] < 1:
        raise ValueError(f"scores must be a non-empty (K, M) grid, got shape {tuple(grid.shape)}")
    if not torch.isfinite(grid).all():
        bad = (~torch.isfinite(grid)).nonzero().tolist()
        raise ValueError(
            f"scores contain non-finite values at (k, j) {bad[:5]}; the verifier produced NaN/inf "
            "(check its inputs: all-masked history/chunk or non-finite actions)"
        )
    return grid


def _first_argmax(values: torch.Tensor) -> int:
    """Index of the first maximum of a 1-D tensor (explicit, not relying on backend tie order)."""
    return int((values == values.max()).nonzero()[0, 0])


def rephrase_scores(scores: torch.Tensor) -> torch.Tensor:
    """S_k = (1/M) sum_j s_{k,j}: (K, M) -> (K,). Paper §3.3, Alg. 2 line "Select rephrase"."""
    return _as_grid(scores).mean(dim=1)


def select_hierarchical(scores: torch.Tensor) -> tuple[int, int]:
    """CoVer's rule: k* = argmax_k S_k, then j* = argmax_j s_{k*,j}. scores (K, M) -> (k*, j*)."""
    grid = _as_grid(scores)
    k = _first_argmax(grid.mean(dim=1))
    return k, _first_argmax(grid[k])


def select_accumulated(scores: torch.Tensor, totals: torch.Tensor | None) -> tuple[int, int, torch.Tensor]:
    """Hierarchical selection with the rephrase evidence of the episode so far: totals_k += S_k, k* = argmax_k
    totals_k, then j* = argmax_j s_{k*,j}. scores (K, M), totals (K,) or None at the episode's first decision ->
    (k*, j*, new totals). A rephrase's fit is a property of (instruction, scene), so summing S_k over decisions
    averages out the per-decision sampling noise that makes Alg. 2's k* change from chunk to chunk; at the first
    decision it is exactly `select_hierarchical`."""
    grid = _as_grid(scores)
    step = grid.mean(dim=1)
    if totals is not None and tuple(totals.shape) != (grid.shape[0],):
        raise ValueError(f"totals must be ({grid.shape[0]},) for a ({grid.shape[0]}, M) grid, got {tuple(totals.shape)}")
    new = step if totals is None else totals.to(torch.float64) + step
    k = _first_argmax(new)
    return k, _first_argmax(grid[k]), new


def select_committed(scores: torch.Tensor, committed: int | None, margin: float = 0.0) -> tuple[int, int]:
    """Hierarchical selection whose rephrase is chosen once per episode: at the first decision (`committed` None)
    exactly `select_hierarchical` (with `margin` > 0, `select_margin`: the user's instruction unless a rephrase is
    clearly better); afterwards k* = `committed` and j* = argmax_j s_{k*,j}. scores (K, M) -> (k*, j*). The first
    decision is the only one whose action history is empty, as in most of the verifier's
    training windows at an episode's start; later ones carry the policy's own history, on which the verifier
    ranks by how smoothly a chunk continues it (docs/results.md, "The action history")."""
    grid = _as_grid(scores)
    if committed is None:
        return select_margin(grid, margin) if margin > 0 else select_hierarchical(grid)
    if not 0 <= committed < grid.shape[0]:
        raise ValueError(f"committed rephrase {committed} is outside the ({grid.shape[0]}, M) grid")
    return committed, _first_argmax(grid[committed])


def select_margin(scores: torch.Tensor, z: float) -> tuple[int, int]:
    """Hierarchical selection that keeps the user's own instruction (row 0) unless a rephrase is clearly better.

    k* = argmax_k S_k is taken only when S_{k*} - S_0 > z * sigma * sqrt(2 / M), sigma the pooled within-row
    standard deviation of the scores (the standard error of a difference of two M-sample means); otherwise
    k* = 0. Then j* = argmax_j s_{k*,j}. scores (K, M) -> (k*, j*).

    Alg. 2 treats every rephrase alike, so under a noisy verifier k* changes from chunk to chunk and leaves a
    phrasing the policy follows well for one whose higher mean is within the M samples' noise. z = 0 is
    `select_hierarchical` (up to exact ties); z = inf keeps row 0 and verifies its M samples only. With M = 1
    the spread is unknown, and any z > 0 keeps row 0."""
    if not z >= 0:
        raise ValueError(f"z must be >= 0 (0 = Alg. 2, inf = never leave the instruction), got {z!r}")
    grid = _as_grid(scores)
    means = grid.mean(dim=1)
    k = _first_argmax(means)
    if k != 0 and z > 0:
        kk, m = grid.shape
        if m < 2:
            k = 0
        else:
            sigma = float(((grid - means[:, None]).pow(2).sum() / (kk * (m - 1))).sqrt())
            if not float(means[k] - means[0]) > z * sigma * (2.0 / m) ** 0.5:
                k = 0
    return k, _first_argmax(grid[k])


def select_flat(scores: torch.Tensor) -> tuple[int, int]:
    """Best-of-N over all K*M candidates, ignoring which rephrase produced them. (K, M) -> (k, j)."""
    grid = _as_grid(scores)
    flat = _first_argmax(grid.reshape(-1))
    return flat // grid.shape[1], flat % grid.shape[1]


def gated(score_first: float, tau: float) -> bool:
    """True when the first candidate (user's instruction, first sample) is trusted as is: s_{1,1} >= tau.

    The reference evaluation scores candidate (1, 1) alone first and runs the full search only when it
    scores below tau, so confident steps skip verification of the other K*M - 1 candidates.
    """
    score = float(score_first)
    if score != score or tau != tau:  # NaN compares unequal to itself
        raise ValueError(f"gated() needs finite numbers, got score_first={score_first!r}, tau={tau!r}")
    return score >= tau


def select_softmax(
    scores: torch.Tensor, temperature: float, generator: torch.Generator | None = None
) -> tuple[int, int]:
    """Sample k ~ softmax(S_k / temperature), then j = argmax_j s_{k,j}. (K, M) -> (k, j).

    A stochastic relaxation of `select_hierarchical` (temperature -> 0 recovers it) that keeps exploring
    rephrases whose mean score is close to the best one.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature!r} (use select_hierarchical for greedy)")
    grid = _as_grid(scores)
    probs = torch.softmax(grid.mean(dim=1) / temperature, dim=0)
    k = int(torch.multinomial(probs.float(), 1, generator=generator)[0])
    return k, _first_argmax(grid[k])


def _tensor(x: object) -> torch.Tensor:
    """A tensor view of x; numpy arrays with negative strides (e.g. a[::-1]) are copied first, torch refuses them."""
    return torch.as_tensor(np.ascontiguousarray(x) if isinstance(x, np.ndarray) else x)


def reference_rmse(chunks: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """RMSE of each candidate to a reference chunk over their common steps: (N, T, A), (T', A) -> (N,) float64.

    The diagnostic oracle's distance (privileged: the reference is the scripted expert's chunk from the
    simulator state); candidates are compared over the first min(T, T') steps, every action dimension alike.
    """
    cand = _tensor(chunks).detach().to("cpu", torch.float64)
    ref = _tensor(reference).detach().to("cpu", torch.float64)
    if cand.ndim != 3 or ref.ndim != 2 or cand.shape[2] != ref.shape[1] or cand.shape[0] < 1:
        raise ValueError(f"need chunks (N, T, A) and a reference (T', A) with the same A, got {tuple(cand.shape)} and {tuple(ref.shape)}")
    if not torch.isfinite(ref).all():
        raise ValueError("the reference chunk contains NaN or inf")
    t = min(cand.shape[1], ref.shape[0])
    return (cand[:, :t] - ref[None, :t]).pow(2).mean(dim=(1, 2)).sqrt()


def agreement_scores(chunks: torch.Tensor, samples: int) -> torch.Tensor:
    """The policy's own agreement, a verifier-free score: (K·M, T, A) candidates, K phrasings × M samples in
    rows k·M + j -> (K, M) float64, s_{k,j} = −(mean RMSE of sample j to the other samples of phrasing k).

    With `select_hierarchical` this is self-consistency: k* is the phrasing whose samples agree most (the
    smallest mean pairwise RMSE), j* its medoid. Pass the chunks in the units the distance should weigh alike
    (the flow policy's normalised units); M = 1 gives all zeros (no evidence, k* = 0)."""
    cand = _tensor(chunks).detach().to("cpu", torch.float64)
    if cand.ndim != 3 or samples < 1 or cand.shape[0] % samples or cand.shape[0] < 1:
        raise ValueError(f"need chunks (K·M, T, A) with K·M a multiple of M = {samples}, got {tuple(cand.shape)}")
    grid = cand.reshape(cand.shape[0] // samples, samples, -1)  # (K, M, T·A)
    rmse = (grid[:, :, None] - grid[:, None, :]).pow(2).mean(-1).sqrt()  # (K, M, M), zero diagonal
    return -rmse.sum(-1) / max(samples - 1, 1)
