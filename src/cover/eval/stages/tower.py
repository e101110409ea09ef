"""Stage `tower`: pretrain the embedded image tower on the training mix's object labels (`cover.backbones.tower`),
so the verifier reads frozen features that know what and where things are, as SigLIP2's do in the paper (§3.2).
Only training-mix frames are used; the evaluation layouts are never seen."""

from __future__ import annotations

import dataclasses

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks


def tower_config(cfg: DemoConfig):
    """The demo's tower config: the named preset at the verifier backbone's image size and width."""
    from cover.backbones.tower import PRESETS
    from cover.training.config import TrainConfig

    backbone = TrainConfig.preset(cfg.verifier_preset).verifier.backbone
    base = PRESETS[cfg.tower_preset]
    return dataclasses.replace(
        base,
        image_size=cfg.verifier_image_size or backbone.image_size,
        width=backbone.image_width,
        steps=cfg.tower_steps or base.steps,
        seed=cfg.seed,
    )


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Pretrain (or, with tower_preset "", skip: the verifier then keeps the random conv net)."""
    if not cfg.tower_preset:
        state.manifest["tower"] = {"dir": "", "note": "random conv net (tower_preset '')"}
        save_manifest(state)
        hooks.done("tower", "skipped: the verifier reads the random conv net")
        return
    from cover.backbones.tower import pretrain_tower

    tcfg = tower_config(cfg)
    folder = state.out / "tower"
    advance = hooks.stage("image tower", tcfg.steps)
    result = pretrain_tower(state.train, folder, tcfg, progress=lambda step, loss: advance(1))
    state.manifest["tower"] = {"dir": result.path, **dataclasses.asdict(result)}
    save_manifest(state)
    err = "n/a" if result.val_error is None else f"{result.val_error:.3f}"
    hooks.done("tower", f"{tcfg.steps} steps, held-out localisation error {err} (half-image units)")
