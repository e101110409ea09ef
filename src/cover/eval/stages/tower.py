"""Stage `tower`: pretrain the embedded image tower on the training mix's object labels (`cover.backbones.tower`),
so the verifier reads frozen features that know what and where things are, as SigLIP2's do in the paper (§3.2).
Only training-mix frames are used; the evaluation layouts are never seen.

It needs only the training demos and one thread, so in a full run it trains beside the two policies, a third
process on the core time they leave (`job`, `Stage.beside`); `--from-stage tower` trains it here."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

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


def _pretrain(train: Any, folder: Any, tcfg: Any, progress: Callable[[int], None]) -> dict:
    """Pretrain on the training windows `train`; the manifest's summary (the result and its seconds).
    `progress(step)` gets the steps done so far."""
    from cover.backbones.tower import pretrain_tower

    t0 = time.perf_counter()
    result = pretrain_tower(train, folder, tcfg, progress=lambda step, loss: progress(step))
    return {**dataclasses.asdict(result), "seconds": time.perf_counter() - t0}


def _pretrain_job(train_path: str, folder: str, tcfg: Any, threads: int, progress: Callable[[int], None]) -> dict:
    """The tower's training in a process of its own (`policies.Job`): the training demos from disk, the demo's
    thread count, so the weights are those `run` trains in the demo's process."""
    import torch

    from cover.data.windows import WindowDataset

    torch.set_num_threads(threads)
    return _pretrain(WindowDataset.load(train_path), folder, tcfg, progress)


def job(cfg: DemoConfig, state: DemoState) -> Any:
    """The pretraining as a job to run beside the policies (`Stage.beside`); None without a tower preset."""
    if not cfg.tower_preset:
        return None
    import torch

    from cover.eval.stages.policies import Job

    tcfg = tower_config(cfg)
    args = (state.manifest["data"]["train"], str(state.out / "tower"), tcfg, torch.get_num_threads())
    return Job("image tower", tcfg.steps, _pretrain_job, args)


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Pretrain (or, with tower_preset "", skip: the verifier then keeps the random conv net); where the tower
    trained beside the policies already, record it."""
    if not cfg.tower_preset:
        state.manifest["tower"] = {"dir": "", "note": "random conv net (tower_preset '')"}
        save_manifest(state)
        hooks.done("tower", "skipped: the verifier reads the random conv net")
        return
    tcfg = tower_config(cfg)
    summary = state.beside_done.pop("tower", None)
    beside = summary is not None
    if summary is None:
        advance, seen = hooks.stage("image tower", tcfg.steps), [0]

        def progress(step: int) -> None:
            advance(step - seen[0])
            seen[0] = step

        summary = _pretrain(state.train, state.out / "tower", tcfg, progress)
    state.manifest["tower"] = {"dir": summary["path"], **summary, **({"trained_beside": "policies"} if beside else {})}
    save_manifest(state)
    err = "n/a" if summary["val_error"] is None else f"{summary['val_error']:.3f}"
    where = f", beside the policies in {summary['seconds']:.0f} s" if beside else ""
    hooks.done("tower", f"{tcfg.steps} steps{where}, held-out localisation error {err} (half-image units)")
