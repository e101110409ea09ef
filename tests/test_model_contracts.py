"""Verifier, ensemble and loss contracts at their edges: dtypes, devices, masks, error classes, checkpoints, presets."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from cover.backbones import BackboneConfig
from cover.ensemble import VerifierEnsemble, load_verifier, score_embedding
from cover.loss import _GatherWithGrad, chunk_distance, info_nce, same_scene_ranking, sigmoid_loss
from cover.types import ActionSpec
from cover.verifier import (
    PRESETS,
    CheckpointError,
    CrossAttentionBlock,
    TextFeatureCache,
    Verifier,
    VerifierConfig,
    VerifierHead,
    _embedded,
    _paper,
    cosine_scores,
    masked_mean,
)
from tiny_backbone import TinyBackbone, tiny_backbones

SPEC = ActionSpec(dim=3, history=2, chunk=3)  # C != T, so a history mask can never pass for a chunk mask
CFG = VerifierConfig.preset("debug", actions=SPEC)


@pytest.fixture(scope="module")
def backbone() -> TinyBackbone:
    return TinyBackbone(CFG.backbone).freeze()


def _heads(backbone: TinyBackbone, n: int) -> list[VerifierHead]:
    out = []
    for seed in range(n):
        torch.manual_seed(seed)
        out.append(VerifierHead(CFG, backbone.image_dim, backbone.text_dim).eval())
    return out


def _model(kind: str, backbone: TinyBackbone, members: int = 2) -> Verifier | VerifierEnsemble:
    if kind == "verifier":
        return Verifier(CFG, backbone=backbone, head=_heads(backbone, 1)[0])
    return VerifierEnsemble(backbone, _heads(backbone, members), CFG)


def _actions(b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Histories, chunks and masks with padding in both (first history step, last chunk step of some rows)."""
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(b, SPEC.history, SPEC.dim, generator=g)
    c = torch.randn(b, SPEC.chunk, SPEC.dim, generator=g)
    hm = torch.ones(b, SPEC.history, dtype=torch.bool)
    cm = torch.ones(b, SPEC.chunk, dtype=torch.bool)
    hm[0, 0] = False
    cm[1:, -1] = False
    return h, c, hm, cm


def _rewrite_digest(path: Path) -> None:
    """Record the weights file's current sha256 in config.json (hashlib, not the code under test)."""
    meta = json.loads((path / "config.json").read_text())
    meta["sha256"] = {
        "model.safetensors": hashlib.sha256((path / "model.safetensors").read_bytes()).hexdigest()
    }
    (path / "config.json").write_text(json.dumps(meta))


# ----------------------------------------------------------------------------------------------------------------
# loss
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("positive", "extras"),
    [
        ((2, 4, 3), (1, 5, 4, 3)),  # batch 1 vs 2: would broadcast silently
        ((2, 4, 3), (3, 5, 4, 3)),  # batch 3 vs 2
        ((2, 3), (2, 5, 3)),  # (B, N, A) extras against (B, A): batch and trailing dims agree, ndim does not
        ((2, 4, 3), (2, 5, 4, 2)),  # action dim
        ((2, 4, 3), (2, 5, 3, 3)),  # chunk length
    ],
)
def test_chunk_distance_rejects_every_shape_mismatch_with_value_error(positive, extras) -> None:
    mask = torch.ones(positive[:2], dtype=torch.bool)
    with pytest.raises(ValueError, match=r"extras must be \(B, N, T, A\)"):
        chunk_distance(torch.zeros(positive), torch.zeros(extras), mask)


def test_losses_build_their_targets_on_the_embeddings_device_not_the_default_one() -> None:
    """A default device other than the inputs' (as after torch.set_default_device("cuda")) changes nothing."""
    g = torch.Generator().manual_seed(0)
    ctx = F.normalize(torch.randn(4, 5, generator=g), dim=-1)
    act = F.normalize(torch.randn(4, 5, generator=g), dim=-1)
    extra = F.normalize(torch.randn(4, 2, 5, generator=g), dim=-1)
    ids = torch.tensor([0, 0, 1, 2])
    calls = [
        lambda: info_nce(ctx, act, 5.0),
        lambda: info_nce(ctx, act, 5.0, window_ids=ids, extra_actions=extra),
        lambda: sigmoid_loss(ctx, act, 5.0, -1.0, window_ids=ids),
    ]
    expected = [call() for call in calls]
    # any tensor made without the inputs' device lands on "meta" and cannot mix with them
    with torch.device("meta"):
        got = [call() for call in calls]
    for loss, want in zip(got, expected):
        assert loss.device.type == "cpu"
        torch.testing.assert_close(loss, want, rtol=0, atol=0)


@pytest.fixture
def one_process_group(tmp_path: Path):
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        yield
    finally:
        dist.destroy_process_group()


def test_gather_with_grad_is_the_identity_in_a_one_process_group(one_process_group) -> None:
    x = torch.arange(6.0).reshape(3, 2).requires_grad_()
    y = _GatherWithGrad.apply(x)
    assert y.shape == (3, 2)
    torch.testing.assert_close(y.detach(), x.detach(), rtol=0, atol=0)
    upstream = torch.tensor([[1.0, -2.0], [3.0, 0.5], [-1.0, 4.0]])
    y.backward(upstream)
    torch.testing.assert_close(x.grad, upstream, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("rank", "gathered", "grad"),
    [  # rank-major gather; backward: this rank's slice of the gradient summed over both ranks
        (0, [[1.0, 2], [3, 4], [10, 11], [12, 13]], [[1.0, 101], [202, 302]]),
        (1, [[10.0, 11], [12, 13], [1, 2], [3, 4]], [[403.0, 503], [604, 704]]),
    ],
)
def test_gather_with_grad_on_each_rank_of_two_gathers_rank_major_and_returns_its_gradient_slice(
    monkeypatch, rank, gathered, grad
) -> None:
    """Rank `rank` of 2, with the peer's collectives simulated (hand-computed answers)."""
    peer_x = torch.tensor([[10.0, 11.0], [12.0, 13.0]])
    peer_grad = torch.arange(8.0).reshape(4, 2) * 100  # what the peer's loss sends to every gathered row

    def all_gather(parts, x):
        parts[rank].copy_(x)
        parts[1 - rank].copy_(peer_x)

    monkeypatch.setattr(dist, "get_world_size", lambda *a, **k: 2)
    monkeypatch.setattr(dist, "get_rank", lambda *a, **k: rank)
    monkeypatch.setattr(dist, "all_gather", all_gather)
    monkeypatch.setattr(dist, "all_reduce", lambda g, *a, **k: g.add_(peer_grad))
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    y = _GatherWithGrad.apply(x)
    torch.testing.assert_close(y.detach(), torch.tensor(gathered), rtol=0, atol=0)
    y.backward(torch.tensor([[1.0, 1], [2, 2], [3, 3], [4, 4]]))
    assert x.grad.shape == (2, 2)
    torch.testing.assert_close(x.grad, torch.tensor(grad), rtol=0, atol=0)


