"""The demo training preset keeps the head size and batch that generalised on the demo's held-out tasks."""

from cover.training.config import TrainConfig
from cover.verifier import VerifierConfig


def test_demo_preset_uses_the_small_head_at_64px_with_batch_128_and_three_members():
    cfg = TrainConfig.preset("demo")
    small = VerifierConfig.preset("small")
    # the tiny head memorised the training windows (held-out top-1 5-8%); the small one reached 16-18%
    assert (cfg.verifier.width, cfg.verifier.action_layers) == (small.width, small.action_layers)
    assert cfg.verifier.backbone.kind == "minilm_convnet" and cfg.verifier.backbone.image_size == 64
    assert cfg.batch_size >= 128  # batch 64 fell back to 6% at the same step count
    assert cfg.ensemble == 3 and cfg.mode == "cached"
    assert cfg.verifier.logit_scale_init == 30.0


def test_demo_preset_overrides_like_any_preset():
    cfg = TrainConfig.preset("demo", steps=50, ensemble=1)
    assert (cfg.steps, cfg.ensemble, cfg.lr) == (50, 1, TrainConfig.preset("demo").lr)
