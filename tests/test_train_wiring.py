"""The trainer's wiring (paper Alg. 1): the loss gets the window ids, cached and online features fuse alike, and the
held-out number of an ensemble is the ensemble's.

Expectations are independent of the code under test: a naive masked InfoNCE written out below, features straight
from the towers, and hand-designed embeddings whose retrieval accuracy is known exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from cover.data.augment import rephrase_pairs
from cover.data.features import FeatureCacheConfig, feature_cache
from cover.data.synthetic import rephrase_bank
from cover.training import trainer
from cover.training.config import TrainConfig
from cover.training.inputs import ActionTensors, ContextSource
from cover.training.trainer import PairSampler, train_verifier
from cover.training.validate import heldout_top1
from cover.verifier import VerifierHead
from tiny_backbone import TinyBackbone, tiny_backbones

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(tmp_path, **overrides) -> TrainConfig:
    base = dict(
        steps=2, batch_size=16, micro_batch_size=4, interrupt_at=0, checkpoint_every=0, tensorboard=False,
        cache=FeatureCacheConfig(root=str(tmp_path / "cache")), device="cpu",
    )  # fmt: skip
    base.update(overrides)
    return TrainConfig.preset("debug", **base)


def _naive_masked_info_nce(ctx: torch.Tensor, act: torch.Tensor, scale: float, windows: np.ndarray) -> float:
    """Alg. 1 lines 11-14 row by row; another pair of the same window is neither positive nor negative."""
    total = 0.0
    for i in range(len(ctx)):
        keep = [j for j in range(len(ctx)) if j == i or windows[j] != windows[i]]
        for a, b in ((ctx, act), (act, ctx)):
            logits = [scale * float(a[i] @ b[j]) for j in keep]
            total += 0.5 * (math.log(sum(math.exp(x) for x in logits)) - scale * float(a[i] @ b[i]))
    return total / len(ctx)


def test_the_loss_receives_the_window_ids_of_its_batch(tmp_path, tiny_split, monkeypatch):
    train, _ = tiny_split
    bank = rephrase_bank()
    seen: list[dict] = []
    real = trainer.info_nce

    def spy(context, actions, logit_scale, *args, **kwargs):
        ids = kwargs.get("window_ids")
        seen.append(
            {
                "ids": None if ids is None else ids.clone(),
                "ctx": context.detach().clone(),
                "act": actions.detach().clone(),
                "scale": float(torch.as_tensor(logit_scale).detach()),
            }
        )
        return real(context, actions, logit_scale, *args, **kwargs)

    monkeypatch.setattr(trainer, "info_nce", spy)
    losses: list[float] = []
    cfg = _cfg(tmp_path)
    with tiny_backbones():
        train_verifier(
            cfg, train, None, bank, tmp_path / "run", on_step=lambda info: losses.append(info.loss)
        )
    assert len(seen) == cfg.steps
    # which windows the step's pairs came from, recomputed from the sampler's contract: (seed, step) -> batch
    pairs = rephrase_pairs(train, bank, cfg.max_rephrases)
    sampler = PairSampler(len(pairs), cfg.batch_size, cfg.seed)
    for step, record in enumerate(seen):
        windows = pairs.window[sampler.batch(step)]
        assert len(np.unique(windows)) < len(windows), "the batch must hold two rephrases of one window"
        assert record["ids"] is not None, "the trainer dropped window_ids: the false-negative mask is off"
        assert record["ids"].tolist() == windows.tolist()
        expected = _naive_masked_info_nce(record["ctx"], record["act"], record["scale"], windows)
        assert losses[step] == pytest.approx(expected, rel=1e-5)
        unmasked = _naive_masked_info_nce(
            record["ctx"], record["act"], record["scale"], np.arange(len(windows))
        )
        assert abs(unmasked - expected) > 1e-4  # the mask changes the number


def test_cached_and_online_context_fuse_to_the_same_embedding(tmp_path, tiny_split):
    train, _ = tiny_split
    cfg = _cfg(tmp_path).verifier
    backbone = TinyBackbone(cfg.backbone).freeze()
    bank = rephrase_bank()
    texts = sorted({t for template in train.tasks for t in [template, *bank[template]]}, key=len)
    cache = feature_cache(
        backbone, train.images, texts, FeatureCacheConfig(root=str(tmp_path / "cache"), dtype="float32")
    )
    cached = ContextSource(train, torch.device("cpu"), None, cache)
    online = ContextSource(train, torch.device("cpu"), backbone, None)
    rows = np.array([0, 5, 17, 40, 41])
    batch_texts = [
        texts[0],
        texts[-1],
        texts[len(texts) // 2],
        texts[1],
        texts[-2],
    ]  # short and long: padding
    lengths = backbone.encode_texts(batch_texts)[1].sum(1)
    assert lengths.min() < lengths.max()
    torch.manual_seed(0)
    head = VerifierHead(cfg, backbone.image_dim, backbone.text_dim).eval()
    with torch.no_grad():
        a, b = cached.context(rows, batch_texts), online.context(rows, batch_texts)
        assert torch.equal(a[3].sum(1), lengths) and torch.equal(b[3].sum(1), lengths)  # real tokens only
        torch.testing.assert_close(head.fuse(*a), head.fuse(*b), rtol=1e-5, atol=1e-5)


class RowHead(nn.Module):
    """A verifier head with hand-set embeddings: context e_{f(i)}, action e_{g(i)} for window i (row id in the input)."""

    def __init__(self, n: int, context_of, action_of) -> None:
        super().__init__()
        self.n, self.context_of, self.action_of = n, context_of, action_of

    def _onehot(self, index: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(index.long(), 2 * self.n).float()

    def fuse(self, image_tokens, image_mask, text_tokens, text_mask):
        return self._onehot(self.context_of(image_tokens[:, 0, 0]))

    def encode_actions(self, histories, chunks, history_mask=None, chunk_mask=None):
        return self._onehot(self.action_of(histories[:, 0, 0]))


class RowSource:
    """ContextSource stand-in whose image tokens carry the window's row id."""

    def __init__(self, data) -> None:
        self.data = data

    def context(self, rows, texts):
        ids = torch.as_tensor(rows, dtype=torch.float32)[:, None, None]
        ones = torch.ones(len(rows), 1, dtype=torch.bool)
        return ids, ones, ids, ones


