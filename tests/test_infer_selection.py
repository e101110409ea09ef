"""Selection rules on hand-made (K, M) score grids (paper §3.3, Alg. 2)."""

from __future__ import annotations

import pytest
import torch

from cover.inference.selection import (
    agreement_scores,
    gated,
    reference_rmse,
    rephrase_scores,
    select_accumulated,
    select_committed,
    select_flat,
    select_hierarchical,
    select_margin,
    select_softmax,
)


def test_hierarchical_picks_best_mean_row_not_best_single_score():
    # Row 1 holds the single best score (0.99) but row 0 has the best mean: CoVer picks row 0.
    scores = torch.tensor([[0.8, 0.7, 0.9], [0.99, 0.0, 0.1]])
    assert select_hierarchical(scores) == (0, 2)
    assert select_flat(scores) == (1, 0)
    assert torch.allclose(rephrase_scores(scores), torch.tensor([0.8, 0.3633333], dtype=torch.float64))


def test_ties_break_towards_lowest_index():
    scores = torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.1, 0.9]])
    assert select_hierarchical(scores) == (0, 0)
    assert select_flat(scores) == (2, 1)
    assert select_flat(torch.full((3, 4), 0.2)) == (0, 0)


def test_single_rephrase_and_single_sample():
    assert select_hierarchical(torch.tensor([[0.1, 0.3, 0.2]])) == (0, 1)  # K = 1
    assert select_hierarchical(torch.tensor([[0.1], [0.4], [0.2]])) == (1, 0)  # M = 1
    assert select_hierarchical(torch.tensor([[0.3]])) == (0, 0)
    assert select_flat(torch.tensor([[0.1], [0.4], [0.2]])) == (1, 0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_scores_raise_naming_the_cell(bad):
    scores = torch.tensor([[0.1, 0.2], [0.3, bad]])
    for rule in (select_hierarchical, select_flat):
        with pytest.raises(ValueError, match=r"non-finite.*\[\[1, 1\]\]"):
            rule(scores)
    with pytest.raises(ValueError, match="non-finite"):
        select_softmax(scores, 1.0)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(K, M\)"):
        select_hierarchical(torch.zeros(3))
    with pytest.raises(ValueError, match=r"\(K, M\)"):
        select_flat(torch.zeros(0, 2))


def test_gate_threshold_and_nan():
    assert gated(0.1, 0.1) and gated(0.5, 0.1)
    assert not gated(0.0999, 0.1)
    with pytest.raises(ValueError, match="finite"):
        gated(float("nan"), 0.1)


def test_softmax_low_temperature_is_greedy_and_high_temperature_explores():
    scores = torch.tensor([[0.2, 0.2], [0.5, 0.9], [0.1, 0.0]])
    gen = torch.Generator().manual_seed(0)
    assert all(select_softmax(scores, 1e-4, gen) == (1, 1) for _ in range(20))
    picks = [select_softmax(scores, 10.0, gen)[0] for _ in range(300)]
    counts = [picks.count(k) for k in range(3)]
    assert min(counts) > 50  # near-uniform over rephrases at high temperature
    # Within the sampled row the chunk is still the argmax.
    assert {select_softmax(scores, 10.0, gen) for _ in range(100)} <= {(0, 0), (1, 1), (2, 0)}
    with pytest.raises(ValueError, match="temperature"):
        select_softmax(scores, 0.0, gen)


def test_softmax_is_reproducible_with_a_seeded_generator():
    scores = torch.rand(5, 3, generator=torch.Generator().manual_seed(1))
    a = [select_softmax(scores, 0.5, torch.Generator().manual_seed(7)) for _ in range(3)]
    b = [select_softmax(scores, 0.5, torch.Generator().manual_seed(7)) for _ in range(3)]
    assert a == b


def test_accumulated_selection_keeps_the_rephrase_with_the_best_running_sum():
    first = torch.tensor([[0.9, 0.7], [0.5, 0.5]])  # S = (0.8, 0.5): row 0, like select_hierarchical
    k, j, totals = select_accumulated(first, None)
    assert (k, j) == select_hierarchical(first) == (0, 0)
    second = torch.tensor([[0.4, 0.6], [0.7, 0.9]])  # this decision alone prefers row 1 (0.8 vs 0.5) ...
    assert select_hierarchical(second) == (1, 1)
    k, j, totals = select_accumulated(second, totals)  # ... but the sums are (1.3, 1.3): the tie goes to row 0
    assert (k, j) == (0, 1) and torch.allclose(totals, torch.tensor([1.3, 1.3], dtype=torch.float64))
    k, j, totals = select_accumulated(torch.tensor([[0.1, 0.1], [0.3, 0.3]]), totals)  # sums (1.4, 1.6)
    assert (k, j) == (1, 0)
    with pytest.raises(ValueError, match="totals must be"):
        select_accumulated(second, torch.zeros(3))


def test_committed_selection_keeps_the_first_decisions_rephrase():
    first = torch.tensor([[0.2, 0.3], [0.6, 0.5], [0.1, 0.9]])  # means 0.25, 0.55, 0.5: row 1
    assert select_committed(first, None) == (1, 0) == select_hierarchical(first)
    later = torch.tensor([[0.9, 0.8], [0.1, 0.4], [0.3, 0.2]])  # Alg. 2 would take row 0 now ...
    assert select_committed(later, 1) == (1, 1)  # ... the committed row 1 keeps, with its own best sample
    with pytest.raises(ValueError, match="outside"):
        select_committed(later, 3)


def test_committed_selection_with_a_margin_leaves_the_instruction_only_when_clearly_better():
    # as in the margin test below: row 1 is 0.05 above row 0, 0.61 standard errors of the difference
    near = torch.tensor([[0.4, 0.5, 0.6], [0.45, 0.55, 0.65]])
    assert select_committed(near, None, margin=1.645) == (0, 2)  # kept the user's instruction ...
    assert select_committed(near, 0, margin=1.645) == (0, 2)  # ... and later decisions stay on row 0
    assert select_committed(near, None, margin=0.0) == (1, 2)  # margin 0: Alg. 2's first decision
    far = torch.tensor([[0.4, 0.5, 0.6], [0.9, 1.0, 1.1]])
    assert select_committed(far, None, margin=1.645) == (1, 2)


def test_margin_leaves_the_instruction_only_for_a_clearly_better_rephrase():
    # Row 1's mean beats row 0's by 0.05. Within-row deviations are (-0.1, 0, +0.1) in both rows, so the pooled
    # sigma = sqrt(4 * 0.01 / (2 * 2)) = 0.1 and the standard error of the difference is 0.1 * sqrt(2 / 3) = 0.0816.
    near = torch.tensor([[0.4, 0.5, 0.6], [0.45, 0.55, 0.65]])
    assert select_hierarchical(near) == (1, 2)  # Alg. 2 switches
    assert select_margin(near, 0.0) == (1, 2)
    assert select_margin(near, 0.6) == (1, 2)  # 0.05 > 0.6 * 0.0816 = 0.049
    assert select_margin(near, 0.62) == (0, 2)  # 0.05 < 0.62 * 0.0816 = 0.0506: keep the instruction
    assert select_margin(near, 1.645) == (0, 2)
    far = torch.tensor([[0.4, 0.5, 0.6], [0.9, 1.0, 1.1]])  # 0.5 above: 6.1 standard errors
    assert select_margin(far, 1.645) == (1, 2)
    assert select_margin(far, float("inf")) == (0, 2)  # inf: the instruction's own best sample
    # the winner is the best-mean row, not just any row past the margin: row 2 beats row 1 here
    three = torch.tensor([[0.4, 0.5, 0.6], [0.9, 1.0, 1.1], [1.4, 1.5, 1.6]])
    assert select_margin(three, 1.645) == (2, 2)
    assert select_margin(torch.tensor([[0.1], [0.9]]), 1.0) == (0, 0)  # M = 1: no spread, no switch
    assert select_margin(torch.tensor([[0.1], [0.9]]), 0.0) == (1, 0)
    with pytest.raises(ValueError, match="z must be >= 0"):
        select_margin(near, -1.0)


def test_reference_rmse_of_a_grad_tracking_or_bf16_tensor():
    # candidate 0 is off by 1 everywhere, candidate 1 by 2 on its first step only (of 2 common steps, 2 dims)
    ref = torch.zeros(2, 2)
    chunks = torch.zeros(2, 3, 2)
    chunks[0] += 1.0
    chunks[1, 0] = 2.0
    want = torch.tensor([1.0, 2.0**0.5], dtype=torch.float64)
    for c in (chunks.clone().requires_grad_(), chunks.bfloat16()):
        torch.testing.assert_close(reference_rmse(c, ref), want)


@pytest.mark.parametrize(
    ("chunks", "reference"),
    [((3, 2), (3, 2)), ((2, 3), (3, 2)), ((1, 3, 2), (3,)), ((1, 1, 3, 2), (3, 2)), ((1, 3, 2), (1, 3, 2))],
)
def test_reference_rmse_rejects_chunks_that_are_not_n_t_a(chunks, reference):
    with pytest.raises(ValueError, match="need chunks"):
        reference_rmse(torch.zeros(chunks), torch.zeros(reference))


def test_softmax_on_a_single_rephrase_takes_its_best_sample():
    g = torch.Generator().manual_seed(0)
    assert select_softmax(torch.tensor([[0.1, 0.7, 0.3]]), 1.0, generator=g) == (0, 1)


def test_agreement_scores_by_hand_pick_the_tightest_phrasing_and_its_medoid():
    """K = 2 phrasings x M = 3 one-number chunks: phrasing 0 at 0, 0.1, 1.0 (spread), phrasing 1 at 0.5, 0.6, 0.7.
    s_{k,j} = -(mean |difference| to the other two), computed here by hand."""
    chunks = torch.tensor([0.0, 0.1, 1.0, 0.5, 0.6, 0.7]).reshape(6, 1, 1)
    want = -torch.tensor([[(0.1 + 1.0) / 2, (0.1 + 0.9) / 2, (1.0 + 0.9) / 2],
                          [(0.1 + 0.2) / 2, (0.1 + 0.1) / 2, (0.2 + 0.1) / 2]], dtype=torch.float64)
    got = agreement_scores(chunks, 3)
    torch.testing.assert_close(got, want)
    assert select_hierarchical(got) == (1, 1)  # the tighter phrasing, its middle sample
    # RMSE over every step and dimension: a chunk of two steps, one dimension apart by 2 on one step
    two = torch.zeros(2, 2, 1)
    two[1, 0, 0] = 2.0
    torch.testing.assert_close(agreement_scores(two, 2), -torch.full((1, 2), 2.0 ** 0.5, dtype=torch.float64))
    assert not agreement_scores(torch.randn(4, 2, 3), 1).any()  # M = 1: no evidence
    with pytest.raises(ValueError, match="multiple of M = 3"):
        agreement_scores(torch.zeros(4, 2, 3), 3)
