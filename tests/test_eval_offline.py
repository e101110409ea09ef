import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cover.data.windows import WindowDataset
from cover.eval.offline import OfflineConfig, evaluate_offline


def _data(n_eps=24, per=10, seed=0):
    rng = np.random.default_rng(seed)
    n = n_eps * per
    images = np.zeros((n, 4, 4, 3), np.uint8)
    images[:, 0, 0, 0] = np.arange(n) % 256
    images[:, 0, 0, 1] = np.arange(n) // 256
    chunks = rng.normal(size=(n, 4, 7)).astype(np.float32)
    return WindowDataset(
        images=images,
        states=np.zeros((n, 3), np.float32),
        histories=np.zeros((n, 6, 7), np.float32),
        history_mask=np.zeros((n, 6), bool),
        chunks=chunks,
        chunk_mask=np.ones((n, 4), bool),
        task_index=np.zeros(n, np.int64),
        episode=np.repeat(np.arange(n_eps), per),
        timestep=np.tile(np.arange(per), n_eps),
        tasks=["put the carrot on the plate"],
    )


class _OracleVerifier:
    """Knows each window's true chunk from its image: a perfect verifier (noise=0) or a blurred one."""

    def __init__(self, chunks, noise=0.0, seed=0):
        self.chunks = torch.from_numpy(chunks).flatten(1)
        self.noise, self.g = noise, torch.Generator().manual_seed(seed)

    def _idx(self, images):
        return images[:, 0, 0, 0].long() + 256 * images[:, 0, 0, 1].long()

    def encode_context(self, images, instructions):
        c = self.chunks[self._idx(images)]
        return F.normalize(c + self.noise * torch.randn(c.shape, generator=self.g), dim=-1)

    def encode_actions(self, histories, chunks, history_mask, chunk_mask):
        return F.normalize(chunks.flatten(1), dim=-1)

    def score(self, context, actions):
        return torch.einsum("bd,bnd->bn", context, actions)


class _RandomVerifier(_OracleVerifier):
    def encode_context(self, images, instructions):
        return F.normalize(torch.randn((len(images), 28), generator=self.g), dim=-1)


class _NoisyPolicy:
    action_dim, chunk_size = 7, 4

    def __init__(self, chunks):
        self.chunks = torch.from_numpy(chunks)

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        idx = images[:, 0, 0, 0].long() + 256 * images[:, 0, 0, 1].long()
        return self.chunks[idx] + 0.5 * torch.randn(self.chunks[idx].shape, generator=generator)

    def reset(self):
        pass


def test_offline_perfect_vs_random_verifier():
    data = _data()
    cfg = OfflineConfig(max_queries=240, max_policy_queries=40)
    good = evaluate_offline(_OracleVerifier(data.chunks), data, cfg, policy=_NoisyPolicy(data.chunks))
    assert good["top1_retrieval"] == 1.0
    assert good["binary"]["f1"] > 0.95
    sel = good["candidates"]["selected"]
    assert sel[16] < sel[4] < sel[1]  # more candidates, a better pick (perfect verifier)
    assert good["candidates"]["oracle"][16] <= sel[16] + 1e-9
    bad = evaluate_offline(_RandomVerifier(data.chunks), data, cfg)
    assert bad["top1_retrieval"] < 0.08  # chance is 1/64
    assert bad["binary"]["f1"] < 0.8
    mid = evaluate_offline(_OracleVerifier(data.chunks, noise=0.25), data, cfg)
    assert bad["top1_retrieval"] < mid["top1_retrieval"] <= 1.0


def test_offline_rejects_single_episode():
    data = _data(n_eps=1, per=70)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        evaluate_offline(_OracleVerifier(data.chunks), data, OfflineConfig())


def test_gap_closure_by_hand():
    from cover.eval.offline import gap_closure

    assert gap_closure(0.2, 0.15, 0.1) == pytest.approx(0.5)
    assert gap_closure(0.2, 0.1, 0.1) == pytest.approx(1.0)
    assert gap_closure(0.2, 0.25, 0.1) == pytest.approx(-0.5)
    assert np.isnan(gap_closure(0.1, 0.1, 0.1))


def test_perfect_verifier_closes_the_gap_and_wins_same_scene_pools():
    from cover.training.negatives import NegativesConfig

    data = _data()
    cfg = OfflineConfig(max_queries=240, max_policy_queries=40)
    policy = _NoisyPolicy(data.chunks)
    same = NegativesConfig(time_shift=3, policy=2)
    good = evaluate_offline(_OracleVerifier(data.chunks), data, cfg, policy=policy, same_scene=same)
    # the oracle verifier scores by cosine to the true chunk, the RMSE oracle by distance: close, not identical
    assert good["candidates"]["gap_closure"][16] > 0.6
    assert good["same_scene"]["top1"] == 1.0 and good["same_scene"]["mean_pool"] > 3
    assert set(good["same_scene"]["pairwise"]) == {"time_shift", "policy"}
    bad = evaluate_offline(_RandomVerifier(data.chunks), data, cfg, policy=policy, same_scene=same)
    assert abs(bad["candidates"]["gap_closure"][16]) < 0.35
    # a random verifier beats 5 same-scene negatives about 1 time in 6
    assert bad["same_scene"]["top1"] < 0.4


