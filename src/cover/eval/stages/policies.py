"""Stage `policies`: the base policy (templates only) and the instruction-augmented one ("π0 (rephrase)")."""

from __future__ import annotations

import dataclasses

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The base policy (templates only) and the instruction-augmented one ("π0 (rephrase)")."""
    from cover.policies.training import TRAIN_PRESETS, train_policy

    if cfg.policy_preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown policy preset {cfg.policy_preset!r}; choose from {sorted(TRAIN_PRESETS)}")
    base = TRAIN_PRESETS[cfg.policy_preset]
    tcfg = dataclasses.replace(
        base, time_limit_s=cfg.policy_time_limit_s, seed=cfg.seed, steps=cfg.policy_steps or base.steps
    )
    state.manifest["policies"] = {}
    for name, bank in (("base", None), ("inst_aug", state.bank)):
        folder = state.out / "policies" / name
        advance = hooks.stage(f"policy {name}", tcfg.steps)
        result = train_policy(tcfg, state.train, folder, rephrase_bank=bank, progress=lambda s, t, loss, adv=advance: adv(1))
        state.manifest["policies"][name] = {"dir": str(folder), "training": result.to_dict()}
        save_manifest(state)
        hooks.done(f"policy {name}", f"{result.steps} steps in {result.seconds:.0f} s, held-out MSE {result.val_mse:.3f}")
