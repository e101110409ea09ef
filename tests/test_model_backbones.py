"""Backbones: the MiniLM+convnet default and tiny random SigLIP / SigLIP2 / CLIP folders loaded the user's way."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import huggingface_hub.constants
import pytest
import torch

from cover.backbones import BackboneConfig, BackboneUnavailableError, build_backbone
from cover.backbones.minilm import default_minilm_path
from cover.types import ActionSpec
from cover.verifier import Verifier, VerifierConfig

SMALL = BackboneConfig(image_size=32, image_width=16, max_text_tokens=12)


def images(b: int, h: int = 40, w: int = 56, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), dtype=torch.uint8, generator=g)


# -- minilm_convnet ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def default_backbone():
    return build_backbone(BackboneConfig())


def test_default_backbone_shapes_and_freezing(default_backbone) -> None:
    b = default_backbone
    tokens, mask = b.encode_images(images(2))
    assert tokens.shape == (2, 64, 128) and tokens.dtype == torch.float32 and mask.all()  # 8 x 8 grid
    text, tmask = b.encode_texts(["put the spoon on the towel", "open drawer"])
    assert (
        text.shape[0] == 2 and text.shape[2] == b.text_dim == 384 and tmask.sum(1).tolist()[1] < text.shape[1]
    )
    assert b.image_dim == 128 and not b.image_trainable
    assert not any(p.requires_grad for p in b.parameters())
    assert not tokens.requires_grad and not text.requires_grad
    b.train()
    assert not b.image_tower.training and not b.text_tower.training  # frozen towers stay in eval mode


def test_convnet_seed_fixes_features_and_cache_key(default_backbone) -> None:
    same = build_backbone(BackboneConfig())
    other = build_backbone(dataclasses.replace(BackboneConfig(), seed=1))
    x = images(1, 128, 128)
    torch.testing.assert_close(same.encode_images(x)[0], default_backbone.encode_images(x)[0])
    assert (other.encode_images(x)[0] - default_backbone.encode_images(x)[0]).abs().max() > 1e-2
    assert same.cache_key == default_backbone.cache_key
    keys = {default_backbone.cache_key, other.cache_key, build_backbone(SMALL).cache_key}
    assert len(keys) == 3


def test_image_position_matters(default_backbone) -> None:
    """A bright square on the left vs. the right gives different patch tokens where it sits."""
    left = torch.zeros(1, 128, 128, 3, dtype=torch.uint8)
    right = left.clone()
    left[:, 48:80, 0:32] = 255
    right[:, 48:80, 96:128] = 255
    tl, tr = default_backbone.encode_images(left)[0], default_backbone.encode_images(right)[0]
    assert (tl - tr).abs().amax(-1).gt(1e-3).sum() >= 4


def test_end_to_end_image_tower_and_bf16() -> None:
    b = build_backbone(dataclasses.replace(SMALL, train_image_encoder=True))
    assert b.image_trainable and all(p.requires_grad for p in b.image_tower.parameters())
    assert not any(p.requires_grad for p in b.text_tower.parameters())
    tokens, _ = b.encode_images(images(2))
    assert tokens.requires_grad
    bf = build_backbone(dataclasses.replace(SMALL, dtype="bfloat16"))
    with torch.no_grad():
        a, _ = bf.encode_texts(["pick up the can"])
        ref, _ = b.encode_texts(["pick up the can"])  # same float32 text tower
    assert a.dtype == torch.float32
    assert torch.nn.functional.cosine_similarity(a.flatten(), ref.flatten(), dim=0) > 0.99


def test_config_errors() -> None:
    with pytest.raises(ValueError, match="needs `model`"):
        BackboneConfig(kind="hf")
    with pytest.raises(ValueError, match="unknown backbone kind 'vit'"):
        BackboneConfig(kind="vit")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="multiple of 16"):
        build_backbone(BackboneConfig(image_size=40))
    with pytest.raises(ValueError, match=r"unknown BackboneConfig fields \['size'\]"):
        BackboneConfig.from_dict({"size": 3})


# -- hf: tiny random-weight models saved to disk and loaded through build_backbone ---------------------------------
def _save_tiny(kind: str, folder: Path) -> Path:
    from transformers import (
        AutoTokenizer,
        CLIPConfig,
        CLIPImageProcessor,
        CLIPModel,
        CLIPProcessor,
        Siglip2Config,
        Siglip2ImageProcessor,
        Siglip2Model,
        Siglip2Processor,
        SiglipConfig,
        SiglipImageProcessor,
        SiglipModel,
        SiglipProcessor,
    )

    tokenizer = AutoTokenizer.from_pretrained(
        default_minilm_path()
    )  # any local tokenizer serves a random model
    text = dict(
        vocab_size=tokenizer.vocab_size,
        hidden_size=24,
        intermediate_size=48,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=20,
        pad_token_id=tokenizer.pad_token_id,
    )
    vision = dict(
        hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, patch_size=8
    )
    if kind == "siglip":
        model = SiglipModel(SiglipConfig(text_config=text, vision_config={**vision, "image_size": 32}))
        proc = SiglipProcessor(
            image_processor=SiglipImageProcessor(size={"height": 32, "width": 32}), tokenizer=tokenizer
        )
    elif kind == "siglip2":
        model = Siglip2Model(Siglip2Config(text_config=text, vision_config={**vision, "num_patches": 16}))
        proc = Siglip2Processor(
            image_processor=Siglip2ImageProcessor(patch_size=8, max_num_patches=16), tokenizer=tokenizer
        )
    else:
        model = CLIPModel(
            CLIPConfig(text_config=text, vision_config={**vision, "image_size": 32}, projection_dim=16)
        )
        image_proc = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
        proc = CLIPProcessor(image_processor=image_proc, tokenizer=tokenizer)
    model.save_pretrained(folder)
    proc.save_pretrained(folder)
    return folder


@pytest.mark.parametrize("kind", ["siglip", "siglip2", "clip"])
def test_tiny_hf_models_load_through_the_user_path(kind: str, tmp_path: Path) -> None:
    folder = _save_tiny(kind, tmp_path / kind)
    cfg = BackboneConfig(kind="hf", model=str(folder), max_text_tokens=12)
    b = build_backbone(cfg)
    assert (b.image_dim, b.text_dim) == (32, 24)
    assert not any(p.requires_grad for p in b.parameters())
    tokens, mask = b.encode_images(images(3))
    # 32 px / patch 8 = 16 patches; CLIP's class token is dropped; SigLIP2 pads to max_num_patches with a mask
    assert tokens.shape == (3, 16, 32) and mask.shape == (3, 16) and mask.any(1).all()
    text, tmask = b.encode_texts(["grab it", "wipe the whole table with the sponge please now"])
    assert text.shape[0] == 2 and text.shape[1] <= 12 and text.shape[2] == 24
    assert tmask[0].sum() < tmask[1].sum()
    assert b.cache_key == build_backbone(cfg).cache_key
    # the verifier runs on top of it unchanged
    spec = ActionSpec(dim=7, history=2, chunk=4)
    vcfg = dataclasses.replace(VerifierConfig.preset("debug", actions=spec), backbone=cfg)
    v = Verifier(vcfg, backbone=b).eval()
    with torch.no_grad():
        f = v.encode_context(images(2), ["pick up the can", "open the drawer"])
        a = v.encode_actions(torch.zeros(2, 2, 7), torch.randn(2, 4, 7))
    assert f.shape == a.shape == (2, 32) and torch.isfinite(v.score(f, a[:, None])).all()


def test_siglip2_handles_non_square_images_with_a_patch_mask(tmp_path: Path) -> None:
    b = build_backbone(BackboneConfig(kind="hf", model=str(_save_tiny("siglip2", tmp_path / "s2"))))
    _, mask = b.encode_images(images(1, h=16, w=64))
    assert mask.shape == (1, 16) and 0 < int(mask.sum()) <= 16


def test_missing_local_folder_names_it_and_the_fix(tmp_path: Path) -> None:
    missing = tmp_path / "siglip2-b16"
    with pytest.raises(BackboneUnavailableError, match=r"siglip2-b16.*save_pretrained"):
        build_backbone(BackboneConfig(kind="hf", model=str(missing)))


def test_unavailable_hub_id_names_it_and_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(BackboneUnavailableError) as err:
        build_backbone(BackboneConfig(kind="hf", model="google/siglip2-base-patch16-224"))
    message = str(err.value)
    assert (
        "google/siglip2-base-patch16-224" in message
        and "save_pretrained" in message
        and "local folder" in message
    )