# ----------------------------------------------------------------------------------------------------------------
# verifier: helpers, config, presets
# ----------------------------------------------------------------------------------------------------------------
def test_masked_mean_of_hand_made_rows() -> None:
    x = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]]).repeat(3, 1, 1)
    mask = torch.tensor([[False, True, False], [True, False, True], [False, False, False]])
    expected = torch.tensor([[3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])  # one token; mean of two; nothing -> zeros
    torch.testing.assert_close(masked_mean(x, mask), expected, rtol=0, atol=0)


def test_cosine_scores_accept_actions_of_another_dtype_and_answer_in_the_contexts() -> None:
    g = torch.Generator().manual_seed(0)
    ctx = torch.randn(2, 4, generator=g)
    act = torch.randn(2, 3, 4, generator=g, dtype=torch.float64)
    ref = torch.stack([F.cosine_similarity(ctx[i].double()[None], act[i], dim=-1) for i in range(2)])
    for actions in (act, act.to(torch.bfloat16)):
        s = cosine_scores(ctx, actions)
        assert s.dtype == torch.float32
        torch.testing.assert_close(
            s, ref.float(), rtol=0, atol=1e-2 if actions.dtype == torch.bfloat16 else 1e-6
        )
    assert cosine_scores(ctx[0], act[0]).dtype == torch.float32


@pytest.mark.parametrize("dropout", [-0.1, 1.0, 1.5])
def test_config_rejects_dropout_outside_zero_one(dropout: float) -> None:
    with pytest.raises(ValueError, match=r"dropout must be in \[0, 1\)"):
        VerifierConfig(dropout=dropout)


def test_config_accepts_dropout_just_below_one() -> None:
    assert VerifierConfig(dropout=0.999).dropout == 0.999


def test_paper_presets_have_the_appendix_head_sizes() -> None:
    # (hf model, text tokens, width = embed_dim, fusion layers, action layers, heads of both attentions)
    table = {
        "clip-b16": ("openai/clip-vit-base-patch16", 77, 384, 1, 2, 6),
        "siglip2-b16": ("google/siglip2-base-patch16-224", 64, 384, 1, 2, 6),
        "siglip2-l16": ("google/siglip2-large-patch16-256", 64, 512, 1, 2, 8),
    }
    for name, (model, tokens, width, fusion, action, heads) in table.items():
        cfg = VerifierConfig.preset(name)
        assert cfg.backbone == BackboneConfig(kind="hf", model=model, max_text_tokens=tokens), name
        got = (
            cfg.width,
            cfg.embed_dim,
            cfg.fusion_layers,
            cfg.action_layers,
            cfg.fusion_heads,
            cfg.action_heads,
        )
        assert got == (width, width, fusion, action, heads, heads), name


def test_every_preset_uses_one_head_count_for_both_attentions() -> None:
    assert (PRESETS["debug"].fusion_heads, PRESETS["debug"].action_heads) == (2, 2)
    for name, cfg in PRESETS.items():
        assert cfg.action_heads == cfg.fusion_heads and cfg.embed_dim == cfg.width, name


# ----------------------------------------------------------------------------------------------------------------
# verifier: head
# ----------------------------------------------------------------------------------------------------------------
def test_fusion_block_applies_dropout_in_its_mlp_in_training_mode() -> None:
    torch.manual_seed(0)
    block = CrossAttentionBlock(8, 2, dropout=0.5)
    with torch.no_grad():  # no value path: the attention output is its bias whatever attention dropout does
        block.attn.in_proj_weight[16:] = 0.0
        block.attn.in_proj_bias[16:] = 0.0
    q, p = torch.randn(2, 3, 8), torch.randn(2, 4, 8)
    pad = torch.zeros(2, 4, dtype=torch.bool)
    with torch.no_grad():
        block.train()
        torch.manual_seed(1)
        first = block(q, p, pad)
        torch.manual_seed(2)
        second = block(q, p, pad)
        block.eval()
        assert torch.equal(block(q, p, pad), block(q, p, pad))
    assert (first - second).abs().max() > 1e-3


def _naive_encode_actions(head: VerifierHead, h, c, hm, cm) -> torch.Tensor:
    """Pre-norm GELU transformer over [CLS, history, chunk] written out from the head's own weights."""
    w, n_heads = head.config.width, head.config.action_heads
    steps = (torch.cat([h, c], 1).float() - head.action_mean) / head.action_std
    x = F.linear(steps, head.action_in.weight, head.action_in.bias)
    segment = torch.tensor([0] * SPEC.history + [1] * SPEC.chunk)
    x = x + head.action_pos + head.action_segment.weight[segment]
    x = torch.cat([head.action_cls.expand(len(x), -1, -1), x], 1)
    valid = torch.cat([torch.ones(len(x), 1, dtype=torch.bool), hm, cm], 1)
    b, length, dh = x.shape[0], x.shape[1], w // n_heads

    def split(t: torch.Tensor) -> torch.Tensor:
        return t.reshape(b, length, n_heads, dh).transpose(1, 2)

    for layer in head.action_encoder.layers:
        y = F.layer_norm(x, (w,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
        q, k, v = F.linear(y, layer.self_attn.in_proj_weight, layer.self_attn.in_proj_bias).chunk(3, dim=-1)
        logits = split(q) @ split(k).transpose(-1, -2) / math.sqrt(dh)
        attn = logits.masked_fill(~valid[:, None, None, :], float("-inf")).softmax(-1) @ split(v)
        attn = attn.transpose(1, 2).reshape(b, length, w)
        x = x + F.linear(attn, layer.self_attn.out_proj.weight, layer.self_attn.out_proj.bias)
        y = F.layer_norm(x, (w,), layer.norm2.weight, layer.norm2.bias, layer.norm2.eps)
        x = x + layer.linear2(F.gelu(layer.linear1(y)))
    x = head.action_encoder.norm(x)
    return F.normalize(head.action_out(x[:, 0]), dim=-1)


def test_action_encoder_is_a_pre_norm_gelu_transformer(backbone) -> None:
    (head,) = _heads(backbone, 1)
    with torch.no_grad():
        head.action_mean.copy_(torch.tensor([0.5, -1.0, 0.0]))
        head.action_std.copy_(torch.tensor([2.0, 0.5, 1.0]))
        h, c, hm, cm = _actions(3)
        torch.testing.assert_close(
            head.encode_actions(h, c, hm, cm), _naive_encode_actions(head, h, c, hm, cm), rtol=1e-5, atol=1e-5
        )


def test_every_row_of_the_action_embedding_tables_is_trained(backbone) -> None:
    (head,) = _heads(backbone, 1)
    head.train()
    h, c, _, _ = _actions(4)
    a = head.encode_actions(h, c)
    (a @ torch.randn(a.shape[-1], generator=torch.Generator().manual_seed(3))).sum().backward()
    for name in ("action_segment.weight", "action_pos", "action_cls"):
        grad = dict(head.named_parameters())[name].grad.reshape(-1, head.config.width)
        assert (grad.abs().sum(-1) > 0).all(), name  # no row that training can never reach


def test_encode_actions_casts_float64_inputs_to_float32(backbone) -> None:
    (head,) = _heads(backbone, 1)
    h, c, hm, cm = _actions(3)
    with torch.no_grad():
        ref = head.encode_actions(h, c, hm, cm)
        got = head.encode_actions(h.double(), c.double(), hm, cm)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)


def test_padded_patches_never_reach_the_context_and_valid_ones_do(backbone) -> None:
    (head,) = _heads(backbone, 1)
    g = torch.Generator().manual_seed(4)
    tokens = torch.randn(2, 6, backbone.image_dim, generator=g)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[0, 4:], mask[1, 2:] = False, False
    text = torch.randn(2, 3, backbone.text_dim, generator=g)
    text_mask = torch.tensor([[True, True, True], [True, False, False]])
    with torch.no_grad():
        padded = head.fuse(tokens, mask, text, text_mask)
        garbage = tokens.clone()
        garbage[~mask] = 100.0 * torch.randn(int((~mask).sum()), backbone.image_dim, generator=g)
        torch.testing.assert_close(head.fuse(garbage, mask, text, text_mask), padded, rtol=1e-5, atol=1e-5)
        for i, n in enumerate((4, 2)):  # the same image with its padding cut off: all patches valid
            alone = head.fuse(
                tokens[i : i + 1, :n], mask[i : i + 1, :n], text[i : i + 1], text_mask[i : i + 1]
            )
            torch.testing.assert_close(alone[0], padded[i], rtol=1e-5, atol=1e-5)
        other = tokens.clone()
        other[:, 0] += torch.randn(backbone.image_dim, generator=g)  # a valid patch changes
        assert (head.fuse(other, mask, text, text_mask) - padded).abs().max(-1).values.min() > 1e-3


# ----------------------------------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------------------------------
def test_non_finite_weights_raise_checkpoint_error(tmp_path: Path, backbone) -> None:
    _model("verifier", backbone).save_pretrained(tmp_path / "v")
    _model("ensemble", backbone).save_pretrained(tmp_path / "e")
    for path, key in (
        (tmp_path / "v", "head.action_out.weight"),
        (tmp_path / "e", "members.1.action_in.bias"),
    ):
        tensors = load_file(str(path / "model.safetensors"))
        tensors[key][0] = float("nan")
        save_file(tensors, str(path / "model.safetensors"))
        _rewrite_digest(path)  # the digest matches: only the finiteness check can catch it
        with pytest.raises(CheckpointError, match=f"{key}.*non-finite"):
            load_verifier(path, backbone=backbone)


def test_saving_over_a_symlinked_checkpoint_replaces_the_link_and_spares_its_target(
    tmp_path: Path, backbone
) -> None:
    first, second = (Verifier(CFG, backbone=backbone, head=h) for h in _heads(backbone, 2))
    first.save_pretrained(tmp_path / "run1")
    os.symlink(tmp_path / "run1", tmp_path / "latest")
    assert second.save_pretrained(tmp_path / "latest") == tmp_path / "latest"
    assert (tmp_path / "latest").is_dir() and not (tmp_path / "latest").is_symlink()
    for path, want in ((tmp_path / "latest", second), (tmp_path / "run1", first)):
        got = Verifier.from_pretrained(path, backbone=backbone).head.state_dict()
        for k, v in want.head.state_dict().items():
            torch.testing.assert_close(got[k], v, rtol=0, atol=0, msg=f"{path.name}: {k}")
    # saving there again in the same process works too, and no old copy is left behind
    assert first.save_pretrained(tmp_path / "latest") == tmp_path / "latest"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "run1"]


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_load_verifier_moves_the_model_to_the_requested_device(tmp_path: Path, backbone, kind: str) -> None:
    model = _model(kind, backbone, 2)
    model.save_pretrained(tmp_path / kind)
    with tiny_backbones():  # its own backbone: a shared fixture must not move
        loaded = load_verifier(tmp_path / kind, device="meta")
    assert {p.device.type for p in loaded.parameters()} == {"meta"}
    assert {b.device.type for b in loaded.buffers()} == {"meta"}


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_loaded_model_is_in_eval_mode_but_a_shared_backbone_keeps_its_mode(
    tmp_path: Path, backbone, kind
) -> None:
    model = _model(kind, backbone, 2)
    model.save_pretrained(tmp_path / kind)
    with tiny_backbones():
        own = load_verifier(tmp_path / kind)
    assert not any(m.training for m in own.modules())
    before = backbone.training
    backbone.train()
    try:
        shared = load_verifier(tmp_path / kind, backbone=backbone)
        assert backbone.training  # the owner's mode, untouched
        heads = [shared.head] if kind == "verifier" else list(shared.heads)
        assert not any(m.training for h in heads for m in h.modules())
    finally:
        backbone.train(before)


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_a_foreign_backbone_warning_names_the_checkpoint_folder(
    tmp_path: Path, backbone, kind, caplog
) -> None:
    model = _model(kind, backbone, 1)
    path = model.save_pretrained(tmp_path / "ckpt")
    foreign = TinyBackbone(BackboneConfig(**{**CFG.backbone.to_dict(), "seed": 7})).freeze()
    with caplog.at_level(logging.WARNING, logger="cover.verifier"):
        load_verifier(path, backbone=foreign)
    assert any("differs" in r.getMessage() and str(path) in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------------------------------------------
# ensemble
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(4,), (2, 4), (2, 3, 4)])
def test_score_embedding_concatenates_members_on_the_last_axis_scaled_to_unit_norm(shape) -> None:
    g = torch.Generator().manual_seed(0)
    ctx = [F.normalize(torch.randn(shape, generator=g, dtype=torch.float64), dim=-1) for _ in range(2)]
    act = [F.normalize(torch.randn(shape, generator=g, dtype=torch.float64), dim=-1) for _ in range(2)]
    sc, sa = score_embedding(ctx), score_embedding(act)
    assert sc.shape == (*shape[:-1], 8)
    torch.testing.assert_close(sc[..., 4:] * math.sqrt(2), ctx[1], rtol=0, atol=1e-12)
    torch.testing.assert_close(sc.norm(dim=-1), torch.ones(shape[:-1], dtype=torch.float64))
    mean_cosine = ((ctx[0] * act[0]).sum(-1) + (ctx[1] * act[1]).sum(-1)) / 2
    torch.testing.assert_close((sc * sa).sum(-1), mean_cosine)


