"""Selection rules and `VerifiedPolicy`'s wiring on one hand-built (K, M) score grid (paper §3.3, Alg. 2).

GRID is built so that every plausible rule picks a different cell, and the expected (k, j) are worked out by
hand below, not by calling the rules under test:

    row means S_k: 0.4000, 0.2750, 0.6125  -> CoVer's k* = 2 (row 1 holds the single best score, 0.95)
    hierarchical   (k* = argmax mean, j* = argmax in row)  -> (2, 1)
    flat           (best of all K*M)                       -> (1, 2)
    j* = 0         (no action-level argmax)                -> (2, 0)
    row max        (rank rephrases by their best sample)   -> (1, 2)
    first row only                                         -> (0, 0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from cover.inference.selection import rephrase_scores, select_flat, select_hierarchical, select_softmax
from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.rephrase.boot import FixedRephrases
from cover.types import ActionSpec

GRID = torch.tensor(
    [
        [0.70, 0.20, 0.30, 0.40],
        [0.00, 0.10, 0.95, 0.05],
        [0.50, 0.80, 0.60, 0.55],
    ],
    dtype=torch.float64,
)
K, M = GRID.shape
HIERARCHICAL, FLAT = (2, 1), (1, 2)
REPHRASES = ["put the carrot on the plate", "place the carrot on the dish", "move carrot to plate"]


# -- the pure rules ------------------------------------------------------------------------------------------
def test_hierarchical_flat_and_softmax_pick_their_own_cells():
    assert select_hierarchical(GRID) == HIERARCHICAL
    assert select_flat(GRID) == FLAT
    torch.testing.assert_close(rephrase_scores(GRID), torch.tensor([0.4, 0.275, 0.6125], dtype=torch.float64))
    gen = torch.Generator().manual_seed(0)
    # temperature -> 0 makes the softmax greedy over the row MEANS: the hierarchical cell, never row 1's 0.95
    assert {select_softmax(GRID, 1e-3, gen) for _ in range(50)} == {HIERARCHICAL}


def test_softmax_samples_rephrases_by_their_mean_score():
    # row means are T*ln(1), T*ln(2), T*ln(4): softmax probabilities 1/7, 2/7, 4/7 (by hand); the row maxima run
    # the other way (0.9 > 0.37 > 0.15), so ranking by the best sample would pick row 0 almost always
    t = 0.1
    m1, m2 = t * np.log(2.0), t * np.log(4.0)
    grid = torch.tensor([[0.9, -0.9], [m1 - 0.3, m1 + 0.3], [m2 - 0.01, m2 + 0.01]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(3)
    picks = [select_softmax(grid, t, gen) for _ in range(3000)]
    freq = np.bincount([k for k, _ in picks], minlength=3) / len(picks)
    np.testing.assert_allclose(freq, [1 / 7, 2 / 7, 4 / 7], atol=0.04)
    assert {j for k, j in picks if k == 0} == {0} and {j for k, j in picks if k > 0} == {1}


# -- the same grid through VerifiedPolicy ------------------------------------------------------------------
class GridPolicy:
    """Candidate i of a batch is a chunk filled with the number i, so a chunk names its (k, j) = divmod(i, M)."""

    action_dim = 2
    chunk_size = 3

    def __init__(self) -> None:
        self.batches: list[list[str]] = []

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        self.batches.append(list(instructions))
        n = len(instructions)
        return torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, 3, 2).clone()

    def reset(self) -> None:
        pass


@dataclass(frozen=True)
class _Cfg:
    actions: ActionSpec


class GridVerifier:
    """Scores candidate i as GRID.flatten()[i], read back from the chunk's value."""

    def __init__(self) -> None:
        self.config = _Cfg(ActionSpec(dim=2, history=2, chunk=3))

    def cache_texts(self, texts):
        pass

    def encode_context(self, images, instructions):
        return torch.zeros(1, 2)

    def encode_actions(self, histories, chunks, history_mask, chunk_mask=None):
        ids = chunks[:, 0, 0]
        return torch.stack([ids, torch.zeros_like(ids)], -1)  # (N, 2)

    def score(self, context, actions):
        ids = actions[..., 0].round().long()  # (1, N)
        return GRID.float().reshape(-1)[ids] + 0 * context[..., :1]


def _step(mode: str, **cfg) -> tuple[dict, GridPolicy]:
    policy = GridPolicy()
    config = VerifyConfig(mode=mode, num_rephrases=K, num_samples=M, **cfg)  # type: ignore[arg-type]
    agent = VerifiedPolicy(policy, GridVerifier(), config, rephrase_source=FixedRephrases(REPHRASES[1:]))
    agent.reset()
    rng = np.random.default_rng(0)
    out = agent.infer(
        {
            "observation/image": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
            "observation/state": np.zeros(4, np.float32),
            "prompt": REPHRASES[0],
        }
    )
    agent.close()
    return out, policy


@pytest.mark.parametrize(
    ("mode", "cfg", "cell"),
    [
        ("cover", {}, HIERARCHICAL),
        ("flat", {}, FLAT),
        ("softmax", {"temperature": 1e-3}, HIERARCHICAL),
        ("gated", {"gate_threshold": 0.8}, HIERARCHICAL),  # s_11 = 0.70 < 0.8: full search
        ("gated", {"gate_threshold": 0.6}, (0, 0)),  # s_11 = 0.70 >= 0.6: keep the first candidate
    ],
)
def test_each_mode_executes_the_chunk_of_its_cell(mode, cfg, cell):
    out, policy = _step(mode, **cfg)
    k, j = cell
    assert (out["k"], out["j"]) == cell
    assert out["rephrase"] == REPHRASES[k]
    np.testing.assert_array_equal(out["actions"], np.full((3, 2), k * M + j, np.float32))  # that cell's chunk
    assert out["score"] == pytest.approx(float(GRID[k, j]))
    assert policy.batches == [[r for r in REPHRASES for _ in range(M)]]
    if mode == "gated" and cell == (0, 0):
        assert np.isnan(out["scores"]).sum() == K * M - 1
    else:
        np.testing.assert_allclose(out["scores"], GRID.numpy(), rtol=0, atol=1e-6)