class _DirectionVerifier:
    """Actions embed as the direction of their summed Δ (2-D); the context is the direction the instruction names
    ("a" → +x, "b" → +y), or always +x when `reads` is False (a verifier blind to the instruction). Records the
    history masks it was given."""

    def __init__(self, reads: bool):
        self.reads, self.history_masks = reads, []

    def encode_context(self, images, instructions):
        if not self.reads:
            return torch.tensor([[1.0, 0.0]]).repeat(len(instructions), 1)
        return torch.tensor([[1.0, 0.0] if "a" in s.split() else [0.0, 1.0] for s in instructions])

    def encode_actions(self, hist, chunks, hmask, cmask):
        self.history_masks.append(hmask.clone())
        return F.normalize(chunks.sum(1), dim=-1)

    def score(self, context, actions):
        return (context[:, None, :] * actions).sum(-1)


def test_instruction_following_is_one_for_a_verifier_that_reads_the_instruction_and_one_half_for_a_blind_one():
    """Hand case: true chunks head +x (object a), counterfactual 0 heads +y (object b), except window 2, whose
    counterfactual heads -y (under "b" the true chunk still wins), and window 3, whose counterfactual is missing;
    windows 0, 1 are episode 0 and windows 2, 3 episode 1; named = "put a on plate", swapped = "put b on plate"."""
    from cover.eval.offline import instruction_following

    n, t = 4, 3
    chunks = np.zeros((n, t, 2), np.float32)
    chunks[..., 0] = 0.01
    cf = np.zeros((n, 2, t, 2), np.float32)
    cf[:, 0, :, 1] = 0.01
    cf[:, 1, :, 0] = -0.01
    cf[2, 0, :, 1] = -0.01
    data = WindowDataset(
        images=np.zeros((n, 4, 4, 3), np.uint8), states=np.zeros((n, 3), np.float32),
        histories=np.ones((n, 2, 2), np.float32), history_mask=np.ones((n, 2), bool),
        chunks=chunks, chunk_mask=np.ones((n, t), bool), task_index=np.zeros(n, np.int64),
        episode=np.array([0, 0, 1, 1]), timestep=np.zeros(n, np.int64), tasks=["put a on plate"],
        counterfactuals=cf, counterfactual_mask=np.array([[1, 1], [1, 1], [1, 1], [0, 1]], bool),
    )  # fmt: skip
    named, swapped = ["put a on plate"] * n, ["put b on plate"] * n
    reader = _DirectionVerifier(reads=True)
    got = instruction_following(reader, data, named, swapped)
    # margins s(true) - s(cf): windows 0, 1 +1 under "a", -1 under "b"; window 2 +1 under both
    assert got == {"windows": 3, "named": 1.0, "swapped": pytest.approx(2 / 3), "following": pytest.approx(5 / 6),
                   "per_episode": {"episode": [0, 1], "following": [1.0, 0.5]},
                   "prior": pytest.approx(1 / 3), "sensitivity": pytest.approx(4 / 3)}
    blind = _DirectionVerifier(reads=False)  # +1 under either: it prefers the true chunk, the words move nothing
    assert instruction_following(blind, data, named, swapped) == {"windows": 3, "named": 1.0, "swapped": 0.0,
                                                                  "following": 0.5,
                                                                  "per_episode": {"episode": [0, 1], "following": [0.5, 0.5]},
                                                                  "prior": pytest.approx(1.0), "sensitivity": 0.0}
    # a verifier that reads the words backwards ("a" -> +y): sensitivity below 0
    backwards = _DirectionVerifier(reads=True)
    got = instruction_following(backwards, data, swapped, named)
    assert got["sensitivity"] == pytest.approx(-4 / 3) and got["prior"] == pytest.approx(1 / 3)
    assert all(m.all() for m in blind.history_masks)
    blind.history_masks.clear()
    instruction_following(blind, data, named, swapped, history=False)
    assert blind.history_masks and not any(m.any() for m in blind.history_masks)
    # counterfactual 1 heads -x: under "a" the true chunk wins, under "b" neither direction is named (a tie: a miss)
    assert instruction_following(reader, data, named, swapped, counterfactual=1)["swapped"] == 0.0
    with pytest.raises(ValueError, match="one instruction per window"):
        instruction_following(reader, data, named[:2], swapped)
    with pytest.raises(ValueError, match="scene-labels"):
        instruction_following(reader, _data(2, 2), ["x"] * 4, ["y"] * 4)