def test_score_embedding_of_hand_made_members() -> None:
    c = score_embedding([torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.0])])
    a = score_embedding([torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, -1.0])])
    s = 1 / math.sqrt(3)
    torch.testing.assert_close(c, torch.tensor([s, 0.0, 0.0, s, s, 0.0]))
    assert float(c @ a) == pytest.approx((1 + 0 + 0) / 3)


def test_ensemble_passes_both_masks_to_every_member(backbone) -> None:
    members = _heads(backbone, 2)
    h, c, hm, cm = _actions(3)
    with torch.no_grad():
        for combine in ("embeddings", "scores"):
            got = VerifierEnsemble(backbone, members, CFG, combine=combine).encode_actions(h, c, hm, cm)
            own = [m.encode_actions(h, c, hm, cm) for m in members]
            if combine == "embeddings":
                ref = F.normalize((own[0] + own[1]) / 2, dim=-1)
            else:
                ref = torch.cat(own, dim=-1) / math.sqrt(2)
            torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)
        only_history = VerifierEnsemble(backbone, members, CFG).encode_actions(h, c, hm)
        ref = F.normalize(sum(m.encode_actions(h, c, hm) for m in members) / 2, dim=-1)
        torch.testing.assert_close(only_history, ref, rtol=1e-6, atol=1e-6)


