"""What sits between the towers and the head: the boot-time text cache, and every parameter surviving a checkpoint.

The expectations come straight from `backbone.encode_texts` / `encode_images` and from values set by hand, never
from the code path under test.
"""

from __future__ import annotations

import math

import pytest
import torch

from cover.ensemble import VerifierEnsemble, load_verifier
from cover.types import ActionSpec
from cover.verifier import TextFeatureCache, Verifier, VerifierConfig, VerifierHead
from tiny_backbone import TinyBackbone, tiny_backbones

CFG = VerifierConfig.preset("debug", actions=ActionSpec(dim=3, history=2, chunk=2))
TEXTS = ["pick up the red can now please", "wipe", "open the top drawer"]  # 7, 1 and 4 words: padding inside


@pytest.fixture(scope="module")
def backbone() -> TinyBackbone:
    return TinyBackbone(CFG.backbone).freeze()


def test_cached_text_features_are_the_text_towers_own(backbone):
    ref_tokens, ref_mask = backbone.encode_texts(TEXTS)
    assert ref_mask.sum(1).tolist() == [7, 1, 4]
    cache = TextFeatureCache()
    fresh = cache.lookup(backbone, TEXTS)  # all misses: computed now
    cache.add(backbone, TEXTS)
    cached = cache.lookup(backbone, TEXTS)  # all hits
    for tokens, mask in (fresh, cached):
        assert torch.equal(mask, ref_mask)
        torch.testing.assert_close(tokens[mask], ref_tokens[ref_mask], rtol=0, atol=0)
        assert not tokens[~mask].any()
    # alone in a batch, an instruction keeps all of its own tokens and no padding
    tokens, mask = cache.lookup(backbone, TEXTS[2:])
    alone_tokens, alone_mask = backbone.encode_texts(TEXTS[2:])
    assert torch.equal(mask, alone_mask) and mask.shape == (1, 4)
    torch.testing.assert_close(tokens, alone_tokens, rtol=0, atol=0)


def test_encode_context_fuses_exactly_the_tower_features(backbone):
    torch.manual_seed(0)
    verifier = Verifier(CFG, backbone=backbone).eval()
    images = torch.randint(
        0, 256, (3, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    with torch.no_grad():
        expected = verifier.head.fuse(*backbone.encode_images(images), *backbone.encode_texts(TEXTS))
        online = verifier.encode_context(images, TEXTS)
        verifier.cache_texts(TEXTS)
        cached = verifier.encode_context(images, TEXTS)
    torch.testing.assert_close(online, expected, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(cached, expected, rtol=1e-6, atol=1e-6)


def _head(backbone: TinyBackbone, seed: int, scale: float) -> VerifierHead:
    torch.manual_seed(seed)
    head = VerifierHead(CFG, backbone.image_dim, backbone.text_dim).eval()
    with torch.no_grad():
        head.log_logit_scale.fill_(math.log(scale))  # a learned temperature, away from the init 1/0.07
        head.action_mean.fill_(0.25)
        head.action_std.fill_(2.0)
    return head


def _assert_same_state(loaded: torch.nn.Module, saved: torch.nn.Module) -> None:
    a, b = loaded.state_dict(), saved.state_dict()
    assert set(a) == set(b)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_verifier_round_trip_restores_the_logit_scale_and_every_tensor(tmp_path, backbone):
    verifier = Verifier(CFG, backbone=backbone, head=_head(backbone, 0, 42.0))
    verifier.save_pretrained(tmp_path / "v")
    with tiny_backbones():
        for loaded in (
            Verifier.from_pretrained(tmp_path / "v"),  # builds its own backbone from config.json
            load_verifier(tmp_path / "v", backbone=backbone),
        ):
            assert float(loaded.logit_scale().detach()) == pytest.approx(42.0, rel=1e-6)
            _assert_same_state(loaded.head, verifier.head)


def test_ensemble_round_trip_restores_each_members_logit_scale(tmp_path, backbone):
    scales = [20.0, 30.0, 40.0]
    heads = [_head(backbone, seed, s) for seed, s in enumerate(scales)]
    VerifierEnsemble(backbone, heads, CFG).save_pretrained(tmp_path / "ens")
    loaded = load_verifier(tmp_path / "ens", backbone=backbone)
    assert isinstance(loaded, VerifierEnsemble)
    assert [float(h.logit_scale().detach()) for h in loaded.heads] == pytest.approx(scales, rel=1e-6)
    for got, want in zip(loaded.heads, heads):
        _assert_same_state(got, want)
