"""Stage `policies`: the base policy (templates only) and the instruction-augmented one ("π0 (rephrase)").

Each trains a fixed number of steps (the preset's or `DemoConfig.policy_steps`), never to a wall-clock budget,
so the same seed and thread count give the same weights however busy the machine is. With
`policy_workers = 2` the two train at once, each in its own process with `torch_threads` threads (the same
weights as one after the other: each run depends only on its config and data).

Jobs of later stages that need only the training demos may join the two processes as a third
(`DemoState.beside`, filled by `pipeline.run_demo` from `Stage.beside`): the tower pretrains here, on the core
time the two single-threaded policy runs leave, with the same weights as in a stage of its own.

With `policy_dagger_rounds` > 0 both train on the expert demos plus DAgger windows (Ross et al., 2011): each round
trains a driver base policy on the data so far, lets it execute a share of the chunks of new training-mix episodes
and keeps the scripted expert's chunk from every frame those episodes reach as the label (`cover data generate
--driver`). The base policy then learns what to do at the states its own mistakes lead to, which expert demos
alone never show it (docs/results.md, "DAgger for the base policy").
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import queue
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, policy_windows, save_manifest
from cover.eval.progress import Hooks, ticker
from cover.threads import torch_threads
from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

DAGGER_SEED = 30_000  # DAgger round r generates its episodes with seed + DAGGER_SEED + r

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


def _load_windows(paths: list[str]) -> Any:
    """The windows of the saved datasets `paths`, in order (the expert demos, then the DAgger rounds')."""
    from cover.data.windows import WindowDataset, concat_windows

    parts = [WindowDataset.load(p) for p in paths]
    return parts[0] if len(parts) == 1 else concat_windows(parts)


@dataclass(frozen=True)
class Job:
    """A run for a spawned process of its own: `target(*args, progress=advance_to)` returns a picklable summary;
    `advance_to(step)` reports the steps done so far."""

    name: str  # progress-bar label; the summary lands under it
    steps: int
    target: Callable[..., Any]
    args: tuple[Any, ...]


def _train_policy_job(tcfg: Any, train_paths: list[str], folder: str, bank: Any,
                      progress: Callable[[int], None]) -> None:
    from cover.policies.training import train_policy

    train_policy(tcfg, _load_windows(train_paths), folder, rephrase_bank=bank,
                 progress=lambda step, total, loss: progress(step))


def _run_job(job: Job, messages: Any) -> None:
    """Body of a training process: progress and the outcome go back through `messages`."""
    try:
        def progress(step: int) -> None:
            if step % PROGRESS_EVERY == 0 or step == job.steps:
                messages.put(("step", job.name, step))

        messages.put(("done", job.name, job.target(*job.args, progress=progress)))
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        messages.put(("error", job.name, traceback.format_exc()))


def run_jobs(jobs: list[Job], hooks: Hooks, on_done: Callable[[str, Any], None]) -> None:
    """Every job in a spawned process of its own, all at once; `on_done(name, summary)` as each one finishes. A
    failed job raises, and the others are stopped at once."""
    ctx = mp.get_context("spawn")  # fresh interpreters: no forked torch state
    messages = ctx.Queue()
    advance, seen = {}, {}
    procs = []
    for job in jobs:
        advance[job.name], seen[job.name] = hooks.stage(job.name, job.steps), 0
        procs.append(ctx.Process(target=_run_job, args=(job, messages), name=f"cover-{job.name.replace(' ', '-')}"))
    for p in procs:
        p.start()
    pending = {job.name for job in jobs}
    finished = False
    try:
        while pending:
            try:
                kind, name, payload = messages.get(timeout=5.0)
            except queue.Empty:
                dead = [p.name for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"training process(es) {dead} died without a report") from None
                continue
            if kind == "step":
                advance[name](payload - seen[name])
                seen[name] = payload
            elif kind == "error":
                raise RuntimeError(f"{name} failed:\n{payload}")
            else:
                pending.discard(name)
                on_done(name, payload)
        finished = True
    finally:
        for p in procs:
            if not finished:  # a job failed (or the caller was interrupted): the others' results are not wanted
                p.terminate()
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()


def _train_parallel(
    jobs: list[tuple[str, Any]], tcfg: Any, state: DemoState, train_paths: list[str], hooks: Hooks
) -> None:
    """The policies at once, one process each, with the jobs later stages left in `state.beside`."""
    policy_jobs = [Job(f"policy {name}", tcfg.steps, _train_policy_job,
                       (tcfg, train_paths, str(state.out / "policies" / name), bank)) for name, bank in jobs]
    beside = {job.name: stage for stage, job in state.beside.items()}

    def on_done(label: str, summary: Any) -> None:
        if label in beside:
            state.beside_done[beside[label]] = summary
        else:
            _record(state, label.removeprefix("policy "), hooks)

    run_jobs(policy_jobs + list(state.beside.values()), hooks, on_done)


def _record(state: DemoState, name: str, hooks: Hooks) -> None:
    folder = state.out / "policies" / name
    result = json.loads((Path(folder) / "config.json").read_text())["training"]
    state.manifest.setdefault("policies", {})[name] = {"dir": str(folder), "training": result}
    save_manifest(state)
    hooks.done(f"policy {name}", f"{result['steps']} steps in {result['seconds']:.0f} s, held-out MSE {result['val_mse']:.3f}")


def _dagger(cfg: DemoConfig, state: DemoState, hooks: Hooks, tcfg: Any) -> dict[str, Any]:
    """`cfg.policy_dagger_rounds` DAgger rounds: per round a driver base policy trained (fixed steps) on the expert
    demos and the earlier rounds' windows drives `policy_dagger_episodes` expert-labelled training-mix episodes.
    Sets `state.dagger` (every round's windows, saved to data/dagger.npz) and returns the manifest record."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows
    from cover.data.windows import concat_windows
    from cover.policies.training import train_policy

    episodes = cfg.policy_dagger_episodes or cfg.episodes
    rounds, parts = [], []
    for r in range(cfg.policy_dagger_rounds):
        driver = state.out / "policies" / f"dagger_driver_{r}"
        advance = hooks.stage(f"DAgger driver policy (round {r})", tcfg.steps)
        data = concat_windows([state.train, *parts]) if parts else state.train
        train_policy(tcfg, data, driver, rephrase_bank=None, progress=lambda s, t, loss, adv=advance: adv(1))
        training = json.loads((driver / "config.json").read_text())["training"]
        root = state.out / "data" / f"lerobot_dagger_{r}"
        seed = cfg.seed + DAGGER_SEED + r
        generate_dataset(
            root, episodes, seed=seed, split="train", workers=2, perturbation=cfg.perturbation, overwrite=True,
            driver=driver, driver_share=cfg.policy_dagger_share, grip_perturbation=cfg.grip_perturbation,
            counterfactual_pick=cfg.counterfactual_pick,  # type: ignore[arg-type]
            progress=ticker(hooks.stage(f"DAgger episodes (round {r})", episodes)),
        )
        windows = load_windows(root, DEFAULT_HISTORY, DEFAULT_CHUNK)
        parts.append(windows)
        rounds.append({"driver": str(driver), "driver_training": training, "root": str(root), "seed": seed,
                       "episodes": episodes, "windows": len(windows), "trained_on_windows": len(data)})
        hooks.done(f"DAgger round {r}", f"driver {training['steps']} steps on {len(data)} windows; "
                   f"{episodes} episodes, {len(windows)} expert-labelled windows")
    state.dagger = concat_windows(parts) if len(parts) > 1 else parts[0]
    path = state.out / "data" / "dagger.npz"
    state.dagger.save(path)
    return {"rounds": rounds, "share": cfg.policy_dagger_share, "file": str(path), "windows": len(state.dagger)}


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The base policy (templates only) and the instruction-augmented one ("π0 (rephrase)"), after any DAgger
    rounds on the data both train on."""
    import torch

    from cover.policies.training import train_policy

    tcfg = train_config(cfg, torch.get_num_threads())  # the demo's resolved thread count (pipeline.run_demo)
    state.manifest["policies"] = {}
    state.manifest.pop("dagger", None)
    state.dagger = None
    train_paths = [state.manifest["data"]["train"]]
    dagger = None
    if cfg.policy_dagger_rounds:
        # a driver trains alone: on the cores the two policies share later (a fixed count, so fixed weights)
        with torch_threads(torch.get_num_threads() * max(1, cfg.policy_workers)):
            dagger = _dagger(cfg, state, hooks, train_config(cfg, torch.get_num_threads()))
        train = policy_windows(state)
        train_paths.append(dagger["file"])  # each process joins the two files: no third copy on disk
        dagger["policy_data"] = train_paths
    else:
        train = state.train
    jobs = [("base", None), ("inst_aug", state.bank)]
    if cfg.policy_workers > 1:
        _train_parallel(jobs, tcfg, state, train_paths, hooks)
    else:
        # one after the other in this process: later stages' jobs are left undone and run in their own stages
        for name, bank in jobs:
            advance = hooks.stage(f"policy {name}", tcfg.steps)
            train_policy(tcfg, train, state.out / "policies" / name, rephrase_bank=bank,
                         progress=lambda s, t, loss, adv=advance: adv(1))
            _record(state, name, hooks)
    state.manifest["policies"] = {name: state.manifest["policies"][name] for name, _ in jobs}  # fixed order
    if dagger:
        state.manifest["dagger"] = dagger
    save_manifest(state)