def test_from_verifiers_keeps_the_requested_combine_rule(backbone) -> None:
    verifiers = [Verifier(CFG, backbone=backbone, head=h) for h in _heads(backbone, 2)]
    ens = VerifierEnsemble.from_verifiers(verifiers, combine="scores")
    assert ens.combine == "scores"
    h, c, _, _ = _actions(2)
    with torch.no_grad():
        assert ens.encode_actions(h, c).shape == (2, 2 * CFG.embed_dim)


def test_an_ensemble_checkpoint_without_a_combine_field_loads_with_the_papers_rule(
    tmp_path: Path, backbone
) -> None:
    path = VerifierEnsemble(backbone, _heads(backbone, 2), CFG).save_pretrained(tmp_path / "old")
    meta = json.loads((path / "config.json").read_text())
    del meta["combine"]  # written before the field existed
    (path / "config.json").write_text(json.dumps(meta))
    assert VerifierEnsemble.from_pretrained(path, backbone=backbone).combine == "embeddings"
    assert load_verifier(path, backbone=backbone, combine="scores").combine == "scores"


# ----------------------------------------------------------------------------------------------------------------
# second mutation sample: loss masks off the embeddings' device, preset builder, checkpoint errors and format,
# forward masks, the text cache's device, from_verifiers' backbone
# ----------------------------------------------------------------------------------------------------------------
E2E = replace(CFG, backbone=replace(CFG.backbone, train_image_encoder=True))  # image tower trained end-to-end


def _e2e_verifier(seed: int) -> Verifier:
    bb = TinyBackbone(E2E.backbone).freeze()
    torch.manual_seed(seed)
    return Verifier(E2E, backbone=bb, head=VerifierHead(E2E, bb.image_dim, bb.text_dim).eval())


def _naive_info_nce(ctx: torch.Tensor, act: torch.Tensor, scale: float, same: torch.Tensor) -> float:
    """Bidirectional InfoNCE written out row by row; same[i, j] (i != j) leaves both denominators."""
    b, total = len(ctx), 0.0
    for i in range(b):
        for logits in (scale * ctx[i] @ act.T, scale * act[i] @ ctx.T):
            keep = [j for j in range(b) if j == i or not bool(same[i, j])]
            total += float(torch.logsumexp(logits[keep], 0) - logits[i]) / 2
    return total / b