def test_heldout_retrieval_of_an_ensemble_uses_every_member(tiny_split):
    _, val = tiny_split
    n = len(val)
    histories = torch.zeros(n, 1, 1)
    histories[:, 0, 0] = torch.arange(n, dtype=torch.float32)
    actions = ActionTensors(
        histories,
        torch.ones(n, 1, dtype=torch.bool),
        torch.zeros(n, 1, 1),
        torch.ones(n, 1, dtype=torch.bool),
    )
    # member 0 alone never ranks its own window first (own cosine 0, ties count as misses); members 1 and 2 do.
    # Their average: own cosine (0 + 2*2) / 5 = 0.8 against at most 1/5 for any distractor -> top-1 exactly 1.
    wrong = RowHead(n, lambda i: i, lambda i: (i + 1) % n)
    right = [RowHead(n, lambda i: n + i, lambda i: n + i) for _ in range(2)]
    assert heldout_top1([wrong], RowSource(val), actions, pool=8)[0] == 0.0
    assert heldout_top1(right[:1], RowSource(val), actions, pool=8)[0] == 1.0
    assert heldout_top1([wrong, *right], RowSource(val), actions, pool=8) == (1.0, 8)


def test_the_final_validation_of_an_ensemble_scores_all_members(tmp_path, tiny_split, monkeypatch):
    train, val = tiny_split
    calls: list[tuple[int, float]] = []
    real = trainer.heldout_top1

    def spy(heads, *args, **kwargs):
        out = real(heads, *args, **kwargs)
        calls.append((len(heads), out[0]))
        return out

    monkeypatch.setattr(trainer, "heldout_top1", spy)
    with tiny_backbones():
        result = train_verifier(_cfg(tmp_path, steps=1, ensemble=3), train, val, None, tmp_path / "ens")
    assert [size for size, _ in calls] == [1, 1, 1, 3]  # each member at its end, then the saved ensemble
    assert result.val_top1 == calls[-1][1]
