"""Verifier head behaviour: shapes, normalisation, masks, action stats, freezing, validation, learnability."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cover.backbones import BackboneConfig
from cover.data.windows import ActionStats
from cover.types import ActionSpec
from cover.verifier import PRESETS, Verifier, VerifierConfig, VerifierHead, cosine_scores

SPEC = ActionSpec(dim=7, history=6, chunk=4)
TASKS = ["pick up the red can", "open the top drawer", "put the carrot in the pot"]


@pytest.fixture(scope="module")
def verifier() -> Verifier:
    torch.manual_seed(0)
    return Verifier(VerifierConfig.preset("debug", actions=SPEC)).eval()


def images(b: int, seed: int = 0, size: int = 48) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)


def actions(b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, SPEC.history, SPEC.dim, generator=g), torch.randn(
        b, SPEC.chunk, SPEC.dim, generator=g
    )


def test_embeddings_are_unit_norm_and_scores_are_cosines(verifier: Verifier) -> None:
    with torch.no_grad():
        f = verifier.encode_context(images(3), TASKS)
        h, c = actions(3 * 5)
        a = verifier.encode_actions(h, c).reshape(3, 5, -1)
        s = verifier.score(f, a)
    d = verifier.config.embed_dim
    assert f.shape == (3, d) and a.shape == (3, 5, d) and s.shape == (3, 5)
    torch.testing.assert_close(f.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(a.norm(dim=-1), torch.ones(3, 5))
    manual = torch.stack([F.cosine_similarity(f[i][None], a[i], dim=-1) for i in range(3)])
    torch.testing.assert_close(s, manual)
    torch.testing.assert_close(verifier.score(f[1], a[1]), manual[1])  # (D,) with (N, D)
    assert s.abs().max() <= 1.0 + 1e-5


def test_score_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="disagree on B or D"):
        cosine_scores(torch.randn(2, 8), torch.randn(3, 4, 8))
    with pytest.raises(ValueError, match=r"\(B, N, D\)"):
        cosine_scores(torch.randn(2, 8), torch.randn(2, 8))


def test_padded_steps_never_influence_the_action_embedding(verifier: Verifier) -> None:
    h, c = actions(4)
    hm = torch.ones(4, SPEC.history, dtype=torch.bool)
    cm = torch.ones(4, SPEC.chunk, dtype=torch.bool)
    hm[:, :3] = False  # start of an episode: first three history steps do not exist
    cm[:, 3:] = False  # end of an episode: the last chunk step does not exist
    h[~hm], c[~cm] = 0.0, 0.0
    with torch.no_grad():
        base = verifier.encode_actions(h, c, hm, cm)
        h2, c2 = h.clone(), c.clone()
        h2[~hm] = 50.0 * torch.randn(int((~hm).sum()), SPEC.dim)
        c2[~cm] = -30.0
        padded_changed = verifier.encode_actions(h2, c2, hm, cm)
        c3 = c.clone()
        c3[:, 0] += 1.0
        real_changed = verifier.encode_actions(h, c3, hm, cm)
        unmasked = verifier.encode_actions(h2, c2)  # same values, but the garbage now counts
    torch.testing.assert_close(padded_changed, base, atol=1e-5, rtol=1e-5)
    assert (real_changed - base).abs().max() > 1e-3
    assert (unmasked - base).abs().max() > 1e-3


def test_action_stats_normalise_inputs(verifier: Verifier) -> None:
    head = VerifierHead(verifier.config, verifier.backbone.image_dim, verifier.backbone.text_dim).eval()
    h, c = actions(3)
    mean = np.linspace(-1, 1, SPEC.dim).astype(np.float32)
    std = np.linspace(0.5, 2.0, SPEC.dim).astype(np.float32)
    with torch.no_grad():
        identity = head.encode_actions((h - torch.from_numpy(mean)) / torch.from_numpy(std), c * 0 + 0.5)
        head.set_action_stats(ActionStats(mean, std))
        stats = head.encode_actions(h, 0.5 * torch.from_numpy(std) + torch.from_numpy(mean) + 0 * c)
    torch.testing.assert_close(stats, identity, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(head.action_stats().std, std)
    with pytest.raises(ValueError, match="expects A=7"):
        head.set_action_stats(ActionStats(np.zeros(3, np.float32), np.ones(3, np.float32)))
    with pytest.raises(ValueError, match="std > 0"):
        head.set_action_stats(ActionStats(mean, np.zeros(SPEC.dim, np.float32)))


def test_text_cache_gives_identical_context(verifier: Verifier) -> None:
    verifier.text_cache.clear()
    imgs = images(3, seed=1)
    with torch.no_grad():
        fresh = verifier.encode_context(imgs, TASKS)
        assert len(verifier.text_cache) == 0  # lookups of unseen texts do not grow the cache
        verifier.cache_texts(TASKS[:2])
        cached = verifier.encode_context(imgs, TASKS)
        alone = verifier.encode_context(imgs[2:], TASKS[2:])  # batch composition does not matter
    assert len(verifier.text_cache) == 2 and TASKS[0] in verifier.text_cache
    torch.testing.assert_close(cached, fresh, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(alone[0], fresh[2], atol=1e-5, rtol=1e-5)
    verifier.text_cache.clear()


def test_instruction_changes_the_context(verifier: Verifier) -> None:
    imgs = images(1, seed=2).expand(2, -1, -1, -1)
    with torch.no_grad():
        f = verifier.encode_context(imgs.contiguous(), TASKS[:2])
    assert (f[0] - f[1]).abs().max() > 1e-3


def test_backbone_frozen_and_only_head_gets_gradients(verifier: Verifier) -> None:
    assert all(not p.requires_grad for p in verifier.backbone.parameters())
    assert all(p.requires_grad for p in verifier.head.parameters())
    assert {id(p) for p in verifier.trainable_parameters()} == {id(p) for p in verifier.head.parameters()}
    verifier.train()
    assert not verifier.backbone.text_tower.training and not verifier.backbone.image_tower.training
    try:
        h, c = actions(3)
        f, a = verifier(images(3), TASKS, h, c)
        (f @ a.T * verifier.logit_scale()).logsumexp(1).sum().backward()
        assert all(p.grad is None for p in verifier.backbone.parameters())
        assert (
            verifier.head.action_in.weight.grad is not None
            and verifier.head.image_proj[1].weight.grad is not None
        )
    finally:
        verifier.zero_grad(set_to_none=True)
        verifier.eval()


def test_end_to_end_mode_trains_the_image_tower() -> None:
    cfg = VerifierConfig.preset("debug", actions=SPEC)
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, train_image_encoder=True))
    v = Verifier(cfg)
    assert v.backbone.image_trainable and all(p.requires_grad for p in v.backbone.image_tower.parameters())
    assert all(not p.requires_grad for p in v.backbone.text_tower.parameters())
    assert len(v.trainable_parameters()) == len(list(v.head.parameters())) + len(
        list(v.backbone.image_tower.parameters())
    )
    v.encode_context(images(2), TASKS[:2]).sum().backward()
    assert all(p.grad is not None for p in v.backbone.image_tower.parameters())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"h": torch.randn(2, 6, 5)}, "expected A=7, got 5"),
        ({"c": torch.randn(2, 4, 8)}, "expected A=7, got 8"),
        ({"c": torch.randn(2, 3, 7)}, "T=4 steps, got 3"),
        ({"h": torch.randn(2, 7)}, r"\(B, C, A\)"),
        ({"c": torch.full((2, 4, 7), float("nan"))}, "NaN or Inf"),
        ({"h": torch.full((2, 6, 7), float("inf"))}, "NaN or Inf"),
        ({"c": torch.randn(3, 4, 7)}, "batch sizes differ"),
        ({"hm": torch.ones(2, 5, dtype=torch.bool)}, r"history_mask must be \(2, 6\)"),
        ({"c": torch.zeros(2, 4, 7, dtype=torch.long)}, "float tensor"),
    ],
)
def test_bad_actions_name_the_problem(verifier: Verifier, kwargs: dict, match: str) -> None:
    h, c = actions(2)
    with pytest.raises(ValueError, match=match):
        verifier.encode_actions(kwargs.get("h", h), kwargs.get("c", c), kwargs.get("hm"), None)


def test_bad_context_inputs_name_the_problem(verifier: Verifier) -> None:
    with pytest.raises(ValueError, match="empty or not a string"):
        verifier.encode_context(images(2), ["pick it", "   "])
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\) uint8"):
        verifier.encode_context(images(2).float(), TASKS[:2])
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\) uint8"):
        verifier.encode_context(images(2).permute(0, 3, 1, 2), TASKS[:2])
    with pytest.raises(ValueError, match="2 images but 3 instructions"):
        verifier.encode_context(images(2), TASKS)
    with pytest.raises(TypeError, match="list of strings"):
        verifier.encode_context(images(1), "pick it")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"image_tokens must be \(B, P, 32\)"):
        verifier.encode_context_features(
            torch.randn(2, 4, 9), torch.ones(2, 4), torch.randn(2, 3, 384), torch.ones(2, 3)
        )


def test_presets_and_config_round_trip() -> None:
    assert {"debug", "tiny", "small", "base", "clip-b16", "siglip2-b16", "siglip2-l16"} <= set(PRESETS)
    assert VerifierConfig.preset("siglip2-b16").backbone.model == "google/siglip2-base-patch16-224"
    assert VerifierConfig.preset("clip-b16").backbone == BackboneConfig(
        kind="hf", model="openai/clip-vit-base-patch16", max_text_tokens=77
    )
    sizes = [VerifierConfig.preset(n).width for n in ("tiny", "small", "base")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
    for cfg in PRESETS.values():
        assert VerifierConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown verifier preset 'huge'"):
        VerifierConfig.preset("huge")
    with pytest.raises(ValueError, match=r"unknown VerifierConfig fields \['widht'\]"):
        VerifierConfig.from_dict({"widht": 3})
    with pytest.raises(ValueError, match="divisible"):
        VerifierConfig(width=30, fusion_heads=4)


def test_logit_scale_starts_at_clip_value_and_is_clamped(verifier: Verifier) -> None:
    head = VerifierHead(verifier.config, verifier.backbone.image_dim, verifier.backbone.text_dim)
    assert abs(float(head.logit_scale().detach()) - 1 / 0.07) < 1e-3
    with torch.no_grad():
        head.log_logit_scale.fill_(10.0)
    assert float(head.logit_scale().detach()) == 100.0


def test_head_learns_instruction_dependent_actions(verifier: Verifier) -> None:
    """A few InfoNCE steps on frozen features: the matching chunk (x direction set by the word) must win."""
    torch.manual_seed(0)
    words = ["move left", "move right", "move forward", "move backward"]
    direction = torch.tensor([[-1.0, 0], [1, 0], [0, 1], [0, -1]])
    with torch.no_grad():
        tt, tm = verifier.backbone.encode_texts(words)
        it, im = verifier.backbone.encode_images(images(1, seed=3).expand(4, -1, -1, -1).contiguous())
    chunks = torch.zeros(4, SPEC.chunk, SPEC.dim)
    chunks[..., :2] = direction[:, None, :]
    hist = torch.zeros(4, SPEC.history, SPEC.dim)
    head = VerifierHead(verifier.config, verifier.backbone.image_dim, verifier.backbone.text_dim)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    for _ in range(40):
        f = head.fuse(it, im, tt, tm)
        a = head.encode_actions(
            hist + 0.05 * torch.randn_like(hist), chunks + 0.05 * torch.randn_like(chunks)
        )
        logits = head.logit_scale() * f @ a.T
        target = torch.arange(4)
        loss = (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)) / 2
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        s = cosine_scores(
            head.fuse(it, im, tt, tm), head.encode_actions(hist, chunks)[None].expand(4, -1, -1)
        )
    assert (s.argmax(1) == torch.arange(4)).all(), s


@pytest.mark.slow
def test_head_learns_image_dependent_actions() -> None:
    """Same instruction, the block on the left or the right: the chunk moving toward it must win."""
    torch.manual_seed(0)
    v = Verifier(VerifierConfig.preset("tiny", actions=SPEC)).eval()
    scenes = torch.full((2, 64, 64, 3), 40, dtype=torch.uint8)
    scenes[0, 24:40, 4:20] = torch.tensor([220, 30, 30], dtype=torch.uint8)  # block on the left
    scenes[1, 24:40, 44:60] = torch.tensor([220, 30, 30], dtype=torch.uint8)  # block on the right
    with torch.no_grad():
        it, im = v.backbone.encode_images(scenes)
        tt, tm = v.backbone.encode_texts(["move toward the red block"] * 2)
    candidates = torch.zeros(2, SPEC.chunk, SPEC.dim)
    candidates[0, :, 0], candidates[1, :, 0] = -1.0, 1.0
    hist = torch.zeros(2, SPEC.history, SPEC.dim)
    head = VerifierHead(v.config, v.backbone.image_dim, v.backbone.text_dim)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3)
    for _ in range(150):
        f = head.fuse(it, im, tt, tm)
        a = head.encode_actions(hist, candidates + 0.05 * torch.randn_like(candidates))
        loss = F.cross_entropy(head.logit_scale() * f @ a.T, torch.arange(2))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        s = cosine_scores(
            head.fuse(it, im, tt, tm), head.encode_actions(hist, candidates)[None].expand(2, -1, -1)
        )
    assert (
        (s.argmax(1) == torch.arange(2)).all() and (s[0, 0] - s[0, 1]) > 0.05 and (s[1, 1] - s[1, 0]) > 0.05
    ), s


def test_attention_matches_torch_multihead_attention_from_the_same_seed() -> None:
    """`Attention` replaces nn.MultiheadAttention: same initial weights from one seed, same parameter names (old
    checkpoints load), same outputs with a key-padding mask, for cross- and self-attention."""
    from cover.verifier import Attention

    torch.manual_seed(3)
    reference = torch.nn.MultiheadAttention(32, 4, batch_first=True)
    torch.manual_seed(3)
    ours = Attention(32, 4, dropout=0.0)
    ref_state, our_state = reference.state_dict(), ours.state_dict()
    assert sorted(ref_state) == sorted(our_state)
    assert all(torch.equal(ref_state[k], our_state[k]) for k in ref_state)
    g = torch.Generator().manual_seed(0)
    q, kv = torch.randn(5, 7, 32, generator=g), torch.randn(5, 11, 32, generator=g)
    pad = torch.zeros(5, 11, dtype=torch.bool)
    pad[1, 6:], pad[4, 1:] = True, True  # row 4 keeps one key
    cross, _ = reference(q, kv, kv, key_padding_mask=pad, need_weights=False)
    torch.testing.assert_close(ours(q, kv, pad), cross, rtol=1e-5, atol=1e-5)
    self_pad = pad[:, :7]
    own, _ = reference(q, q, q, key_padding_mask=self_pad, need_weights=False)
    torch.testing.assert_close(ours(q, q, self_pad), own, rtol=1e-5, atol=1e-5)
    moved = kv.clone()
    moved[1, 6:] += 100.0  # padded keys never reach the output
    torch.testing.assert_close(ours(q, moved, pad), ours(q, kv, pad))


def encoder_and_reference() -> tuple[torch.nn.Module, torch.nn.Module]:
    """(our `Encoder`, nn.TransformerEncoder) of width 32, 4 heads, 2 pre-norm GELU layers, built from one seed."""
    from cover.verifier import Encoder

    torch.manual_seed(5)
    layer = torch.nn.TransformerEncoderLayer(
        32, 4, 128, 0.0, activation="gelu", batch_first=True, norm_first=True
    )
    reference = torch.nn.TransformerEncoder(layer, 2, norm=torch.nn.LayerNorm(32), enable_nested_tensor=False)
    torch.manual_seed(5)
    ours = Encoder(32, 4, 128, 0.0, layers=2)
    return ours, reference


def test_action_encoder_matches_torch_transformer_encoder_from_the_same_seed() -> None:
    """`Encoder` replaces nn.TransformerEncoder(pre-norm, GELU): same weights and names from one seed, same
    outputs under a padding mask."""
    ours, reference = encoder_and_reference()
    ref_state, our_state = reference.state_dict(), ours.state_dict()
    assert sorted(ref_state) == sorted(our_state)
    assert all(torch.equal(ref_state[k], our_state[k]) for k in ref_state)
    x = torch.randn(6, 9, 32, generator=torch.Generator().manual_seed(1))
    pad = torch.zeros(6, 9, dtype=torch.bool)
    pad[2, 5:] = True
    reference.train(), ours.train()  # the training path (no fast path), dropout 0
    torch.testing.assert_close(ours(x, src_key_padding_mask=pad), reference(x, src_key_padding_mask=pad),
                               rtol=1e-5, atol=1e-5)  # fmt: skip


def test_encoder_keep_computes_the_leading_positions_of_the_full_stack() -> None:
    """`keep` (the inference readout: the CLS position alone in the last layer) gives the leading rows of
    nn.TransformerEncoder's output from the same weights, padding included; the other positions never matter."""
    from cover.verifier import Encoder

    ours, reference = encoder_and_reference()
    reference.train(), ours.train()  # dropout 0: the reference's plain path
    x = torch.randn(6, 9, 32, generator=torch.Generator().manual_seed(2))
    pad = torch.zeros(6, 9, dtype=torch.bool)
    pad[2, 5:], pad[4, 1:] = True, True
    full = reference(x, src_key_padding_mask=pad)
    for keep in (1, 3):
        got = ours(x, src_key_padding_mask=pad, keep=keep)
        assert got.shape == (6, keep, 32)
        torch.testing.assert_close(got, full[:, :keep], rtol=1e-5, atol=1e-5)
    one = Encoder(32, 4, 128, 0.0, layers=1).train()
    torch.testing.assert_close(one(x, pad, keep=1), one(x, pad)[:, :1], rtol=1e-5, atol=1e-5)


def test_inference_action_embedding_equals_the_training_path(verifier: Verifier) -> None:
    """At inference the action encoder's last layer computes the CLS position alone; with dropout 0 the
    training path (every position) gives the same embeddings, padding and all."""
    g = torch.Generator().manual_seed(3)
    spec = verifier.config.actions
    h, c = (
        torch.randn(5, spec.history, spec.dim, generator=g),
        torch.randn(5, spec.chunk, spec.dim, generator=g),
    )
    hmask = torch.ones(5, spec.history, dtype=torch.bool)
    hmask[1, :3] = False
    head = verifier.head
    with torch.no_grad():
        head.eval()
        fast = verifier.encode_actions(h, c, hmask)
        head.train()
        dropouts = [m for m in head.modules() if isinstance(m, torch.nn.Dropout)]
        assert all(m.p == 0.0 for m in dropouts), "the fixture's verifier must have dropout 0 for this check"
        full = verifier.encode_actions(h, c, hmask)
        head.eval()
    torch.testing.assert_close(fast, full, rtol=1e-5, atol=1e-5)
    assert not torch.equal(fast[0], fast[1])  # the padded row is a different candidate, not a broadcast
