"""Verifier/ensemble checkpoints: identical scores after a round trip, and errors that name the problem."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from cover.backbones import Backbone, build_backbone
from cover.data.windows import ActionStats
from cover.ensemble import VerifierEnsemble, load_verifier
from cover.types import ActionSpec
from cover.verifier import CheckpointError, Verifier, VerifierConfig, VerifierHead

SPEC = ActionSpec(dim=7, history=6, chunk=4)
CFG = VerifierConfig.preset("debug", actions=SPEC)
TASKS = ["pick up the red can", "open the top drawer"]


@pytest.fixture(scope="module")
def backbone() -> Backbone:
    return build_backbone(CFG.backbone)


def trained_like(backbone: Backbone, seed: int = 0) -> Verifier:
    torch.manual_seed(seed)
    v = Verifier(CFG, backbone=backbone).eval()
    rng = np.random.default_rng(seed)
    v.set_action_stats(
        ActionStats(rng.normal(size=7).astype(np.float32), rng.uniform(0.5, 2, 7).astype(np.float32))
    )
    return v


def scores(model: Verifier | VerifierEnsemble) -> torch.Tensor:
    g = torch.Generator().manual_seed(5)
    images = torch.randint(0, 256, (2, 40, 40, 3), dtype=torch.uint8, generator=g)
    h, c = torch.randn(8, 6, 7, generator=g), torch.randn(8, 4, 7, generator=g)
    mask = torch.ones(8, 6, dtype=torch.bool)
    mask[:, :2] = False
    with torch.no_grad():
        f = model.encode_context(images, TASKS)
        a = model.encode_actions(h, c, mask).reshape(2, 4, -1)
        return model.score(f, a)


@pytest.fixture
def saved(tmp_path: Path, backbone: Backbone) -> tuple[Path, Verifier]:
    v = trained_like(backbone)
    return v.save_pretrained(tmp_path / "ckpt"), v


def test_round_trip_gives_identical_scores(saved: tuple[Path, Verifier], backbone: Backbone) -> None:
    path, v = saved
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors"]
    meta = json.loads((path / "config.json").read_text())
    assert meta["type"] == "verifier" and meta["config"]["backbone"]["kind"] == "minilm_convnet"
    keys = load_file(str(path / "model.safetensors")).keys()
    assert keys and all(k.startswith("head.") for k in keys)  # never the frozen backbone's weights
    assert "head.action_mean" in keys and "head.log_logit_scale" in keys
    shared = Verifier.from_pretrained(path, backbone=backbone).eval()
    rebuilt = load_verifier(path)  # builds its own backbone from config.json, as users do
    assert isinstance(rebuilt, Verifier) and rebuilt.backbone is not backbone
    torch.testing.assert_close(scores(shared), scores(v), rtol=0, atol=0)
    torch.testing.assert_close(scores(rebuilt.eval()), scores(v), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(shared.head.action_stats().mean, v.head.action_stats().mean)


def test_save_overwrites_atomically_and_leaves_no_temp_files(
    saved: tuple[Path, Verifier], backbone: Backbone
) -> None:
    path, _ = saved
    other = trained_like(backbone, seed=1)
    other.save_pretrained(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt"]
    torch.testing.assert_close(scores(Verifier.from_pretrained(path, backbone=backbone)), scores(other))


def test_trainable_image_tower_is_saved_and_restored(tmp_path: Path) -> None:
    cfg = dataclasses.replace(CFG, backbone=dataclasses.replace(CFG.backbone, train_image_encoder=True))
    v = Verifier(cfg).eval()
    with torch.no_grad():
        for p in v.backbone.image_tower.parameters():
            p.add_(0.1 * torch.randn_like(p))  # as if trained end-to-end
    v.save_pretrained(tmp_path / "e2e")
    keys = load_file(str(tmp_path / "e2e" / "model.safetensors")).keys()
    assert any(k.startswith("backbone.image_tower.") for k in keys)
    assert not any(k.startswith("backbone.text_tower.") for k in keys)
    loaded = Verifier.from_pretrained(tmp_path / "e2e").eval()
    torch.testing.assert_close(scores(loaded), scores(v))


def test_missing_files(saved: tuple[Path, Verifier], tmp_path: Path) -> None:
    path, _ = saved
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        Verifier.from_pretrained(tmp_path / "nowhere")
    (path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"model.safetensors is missing"):
        Verifier.from_pretrained(path)
    (path / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"config.json is missing"):
        Verifier.from_pretrained(path)


def test_config_that_does_not_parse(saved: tuple[Path, Verifier], backbone: Backbone) -> None:
    path, _ = saved
    cfg_file = path / "config.json"
    good = json.loads(cfg_file.read_text())
    cfg_file.write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        Verifier.from_pretrained(path, backbone=backbone)
    cfg_file.write_text(json.dumps({"hello": 1}))
    with pytest.raises(CheckpointError, match="not a cover-verifier config"):
        Verifier.from_pretrained(path, backbone=backbone)
    bad = json.loads(json.dumps(good))
    bad["config"]["fusion_layerz"] = 3
    cfg_file.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="does not parse.*fusion_layerz"):
        Verifier.from_pretrained(path, backbone=backbone)
    bad = json.loads(json.dumps(good))
    bad["config"]["backbone"]["kind"] = "resnet"
    cfg_file.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="unknown backbone kind 'resnet'"):
        Verifier.from_pretrained(path, backbone=backbone)


def test_corrupt_or_truncated_safetensors(saved: tuple[Path, Verifier], backbone: Backbone) -> None:
    path, _ = saved
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        Verifier.from_pretrained(path, backbone=backbone)
    weights.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        Verifier.from_pretrained(path, backbone=backbone)


def test_keys_or_shapes_that_do_not_match(saved: tuple[Path, Verifier], backbone: Backbone) -> None:
    path, _ = saved
    weights = path / "model.safetensors"
    tensors = load_file(str(weights))
    meta = json.loads((path / "config.json").read_text())
    del meta["sha256"]  # a checkpoint without digests, so the key checks below are what fires
    (path / "config.json").write_text(json.dumps(meta))
    missing = {k: v for k, v in tensors.items() if k != "head.action_out.weight"}
    save_file(missing, str(weights))
    with pytest.raises(CheckpointError, match=r"key head.action_out.weight is missing"):
        Verifier.from_pretrained(path, backbone=backbone)
    save_file({**tensors, "head.extra": torch.zeros(2)}, str(weights))
    with pytest.raises(CheckpointError, match=r"unexpected key head.extra"):
        Verifier.from_pretrained(path, backbone=backbone)
    save_file(tensors, str(weights))
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["embed_dim"] = 48  # config says D=48, weights hold D=32
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"key head\.\S+ has shape \(32.*config.json implies \(48"):
        Verifier.from_pretrained(path, backbone=backbone)


def test_type_mismatch_points_to_load_verifier(tmp_path: Path, backbone: Backbone) -> None:
    ens = VerifierEnsemble(backbone, [VerifierHead(CFG, backbone.image_dim, backbone.text_dim)], CFG)
    ens.save_pretrained(tmp_path / "ens")
    with pytest.raises(CheckpointError, match="'ensemble' checkpoint.*load_verifier"):
        Verifier.from_pretrained(tmp_path / "ens", backbone=backbone)
    meta = json.loads((tmp_path / "ens" / "config.json").read_text())
    meta["members"] = 3
    (tmp_path / "ens" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="key members.1.\\S+ is missing"):
        load_verifier(tmp_path / "ens", backbone=backbone)