def test_info_nce_with_a_same_target_mask_of_any_dtype_matches_a_naive_reference() -> None:
    g = torch.Generator().manual_seed(5)
    ctx = F.normalize(torch.randn(4, 6, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(4, 6, generator=g, dtype=torch.float64), dim=-1)
    same = torch.eye(4, dtype=torch.bool)
    same[0, 2] = same[2, 0] = True  # rows 0 and 2: two rephrases of one window
    want = _naive_info_nce(ctx, act, 3.0, same)
    assert want != pytest.approx(_naive_info_nce(ctx, act, 3.0, torch.eye(4, dtype=torch.bool)))
    for mask in (same, same.to(torch.uint8), same.long()):
        assert float(info_nce(ctx, act, 3.0, mask)) == pytest.approx(want, rel=1e-12), mask.dtype


def test_losses_move_a_same_target_mask_to_the_embeddings_device() -> None:
    """Embeddings on another device than the (data loader's CPU) mask: the mask follows them."""
    ctx = torch.empty(4, 5, device="meta")
    act = torch.empty(4, 5, device="meta")
    same = torch.eye(4, dtype=torch.bool)
    same[1, 3] = same[3, 1] = True
    for mask in (same, same.to(torch.uint8)):
        for loss in (info_nce(ctx, act, 5.0, mask), sigmoid_loss(ctx, act, 5.0, -1.0, mask)):
            assert loss.device.type == "meta" and loss.shape == ()


def _hand_made_head(backbone: BackboneConfig) -> VerifierConfig:
    """The config a preset builder must make from width=48, fusion=2, action=3, heads=4, spelled out field by field."""
    return VerifierConfig(backbone=backbone, embed_dim=48, width=48, fusion_heads=4, fusion_layers=2, action_layers=3,
                          action_heads=4)


def test_embedded_preset_builder_puts_every_size_in_its_field() -> None:
    cfg = _embedded(width=48, fusion=2, action=3, heads=4, image_width=40, image_size=64)
    assert cfg == _hand_made_head(BackboneConfig(kind="minilm_convnet", image_size=64, image_width=40))
    assert _embedded(width=16, fusion=1, action=1, heads=1, image_width=8).backbone == BackboneConfig(
        image_size=128, image_width=8
    )
    # "debug / tiny / small / base (embedded backbone, growing head)", docs/architecture.md
    sizes = [PRESETS[name] for name in ("debug", "tiny", "small", "base")]
    assert {cfg.backbone.kind for cfg in sizes} == {"minilm_convnet"}
    assert PRESETS["debug"].backbone.image_size == 32  # small enough for unit tests
    widths = [cfg.width for cfg in sizes]
    assert widths == sorted(set(widths)), widths


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_a_weights_file_that_no_longer_matches_its_digest_raises_checkpoint_error(
    tmp_path: Path, backbone, kind
) -> None:
    path = _model(kind, backbone).save_pretrained(tmp_path / kind)
    weights = path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # one bit of the last tensor's data
    weights.write_bytes(bytes(data))
    load_file(str(weights))  # still parses: only the recorded digest can tell
    with pytest.raises(CheckpointError, match="sha256"):
        load_verifier(path, backbone=backbone)


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_a_broken_trained_image_tower_raises_checkpoint_error_naming_the_folder_and_key(
    tmp_path: Path, kind
) -> None:
    v = _e2e_verifier(0)
    model = v if kind == "verifier" else VerifierEnsemble(v.backbone, [v.head], E2E)
    path = model.save_pretrained(tmp_path / kind)
    saved = load_file(str(path / "model.safetensors"))
    tower = sorted(k for k in saved if k.startswith("backbone.image_tower."))
    assert tower  # a trained tower is saved with the head
    for damage in ("missing", "shape"):
        tensors = dict(saved)
        if damage == "missing":
            del tensors[tower[0]]
        else:
            tensors[tower[0]] = torch.zeros(tensors[tower[0]].numel() + 1)
        save_file(tensors, str(path / "model.safetensors"))
        _rewrite_digest(path)
        with pytest.raises(CheckpointError, match=re.escape(f"{path}: key {tower[0]}")):
            load_verifier(path, backbone=TinyBackbone(E2E.backbone).freeze())


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_config_json_is_written_indented_with_sorted_keys(tmp_path: Path, backbone, kind) -> None:
    path = _model(kind, backbone).save_pretrained(tmp_path / kind)
    text = (path / "config.json").read_text()
    assert text == json.dumps(json.loads(text), indent=2, sort_keys=True) + "\n"


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_forward_applies_both_action_masks_and_encodes_the_context(backbone, kind) -> None:
    model = _model(kind, backbone, 2)
    heads = [model.head] if kind == "verifier" else list(model.heads)
    g = torch.Generator().manual_seed(6)
    images = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8, generator=g)
    instructions = ["pick up the red cup", "open the drawer", "push the block to the left"]
    h, c, hm, cm = _actions(3)
    with torch.no_grad():
        f, a = model(images, instructions, h, c, hm, cm)
        own = [_naive_encode_actions(head, h, c, hm, cm) for head in heads]
        ref = F.normalize(sum(own) / len(own), dim=-1)
        torch.testing.assert_close(a, ref, rtol=1e-5, atol=1e-5)
        unmasked = F.normalize(
            sum(_naive_encode_actions(hd, h, c, hm, torch.ones_like(cm)) for hd in heads), dim=-1
        )
        assert (a - unmasked).abs().max() > 1e-3  # the chunk mask matters for these inputs
        torch.testing.assert_close(f, model.encode_context(images, instructions), rtol=0, atol=0)


def test_text_cache_lookup_answers_on_the_backbones_current_device() -> None:
    """Features cached on the CPU, then the model moved (as by .to("cuda")): hits and misses follow the backbone."""
    bb = TinyBackbone(CFG.backbone).freeze()
    cache = TextFeatureCache()
    cache.add(bb, ["pick up the cup"])
    texts = ["pick up the cup", "open the top drawer now", "pick up the cup"]  # hit, miss, hit again
    cpu_tokens, cpu_mask = cache.lookup(bb, texts)
    assert cpu_mask.tolist() == [[True] * 4 + [False], [True] * 5, [True] * 4 + [False]]
    bb.to("meta")
    for query in (texts, ["pick up the cup"]):
        tokens, mask = cache.lookup(bb, query)
        assert (tokens.device.type, mask.device.type) == ("meta", "meta"), query
    assert tokens.shape == (1, 4, bb.text_dim)


def test_from_verifiers_serves_every_member_with_the_first_ones_backbone(backbone) -> None:
    twin = TinyBackbone(CFG.backbone).freeze()  # same towers, so the same cache key, but another object
    assert twin.cache_key == backbone.cache_key and twin is not backbone
    first, second = (
        Verifier(CFG, backbone=bb, head=h) for bb, h in zip((backbone, twin), _heads(backbone, 2))
    )
    assert VerifierEnsemble.from_verifiers([first, second]).backbone is backbone
    assert VerifierEnsemble.from_verifiers([second, first]).backbone is twin
    alone = VerifierEnsemble.from_verifiers([first])
    assert alone.backbone is backbone and len(alone) == 1


def test_from_verifiers_lets_only_the_first_member_bring_a_trained_image_tower() -> None:
    first, second, third = (_e2e_verifier(seed) for seed in range(3))
    assert first.backbone.cache_key == second.backbone.cache_key  # so only the end-to-end rule can refuse
    alone = VerifierEnsemble.from_verifiers([first])
    assert alone.backbone is first.backbone and alone.backbone.image_trainable
    for members in ([first, second], [first, second, third]):
        with pytest.raises(ValueError, match="end-to-end trained image towers"):
            VerifierEnsemble.from_verifiers(members)


