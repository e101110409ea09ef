import numpy as np
import pytest
import torch

from cover import metrics as M
from cover.eval.scaling import ScalingConfig, fit_power_law, generate_candidates, policy_calls


def test_top1_retrieval_hand_computed_and_ties_miss():
    scores = np.array([[0.9, 0.1, 0.2], [0.1, 0.5, 0.0], [0.3, 0.3, 0.1], [0.8, 0.7, 0.79]])
    # row 0 hit, row 1 miss, row 2 tie -> miss, row 3 hit
    assert M.top1_retrieval(scores) == pytest.approx(0.5)
    assert M.top1_retrieval(torch.tensor(scores), target=1) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="P >= 2"):
        M.top1_retrieval(np.zeros((3, 1)))


def test_retrieval_pools_exclude_self_and_group():
    groups = np.repeat(np.arange(20), 5)  # 20 episodes x 5 frames
    pools = M.retrieval_pools(100, 64, seed=3, groups=groups)
    assert pools.shape == (100, 64)
    assert (pools[:, 0] == np.arange(100)).all()
    for i in range(100):
        assert len(set(pools[i])) == 64
        assert not np.any(groups[pools[i, 1:]] == groups[i])
    assert (M.retrieval_pools(100, 64, seed=3, groups=groups) == pools).all()  # seeded
    with pytest.raises(ValueError, match="at least 64 windows"):
        M.retrieval_pools(10, 64)


def test_prf_and_threshold_hand_computed():
    pos = np.array([0.9, 0.8, 0.4])
    neg = np.array([0.85, 0.3, 0.2, 0.1])
    p, r, f1 = M.precision_recall_f1(pos, neg, 0.5)
    assert (p, r) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert f1 == pytest.approx(2 / 3)
    t = M.choose_threshold(pos, neg)
    # threshold 0.4 keeps all 3 positives and one negative: P=3/4, R=1, F1=6/7 (the best)
    assert t == pytest.approx(0.4)
    assert M.precision_recall_f1(pos, neg, t)[2] == pytest.approx(6 / 7)


def test_rmse_nrmse_masked():
    pred = np.zeros((1, 2, 2))
    target = np.array([[[1.0, 2.0], [100.0, 100.0]]])
    mask = np.array([[True, False]])
    assert M.rmse(pred, target, mask) == pytest.approx(np.sqrt((1 + 4) / 2))
    # divide dim 0 by 1, dim 1 by 4: errors 1 and 0.5
    assert M.nrmse(pred, target, np.array([1.0, 4.0]), mask) == pytest.approx(np.sqrt((1 + 0.25) / 2))
    rng = M.action_range(np.array([[[0.0, 5.0], [2.0, 5.0]]]))
    assert rng == pytest.approx([2.0, M.MIN_RANGE])


def test_oracle_curve_is_best_of_k_prefix():
    target = np.zeros((1, 1, 1))
    cands = np.array([3.0, 1.0, 2.0, 0.5]).reshape(1, 4, 1, 1)
    curve = M.oracle_error_curve(cands, target, np.ones(1), ks=(1, 2, 3, 4))
    assert curve == pytest.approx([3.0, 1.0, 1.0, 0.5])


def test_selected_rmse_uses_verifier_pick_among_first_n():
    target = np.zeros((2, 1, 1))
    cands = np.array([[5.0, 1.0, 0.0], [2.0, 4.0, 0.0]]).reshape(2, 3, 1, 1)
    scores = np.array([[0.0, 1.0, 0.5], [0.0, 0.1, 0.9]])
    out = M.selected_rmse(scores, cands, target, ns=(1, 2, 3))
    assert out[1] == pytest.approx(np.sqrt((25 + 4) / 2))
    assert out[2] == pytest.approx(np.sqrt((1 + 16) / 2))
    assert out[3] == pytest.approx(np.sqrt((1 + 0) / 2))


def test_fit_power_law_recovers_exponent():
    k = np.array([1, 2, 4, 8, 16, 32])
    rng = np.random.default_rng(0)
    e = 0.4 * k**-0.23 * np.exp(rng.normal(0, 0.005, len(k)))
    a, b = fit_power_law(k, e)
    assert b == pytest.approx(-0.23, abs=0.01)
    assert a == pytest.approx(0.4, rel=0.03)
    with pytest.raises(ValueError, match="positive"):
        fit_power_law([1, 2], [0.1, 0.0])


class _TinyPolicy:
    """Action = instruction-dependent offset + noise, so rephrases move the mean."""

    action_dim, chunk_size = 2, 3

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        b = len(instructions)
        if noise is None:
            noise = torch.randn((b, 3, 2), generator=generator)
        offs = torch.tensor([[float(len(s) % 5)] for s in instructions]).view(b, 1, 1)
        return offs + 0.1 * noise

    def reset(self):
        pass


def test_generate_candidates_shapes_and_order():
    cfg = ScalingConfig(num_tuples=2, ks=(1, 2, 4), hybrid_fanout=2)
    img = torch.zeros((2, 8, 8, 3), dtype=torch.uint8)
    st = torch.zeros((2, 3))
    gen = torch.Generator().manual_seed(0)
    ins = ["a", "bb"]
    reps = [["ccc", "dddd"], ["e", "ff"]]
    for s in ("repeated", "gaussian", "rephrase", "hybrid"):
        c = generate_candidates(_TinyPolicy(), img, st, ins, reps, s, 4, cfg, gen)
        assert c.shape == (2, 4, 3, 2)
    hyb = generate_candidates(_TinyPolicy(), img, st, ins, reps, "hybrid", 4, cfg, gen)
    # rephrase-major: first two candidates of tuple 0 come from "ccc" (offset 3), next two from "dddd" (4)
    assert hyb[0, :2].mean().item() == pytest.approx(3.0, abs=0.3)
    assert hyb[0, 2:].mean().item() == pytest.approx(4.0, abs=0.3)
    assert policy_calls("gaussian", 16, cfg) == cfg.gaussian_fit
    assert policy_calls("hybrid", 16, cfg) == 16
