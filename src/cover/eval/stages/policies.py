"""Stage `policies`: the base policy (templates only) and the instruction-augmented one ("π0 (rephrase)").

Each trains a fixed number of steps (the preset's or `DemoConfig.policy_steps`), never to a wall-clock budget,
so the same seed and thread count give the same weights however busy the machine is. With
`policy_workers = 2` the two train at once, each in its own process with `torch_threads` threads (the same
weights as one after the other: each run depends only on its config and data).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import queue
import traceback
from pathlib import Path
from typing import Any

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks

PROGRESS_EVERY = 10  # steps between progress messages from a training process


def train_config(cfg: DemoConfig, threads: int) -> Any:
    """The demo's PolicyTrainConfig: the named preset with the demo's seed and steps, `threads` torch threads."""
    from cover.policies.training import TRAIN_PRESETS

    if cfg.policy_preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown policy preset {cfg.policy_preset!r}; choose from {sorted(TRAIN_PRESETS)}")
    base = TRAIN_PRESETS[cfg.policy_preset]
    return dataclasses.replace(
        base, seed=cfg.seed, steps=cfg.policy_steps or base.steps, num_threads=threads
    )


def _train_in_process(name: str, tcfg: Any, train_path: str, folder: str, bank: Any, messages: Any) -> None:
    """Body of a training process: progress and the outcome go back through `messages`."""
    try:
        from cover.data.windows import WindowDataset
        from cover.policies.training import train_policy

        def progress(step: int, total: int, loss: float) -> None:
            if step % PROGRESS_EVERY == 0 or step == total:
                messages.put(("step", name, step))

        train_policy(tcfg, WindowDataset.load(train_path), folder, rephrase_bank=bank, progress=progress)
        messages.put(("done", name, None))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        messages.put(("error", name, traceback.format_exc()))


def _train_parallel(jobs: list[tuple[str, Any]], tcfg: Any, state: DemoState, hooks: Hooks) -> None:
    ctx = mp.get_context("spawn")  # fresh interpreters: no forked torch state
    messages = ctx.Queue()
    advance, seen = {}, {}
    procs = []
    for name, bank in jobs:
        advance[name], seen[name] = hooks.stage(f"policy {name}", tcfg.steps), 0
        folder = str(state.out / "policies" / name)
        args = (name, tcfg, state.manifest["data"]["train"], folder, bank, messages)
        procs.append(ctx.Process(target=_train_in_process, args=args, name=f"cover-policy-{name}"))
    for p in procs:
        p.start()
    pending = {name for name, _ in jobs}
    try:
        while pending:
            try:
                kind, name, payload = messages.get(timeout=5.0)
            except queue.Empty:
                dead = [p.name for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"policy training process(es) {dead} died without a report") from None
                continue
            if kind == "step":
                advance[name](payload - seen[name])
                seen[name] = payload
            elif kind == "error":
                raise RuntimeError(f"training policy {name!r} failed:\n{payload}")
            else:
                pending.discard(name)
                _record(state, name, hooks)
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()


def _record(state: DemoState, name: str, hooks: Hooks) -> None:
    folder = state.out / "policies" / name
    result = json.loads((Path(folder) / "config.json").read_text())["training"]
    state.manifest.setdefault("policies", {})[name] = {"dir": str(folder), "training": result}
    save_manifest(state)
    hooks.done(f"policy {name}", f"{result['steps']} steps in {result['seconds']:.0f} s, held-out MSE {result['val_mse']:.3f}")


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The base policy (templates only) and the instruction-augmented one ("π0 (rephrase)")."""
    import torch

    from cover.policies.training import train_policy

    tcfg = train_config(cfg, torch.get_num_threads())  # the demo's resolved thread count (pipeline.run_demo)
    jobs = [("base", None), ("inst_aug", state.bank)]
    state.manifest["policies"] = {}
    if cfg.policy_workers > 1:
        _train_parallel(jobs, tcfg, state, hooks)
        state.manifest["policies"] = {name: state.manifest["policies"][name] for name, _ in jobs}  # fixed order
        save_manifest(state)
        return
    for name, bank in jobs:
        advance = hooks.stage(f"policy {name}", tcfg.steps)
        train_policy(tcfg, state.train, state.out / "policies" / name, rephrase_bank=bank,
                     progress=lambda s, t, loss, adv=advance: adv(1))
        _record(state, name, hooks)