# ----------------------------------------------------------------------------------------------------------------
# third mutation sample: chunk distances of one step and of any mask dtype, ranking masks of any dtype, the paper
# preset builder, saving into new folders, the action path's device, checkpoint types and member counts
# ----------------------------------------------------------------------------------------------------------------
def _naive_chunk_distance(
    positive: torch.Tensor, extras: torch.Tensor, mask: torch.Tensor
) -> list[list[float]]:
    """RMS over the real steps and every dimension, element by element; 0 where a row has no real step."""
    out = []
    for b in range(extras.shape[0]):
        steps = [t for t in range(extras.shape[2]) if bool(mask[b, t])]
        row = []
        for n in range(extras.shape[1]):
            sq = [
                float(extras[b, n, t, a] - positive[b, t, a]) ** 2
                for t in steps
                for a in range(extras.shape[3])
            ]
            row.append(math.sqrt(sum(sq) / len(sq)) if sq else 0.0)
        out.append(row)
    return out


def test_chunk_distance_of_a_single_real_value_is_its_absolute_difference() -> None:
    """One action dimension and one real step: a mean over one value, nothing to clamp."""
    positive = torch.tensor([[[1.0], [7.0], [7.0]], [[0.0], [0.0], [0.0]]])  # (B=2, T=3, A=1)
    extras = torch.tensor(
        [[[[4.0], [-9.0], [9.0]], [[0.5], [0.0], [0.0]]], [[[2.0], [5.0], [1.0]], [[0.0]] * 3]]
    )
    mask = torch.tensor([[True, False, False], [False, False, False]])  # row 1: no real step at all
    torch.testing.assert_close(chunk_distance(positive, extras, mask), torch.tensor([[3.0, 0.5], [0.0, 0.0]]))
    g = torch.Generator().manual_seed(7)
    for a in (1, 2):
        positive = torch.randn(4, 3, a, generator=g)
        extras = torch.randn(4, 2, 3, a, generator=g)
        mask = torch.tensor([[True, False, False], [False, True, True], [True, True, True], [False] * 3])
        want = torch.tensor(_naive_chunk_distance(positive, extras, mask))
        torch.testing.assert_close(chunk_distance(positive, extras, mask), want, rtol=1e-6, atol=1e-6)


def test_chunk_distance_weighs_with_a_mask_of_any_dtype_in_the_chunks_dtype() -> None:
    g = torch.Generator().manual_seed(8)
    positive = torch.randn(3, 4, 2, generator=g)
    extras = torch.randn(3, 5, 4, 2, generator=g)
    mask = torch.tensor([[True, True, False, False], [True, False, True, True], [False, True, False, False]])
    want = torch.tensor(_naive_chunk_distance(positive, extras, mask))
    for m in (mask, mask.to(torch.uint8), mask.long(), mask.double(), mask.half()):
        got = chunk_distance(positive, extras, m)
        assert got.dtype == torch.float32, m.dtype  # the chunks' dtype, not the mask's
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6, msg=str(m.dtype))
    assert chunk_distance(positive.double(), extras.double(), mask.float()).dtype == torch.float64


def _naive_ranking(ctx, act, extra, scale, distance, rankable, temperature) -> float:
    """Row by row: CE of softmax(-d / temperature) over [true chunk, rankable extras] against softmax(scale * cos)."""
    total = 0.0
    for i in range(len(ctx)):
        slots = [n for n in range(extra.shape[1]) if bool(rankable[i, n])]
        cands = [act[i]] + [extra[i, n] for n in slots]
        d = [0.0] + [float(distance[i, n]) for n in slots]
        logits = [scale * float(F.cosine_similarity(ctx[i], c, dim=0)) for c in cands]
        zt = sum(math.exp(-x / temperature) for x in d)
        zl = math.log(sum(math.exp(x) for x in logits))
        total -= sum(math.exp(-x / temperature) / zt * (lg - zl) for x, lg in zip(d, logits))
    return total / len(ctx)


@pytest.mark.parametrize(
    "dtype",
    [
        torch.bool,
        torch.uint8,
        torch.int64,
        torch.float32,
    ],
)
def test_same_scene_ranking_matches_a_naive_reference_for_a_rankable_mask_of_any_dtype(dtype) -> None:
    g = torch.Generator().manual_seed(9)
    ctx = F.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=-1)
    extra = F.normalize(torch.randn(3, 3, 4, generator=g, dtype=torch.float64), dim=-1)
    distance = torch.tensor([[0.5, 2.0, 0.1], [1.0, 1.0, 3.0], [0.2, 0.4, 0.6]], dtype=torch.float64)
    rankable = torch.tensor(
        [[True, False, True], [False, False, False], [True, True, True]]
    )  # row 1: one slot
    want = _naive_ranking(ctx, act, extra, 4.0, distance, rankable, 0.7)
    every = _naive_ranking(ctx, act, extra, 4.0, distance, torch.ones_like(rankable), 0.7)
    assert want != pytest.approx(every)  # the mask matters for these inputs
    got = same_scene_ranking(ctx, act, extra, 4.0, distance, rankable.to(dtype), 0.7)
    assert float(got) == pytest.approx(want, rel=1e-10)


def test_paper_preset_builder_puts_every_size_in_its_field() -> None:
    """Called here, not only at import: a preset table built before any test runs tests nothing about the builder."""
    cfg = _paper("org/some-tower", width=48, fusion=2, action=3, heads=4, text_tokens=20)
    assert cfg == _hand_made_head(BackboneConfig(kind="hf", model="org/some-tower", max_text_tokens=20))


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_save_pretrained_creates_every_missing_parent_folder(tmp_path: Path, backbone, kind) -> None:
    model = _model(kind, backbone, 2)
    path = tmp_path / "runs" / "2024" / "seed0" / "ckpt"  # none of these folders exist yet
    assert model.save_pretrained(path) == path
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt"]  # no temp folder left behind
    loaded = load_verifier(path, backbone=backbone)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_encode_actions_moves_cpu_inputs_to_the_heads_device(backbone) -> None:
    """The head moved (as by .to("cuda")) and the data loader's batch still on the CPU: inputs follow the head."""
    (head,) = _heads(backbone, 1)
    head.to("meta")  # tensors off the head's device cannot mix with its meta parameters
    h, c, hm, cm = _actions(3)
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            for masks in ((hm, cm), (None, None)):
                a = head.encode_actions(h, c, *masks)
                assert (a.device.type, a.shape, a.dtype) == ("meta", (3, CFG.embed_dim), torch.float32)


