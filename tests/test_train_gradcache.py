"""GradCache accumulation: the same parameter gradients as one full-batch step, dropout included."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from cover.loss import info_nce
from cover.training.gradcache import grad_cache_step
from cover.types import ActionSpec
from cover.verifier import VerifierConfig, VerifierHead

B, P, L, DI, DT = 12, 5, 4, 16, 8


def _head(dropout: float = 0.0) -> VerifierHead:
    torch.manual_seed(0)
    cfg = dataclasses.replace(VerifierConfig.preset("debug"), actions=ActionSpec(7, 3, 2), dropout=dropout)
    return VerifierHead(cfg, DI, DT)


def _batch():
    g = torch.Generator().manual_seed(1)
    return {
        "img": torch.randn(B, P, DI, generator=g),
        "img_mask": torch.ones(B, P, dtype=torch.bool),
        "txt": torch.randn(B, L, DT, generator=g),
        "txt_mask": torch.ones(B, L, dtype=torch.bool),
        "hist": torch.randn(B, 3, 7, generator=g),
        "chunk": torch.randn(B, 2, 7, generator=g),
        "ids": torch.arange(B) // 3,  # 3 rephrases per window
    }


def _embed(head, batch, rows):
    ctx = head.fuse(batch["img"][rows], batch["img_mask"][rows], batch["txt"][rows], batch["txt_mask"][rows])
    act = head.encode_actions(batch["hist"][rows], batch["chunk"][rows])
    return ctx, act


def _grads(head) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in head.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("micro", [1, 5, 12])
def test_grad_cache_equals_full_batch_gradients(micro):
    batch = _batch()

    def loss_fn(head):
        return lambda c, a: info_nce(c, a, head.logit_scale(), window_ids=batch["ids"])

    full = _head()
    ctx, act = _embed(full, batch, torch.arange(B))
    ref_loss = loss_fn(full)(ctx, act)
    ref_loss.backward()

    cached = _head()
    chunks = list(torch.arange(B).split(micro))
    loss, _, _ = grad_cache_step(lambda rows: _embed(cached, batch, rows), chunks, loss_fn(cached))
    assert loss.item() == pytest.approx(ref_loss.item(), rel=1e-6)
    ref, got = _grads(full), _grads(cached)
    assert set(ref) == set(got) and "log_logit_scale" in got  # the loss's own parameter is reached too
    for name in ref:
        torch.testing.assert_close(got[name], ref[name], rtol=1e-4, atol=1e-6, msg=name)


def test_grad_cache_replays_dropout_masks():
    batch = _batch()
    head = _head(dropout=0.5).train()
    seen: list[torch.Tensor] = []

    def embed(rows):
        ctx, act = _embed(head, batch, rows)
        seen.append(ctx.detach().clone())
        return ctx, act

    chunks = list(torch.arange(B).split(4))
    grad_cache_step(embed, chunks, lambda c, a: info_nce(c, a, head.logit_scale()))
    first, second = seen[:3], seen[3:]
    assert not torch.allclose(first[0], first[1][: len(first[0])])  # dropout is active
    for a, b in zip(first, second):
        torch.testing.assert_close(a, b)  # the grad pass saw the masks the no-grad pass saw
