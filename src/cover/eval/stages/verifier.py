"""Stage `verifier`: the CoVer verifier ensemble, trained with rephrase augmentation (paper §3.2, Alg. 1)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks


def verifier_train_config(cfg: DemoConfig, **overrides: Any) -> Any:
    """The demo's verifier TrainConfig: the named preset, with the demo's sizes, cache and seed."""
    from cover.data.features import FeatureCacheConfig
    from cover.training.config import TrainConfig

    base = TrainConfig.preset(cfg.verifier_preset)
    fields = dict(
        steps=cfg.verifier_steps,
        batch_size=cfg.verifier_batch_size,
        warmup_steps=min(base.warmup_steps, max(1, cfg.verifier_steps // 10)),
        ensemble=cfg.ensemble,
        seed=cfg.seed,
        tensorboard=False,
        checkpoint_every=0,
        resume=False,
        device="cpu",
        cache=FeatureCacheConfig(root=str(Path(cfg.out) / "feature_cache")),
    )
    fields.update(overrides)
    if "verifier_size" in fields:
        from cover.verifier import VerifierConfig

        size = fields.pop("verifier_size")
        v = VerifierConfig.preset(size)
        v = dataclasses.replace(v, backbone=dataclasses.replace(v.backbone, image_size=base.verifier.backbone.image_size))
        fields["verifier"] = v
    return dataclasses.replace(base, **fields)


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The CoVer verifier ensemble, trained with rephrase augmentation (paper §3.2, Alg. 1)."""
    from cover.training.trainer import train_verifier

    tcfg = verifier_train_config(cfg)
    n_eps = len(np.unique(state.train.episode))
    train, val = state.train.split_by_episode(max(0.1, 2.5 / n_eps), seed=cfg.seed)  # >= 2 val episodes
    folder = state.out / "verifier"
    advance = hooks.stage("verifier ensemble", tcfg.steps * tcfg.ensemble)
    result = train_verifier(tcfg, train, val, state.bank, folder, on_step=lambda info: advance(1))
    state.manifest["verifier"] = {
        "dir": result.verifier_dir,
        "training": result.to_dict(),
        "train_config": str(folder / "train_config.json"),
        "steps": tcfg.steps,
        "batch_size": tcfg.batch_size,
        "ensemble": tcfg.ensemble,
        "preset": cfg.verifier_preset,
    }
    save_manifest(state)
    top1 = "n/a" if result.val_top1 is None else f"{100 * result.val_top1:.1f}%"
    hooks.done("verifier", f"{tcfg.ensemble} member(s), {result.train_pairs} pairs, val top-1 {top1} (pool {result.val_pool})")