@pytest.mark.parametrize(
    ("loader", "saved", "relabel"),
    [
        ("ensemble", "ensemble", "privileged"),  # a privileged verifier's heads: the ensemble's key layout
        ("ensemble", "ensemble", "verifier"),
        ("verifier", "verifier", "privileged"),
        ("verifier", "verifier", "ensemble"),
    ],
)
def test_each_loader_refuses_a_checkpoint_of_another_type_even_when_its_weights_fit(
    tmp_path: Path, backbone, loader, saved, relabel
) -> None:
    path = _model(saved, backbone, 2).save_pretrained(tmp_path / "ckpt")
    meta = json.loads((path / "config.json").read_text())
    meta["type"] = relabel  # the weights (and their digest) unchanged: only the type check can refuse
    (path / "config.json").write_text(json.dumps(meta))
    cls = VerifierEnsemble if loader == "ensemble" else Verifier
    with pytest.raises(CheckpointError, match=f"holds a '{relabel}' checkpoint, not a '{loader}'"):
        cls.from_pretrained(path, backbone=backbone)


@pytest.mark.parametrize("members", [1, 2])
def test_an_ensemble_whose_weights_hold_more_members_than_its_config_raises_checkpoint_error(
    tmp_path: Path, backbone, members: int
) -> None:
    path = _model("ensemble", backbone, 3).save_pretrained(tmp_path / "ens")
    meta = json.loads((path / "config.json").read_text())
    meta["members"] = members  # the weights still hold members.0 .. members.2
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(
        CheckpointError, match=f"weights hold member {members} but config.json says members={members}"
    ):
        VerifierEnsemble.from_pretrained(path, backbone=backbone)


# ----------------------------------------------------------------------------------------------------------------
# seed-3 mutation gaps: ranks other than the last, same-target masks in the sigmoid loss, mask and distance
# dtypes, error messages, digest fields, atomic saves, cache and config bounds, ensemble member counts
# ----------------------------------------------------------------------------------------------------------------
def _fake_world(monkeypatch, rank: int, world: int, globals_: list[torch.Tensor]) -> None:
    """This process is `rank` of `world`: all_gather fills every part from whichever global tensor holds x at this
    rank's slice (the peers' collectives simulated)."""

    def all_gather(parts, x):
        b = x.shape[0]
        for full in globals_:
            if full.shape[1:] == x.shape[1:] and full.dtype == x.dtype and torch.equal(full[rank * b : (rank + 1) * b], x):
                for r in range(world):
                    parts[r].copy_(full[r * b : (r + 1) * b])
                return
        raise AssertionError(f"no global tensor holds {x} at rank {rank}")

    monkeypatch.setattr(dist, "is_available", lambda *a, **k: True)
    monkeypatch.setattr(dist, "is_initialized", lambda *a, **k: True)
    monkeypatch.setattr(dist, "get_world_size", lambda *a, **k: world)
    monkeypatch.setattr(dist, "get_rank", lambda *a, **k: rank)
    monkeypatch.setattr(dist, "all_gather", all_gather)


def _naive_local_info_nce(ctx, act, scale, same, rows, extra=None, extra_keep=None) -> float:
    """Mean over the given global rows of (f->a + a->f) / 2 against the full batch; same[i, j] (i != j) leaves the
    f->a denominator of row i and same[j, i] its a->f one; extra[i, n] with extra_keep[i, n] joins row i's f->a."""
    total = 0.0
    for li, i in enumerate(rows):
        fa = [float(scale * ctx[i] @ act[j]) for j in range(len(act)) if j == i or not bool(same[i, j])]
        if extra is not None:
            fa += [float(scale * ctx[i] @ extra[li, n]) for n in range(extra.shape[1]) if bool(extra_keep[li, n])]
        af = [float(scale * act[i] @ ctx[j]) for j in range(len(ctx)) if j == i or not bool(same[j, i])]
        pos_fa, pos_af = float(scale * ctx[i] @ act[i]), float(scale * act[i] @ ctx[i])
        total += (math.log(sum(math.exp(v) for v in fa)) - pos_fa + math.log(sum(math.exp(v) for v in af)) - pos_af) / 2
    return total / len(rows)


def _naive_local_sigmoid(ctx, act, scale, bias, same, rows) -> float:
    """Sum over the given global rows and every column of -log sigmoid(label * logit), over the row count;
    label +1 on the diagonal and where same[i, j], -1 elsewhere."""
    total = 0.0
    for i in rows:
        for j in range(len(act)):
            label = 1.0 if j == i or bool(same[i, j]) else -1.0
            total += math.log1p(math.exp(-label * float(scale * ctx[i] @ act[j] + bias)))
    return total / len(rows)


def test_losses_on_a_middle_rank_of_three_keep_their_own_diagonal_as_the_positive(monkeypatch) -> None:
    """Rank 1 of 3 (offset B, G = 3B): the positive of local row i is global column B + i, for both losses."""
    g = torch.Generator().manual_seed(11)
    b, world = 2, 3
    ctx = F.normalize(torch.randn(b * world, 5, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(b * world, 5, generator=g, dtype=torch.float64), dim=-1)
    ids = torch.tensor([0, 1, 2, 3, 2, 5])  # global rows 2 and 4 share a window (one on this rank, one not)
    same = ids[:, None] == ids[None, :]
    _fake_world(monkeypatch, 1, world, [ctx, act, ids])
    rows = [2, 3]
    local = slice(b, 2 * b)
    want = _naive_local_info_nce(ctx, act, 3.0, same, rows)
    got = info_nce(ctx[local], act[local], 3.0, window_ids=ids[local])
    assert math.isfinite(float(got)) and float(got) == pytest.approx(want, rel=1e-12)
    for mask, extra in ((None, {}), (same, {"window_ids": ids[local]})):
        want = _naive_local_sigmoid(ctx, act, 3.0, -1.0, same if mask is not None else torch.eye(6, dtype=torch.bool), rows)
        got = sigmoid_loss(ctx[local], act[local], 3.0, -1.0, **extra)
        assert float(got) == pytest.approx(want, rel=1e-12)


def test_info_nce_takes_an_extra_mask_of_any_dtype() -> None:
    g = torch.Generator().manual_seed(6)
    ctx = F.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=-1)
    extra = F.normalize(torch.randn(3, 2, 4, generator=g, dtype=torch.float64), dim=-1)
    keep = torch.tensor([[True, False], [False, False], [True, True]])
    want = _naive_local_info_nce(ctx, act, 2.0, torch.eye(3, dtype=torch.bool), [0, 1, 2], extra, keep)
    for mask in (keep, keep.to(torch.uint8), keep.long()):
        got = info_nce(ctx, act, 2.0, extra_actions=extra, extra_mask=mask)
        assert float(got) == pytest.approx(want, rel=1e-12), mask.dtype


