"""Training presets: overrides replace only what they name, and each CPU-sized preset trains with its own
architecture, batch and ensemble size (a tiny backbone stands in for MiniLM)."""

from __future__ import annotations

import dataclasses

import pytest

from cover.data.features import FeatureCacheConfig
from cover.data.synthetic import make_synthetic, preset, rephrase_bank
from cover.ensemble import load_verifier
from cover.training.config import PRESETS, TrainConfig
from cover.training.trainer import train_verifier
from cover.verifier import read_checkpoint_meta
from tiny_backbone import tiny_backbones

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_overrides_replace_only_the_named_fields(name):
    base = TrainConfig.preset(name).to_dict()
    changed = TrainConfig.preset(name, steps=7, seed=3).to_dict()
    assert {k for k in base if base[k] != changed[k]} == {"steps", "seed"}
    assert (changed["steps"], changed["seed"]) == (7, 3)


def test_end_to_end_override_unfreezes_the_image_tower_unless_a_verifier_is_given():
    e2e = TrainConfig.preset("debug", mode="end_to_end")
    assert e2e.verifier.backbone.train_image_encoder
    assert not TrainConfig.preset("debug").verifier.backbone.train_image_encoder
    with pytest.raises(ValueError, match="train_image_encoder"):  # an explicit verifier is taken as given
        TrainConfig.preset("debug", mode="end_to_end", verifier=TrainConfig.preset("debug").verifier)


def test_unknown_preset_lists_the_presets():
    with pytest.raises(ValueError, match=r"unknown training preset 'fast'.*'debug'"):
        TrainConfig.preset("fast")


@pytest.mark.parametrize("name", ["debug", "quick", "demo"])
def test_cpu_presets_train_a_step_as_configured(tmp_path, name):
    train, val = make_synthetic(preset("tiny")).split_by_episode(0.25, seed=0)
    cfg = TrainConfig.preset(
        name, steps=2, interrupt_at=0, checkpoint_every=0, tensorboard=False, device="cpu",
        cache=FeatureCacheConfig(root=str(tmp_path / "cache")),
    )  # fmt: skip
    with tiny_backbones():
        result = train_verifier(cfg, train, val, rephrase_bank(), tmp_path / "run")
        model = load_verifier(result.verifier_dir)
    saved = read_checkpoint_meta(result.verifier_dir)["config"]
    assert dataclasses.replace(saved, actions=cfg.verifier.actions) == cfg.verifier  # the preset's head
    assert len(result.members) == cfg.ensemble and all(m.steps == 2 for m in result.members)
    assert len(getattr(model, "heads", [model])) == cfg.ensemble and model.config.width == cfg.verifier.width
    assert result.val_top1 is not None



def test_cli_history_dropout_reaches_the_train_config_and_is_range_checked(tmp_path):
    from cover.training.cli import TrainVerifierArgs, _config

    assert _config(TrainVerifierArgs(out=tmp_path)).history_dropout == 0.0  # the paper's recipe by default
    assert _config(TrainVerifierArgs(out=tmp_path, history_dropout=1.0)).history_dropout == 1.0
    with pytest.raises(ValueError, match="history_dropout must be in"):
        _config(TrainVerifierArgs(out=tmp_path, history_dropout=1.5))