def test_sigmoid_loss_labels_an_asymmetric_same_target_mask_by_its_context_rows() -> None:
    g = torch.Generator().manual_seed(7)
    ctx = F.normalize(torch.randn(4, 5, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(4, 5, generator=g, dtype=torch.float64), dim=-1)
    symmetric = torch.eye(4, dtype=torch.bool)
    symmetric[1, 3] = symmetric[3, 1] = True
    asymmetric = torch.eye(4, dtype=torch.bool)
    asymmetric[0, 2] = True  # context 0 also matches action 2, not the other way round
    plain = _naive_local_sigmoid(ctx, act, 4.0, -2.0, torch.eye(4, dtype=torch.bool), range(4))
    for same in (symmetric, asymmetric):
        want = _naive_local_sigmoid(ctx, act, 4.0, -2.0, same, range(4))
        assert want != pytest.approx(plain)
        assert float(sigmoid_loss(ctx, act, 4.0, -2.0, same)) == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError, match="either same_target or window_ids"):
        sigmoid_loss(ctx, act, 4.0, -2.0, symmetric, window_ids=torch.arange(4))


def test_same_scene_ranking_answers_in_the_embeddings_dtype_for_a_float64_distance() -> None:
    g = torch.Generator().manual_seed(8)
    ctx = F.normalize(torch.randn(2, 4, generator=g), dim=-1)
    act = F.normalize(torch.randn(2, 4, generator=g), dim=-1)
    extra = F.normalize(torch.randn(2, 3, 4, generator=g), dim=-1)
    distance = torch.tensor([[0.5, 1.0, 2.0], [0.1, 0.2, 0.3]], dtype=torch.float64)
    rankable = torch.ones(2, 3, dtype=torch.bool)
    got = same_scene_ranking(ctx, act, extra, 3.0, distance, rankable, 0.5)
    assert got.dtype == torch.float32
    want = _naive_ranking(ctx.double(), act.double(), extra.double(), 3.0, distance, rankable, 0.5)
    assert float(got) == pytest.approx(want, rel=1e-5)


def test_cosine_scores_error_quotes_the_shapes_it_was_given() -> None:
    with pytest.raises(ValueError, match=r"got \(2, 4\) and \(3, 4\)"):
        cosine_scores(torch.ones(2, 4), torch.ones(3, 4))


@pytest.mark.parametrize("digests", [{"model.safetensors": 123}, ["abc"], "abc"])
def test_a_malformed_sha256_field_raises_checkpoint_error(tmp_path: Path, backbone, digests) -> None:
    path = _model("verifier", backbone).save_pretrained(tmp_path / "v")
    meta = json.loads((path / "config.json").read_text())
    meta["sha256"] = digests
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="malformed 'sha256'"):
        Verifier.from_pretrained(path, backbone=backbone)


@pytest.mark.parametrize("kind", ["verifier", "ensemble"])
def test_loading_with_the_backbone_it_was_trained_with_logs_no_warning(tmp_path: Path, backbone, kind, caplog) -> None:
    path = _model(kind, backbone, 1).save_pretrained(tmp_path / "ckpt")
    with caplog.at_level(logging.WARNING, logger="cover.verifier"):
        load_verifier(path, backbone=backbone)
    assert not [r for r in caplog.records if "differs" in r.getMessage()]


def test_save_pretrained_renames_from_a_sibling_of_the_target(tmp_path: Path, backbone, os_replace_moves) -> None:
    target = tmp_path / "runs" / "ckpt"
    model = _model("verifier", backbone)
    model.save_pretrained(target)
    model.save_pretrained(target)  # over an existing copy: the old one moves aside, the new one in
    assert os_replace_moves and any(dst == target for _, dst in os_replace_moves)
    for src, dst in os_replace_moves:
        assert src.parent == target.parent and dst.parent == target.parent, (src, dst)


def test_save_pretrained_succeeds_when_the_displaced_copy_cannot_be_removed(
    tmp_path: Path, backbone, monkeypatch
) -> None:
    import shutil

    first, second = (Verifier(CFG, backbone=backbone, head=h) for h in _heads(backbone, 2))
    path = first.save_pretrained(tmp_path / "ckpt")
    real_rmtree = shutil.rmtree

    def stubborn(p, ignore_errors=False, *a, **k):
        if Path(p).name.startswith(".ckpt.old."):
            if not ignore_errors:
                raise PermissionError(f"cannot remove {p}")
            return None
        return real_rmtree(p, ignore_errors, *a, **k)

    monkeypatch.setattr(shutil, "rmtree", stubborn)
    assert second.save_pretrained(path) == path
    got = Verifier.from_pretrained(path, backbone=backbone).head.state_dict()
    for k, v in second.head.state_dict().items():
        torch.testing.assert_close(got[k], v, rtol=0, atol=0, msg=k)


def test_a_text_cache_of_one_entry_keeps_the_most_recent_instruction(backbone) -> None:
    cache = TextFeatureCache(max_entries=1)
    cache.add(backbone, ["pick the cup"])
    cache.add(backbone, ["open the drawer"])
    assert len(cache) == 1 and "open the drawer" in cache and "pick the cup" not in cache


@pytest.mark.parametrize("scale", [0.5, 1.0, 1e-3, 100.0])
def test_config_accepts_any_logit_scale_init_in_zero_to_the_clamp(scale: float) -> None:
    assert replace(CFG, logit_scale_init=scale).logit_scale_init == scale


@pytest.mark.parametrize("members", [0, -1, "2", None, 2.0])
def test_an_ensemble_config_with_a_bad_member_count_raises_checkpoint_error(
    tmp_path: Path, backbone, members
) -> None:
    path = _model("ensemble", backbone, 2).save_pretrained(tmp_path / "ens")
    meta = json.loads((path / "config.json").read_text())
    meta["members"] = members
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="'members' must be a positive integer"):
        VerifierEnsemble.from_pretrained(path, backbone=backbone)


def test_an_ensemble_missing_a_members_weights_names_the_folder_and_key(tmp_path: Path, backbone) -> None:
    path = _model("ensemble", backbone, 1).save_pretrained(tmp_path / "ens")
    meta = json.loads((path / "config.json").read_text())
    meta["members"] = 2  # the weights hold members.0 only
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: key members.1.")):
        VerifierEnsemble.from_pretrained(path, backbone=backbone)
