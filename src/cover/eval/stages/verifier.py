"""Stage `verifier`: the CoVer verifier ensemble, trained with rephrase augmentation (paper §3.2, Alg. 1)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks
from cover.threads import torch_threads


def verifier_train_config(cfg: DemoConfig, **overrides: Any) -> Any:
    """The demo's verifier TrainConfig: the named preset, with the demo's sizes, cache and seed."""
    from cover.data.features import FeatureCacheConfig
    from cover.training.config import TrainConfig

    base = TrainConfig.preset(cfg.verifier_preset)
    fields = dict(
        negatives=cfg.negatives,
        ensemble_combine=cfg.ensemble_combine,
        history_dropout=cfg.verifier_history_dropout,
        grounding=cfg.verifier_grounding,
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
    if cfg.verifier_image_size:
        v = fields.get("verifier", base.verifier)
        fields["verifier"] = dataclasses.replace(
            v, backbone=dataclasses.replace(v.backbone, image_size=cfg.verifier_image_size)
        )
    tower = fields.pop("tower_dir", "")
    if tower:  # the pretrained image tower (stage `tower`) replaces the random conv net
        v = fields.get("verifier", base.verifier)
        fields["verifier"] = dataclasses.replace(v, backbone=dataclasses.replace(v.backbone, image_weights=str(tower)))
    return dataclasses.replace(base, **fields)


def with_state(tcfg: Any, data: Any) -> Any:
    """tcfg whose verifier reads the proprio state, sized from the data's `states` (N, S)."""
    if data.states.ndim != 2 or data.states.shape[1] < 1:
        raise ValueError(f"a verifier that reads the proprio state needs states (N, S) in the data, got "
                         f"{tuple(data.states.shape)}")
    return dataclasses.replace(tcfg, verifier=dataclasses.replace(tcfg.verifier, state_dim=int(data.states.shape[1])))


def split_for_verifier(cfg: DemoConfig, data: Any) -> tuple[Any, Any]:
    """(train, val): whole held-out templates (no val template or rephrase of it is trained on) or episodes."""
    if cfg.verifier_split == "template":
        n_templates = len(np.unique(data.task_index))
        return data.split_by_template(max(0.1, 2.5 / n_templates), seed=cfg.seed)
    n_eps = len(np.unique(data.episode))
    return data.split_by_episode(max(0.1, 2.5 / n_eps), seed=cfg.seed)  # >= 2 val episodes


def policy_samples_for(cfg: DemoConfig, state: DemoState, train: Any, hooks: Hooks) -> np.ndarray | None:
    """The base policy's own chunks at every verifier-training window, for the policy negatives."""
    if not cfg.negatives.policy:
        return None
    from cover.eval.manifest import load_policy
    from cover.training.negatives import sample_policy_chunks

    policy = load_policy(state, "base")
    advance = hooks.stage("policy samples (negatives)", len(train))
    return sample_policy_chunks(
        policy, train, cfg.policy_negative_samples, seed=cfg.seed + 5, progress=advance,
        rephrases=state.bank, rephrased=cfg.policy_negative_rephrased,
    )


VISITED_JOB = 25  # training-mix rollouts per collection job


def _collect_job(job: tuple[str, dict[str, list[str]], Any, int, int]) -> Any:
    """One collection job in a worker process: rollouts first .. first + count - 1 (`collect_training_visited`)."""
    from cover.eval.visited import collect_training_visited
    from cover.policies.flow import FlowPolicy

    policy_dir, bank, vcfg, first, count = job
    with torch_threads(1):  # one per worker; run in this process (one worker), the caller's count comes back
        policy = FlowPolicy.from_pretrained(policy_dir)
        return collect_training_visited(policy, bank, dataclasses.replace(vcfg, episodes=count), first=first)


def collect_training_states(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> Any:
    """The base policy's own states on the training mix (`cfg.verifier_visited` rollouts), in jobs of
    VISITED_JOB rollouts over `policy_workers` processes; each rollout has its own seeds, so the records do not
    depend on the worker count. Saved as verifier/train_visited.npz."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from cover.data.generate import in_order
    from cover.eval.visited import concat_visited

    vcfg = cfg.verifier_visited
    assert vcfg is not None
    policy_dir = state.manifest["policies"]["base"]["dir"]
    jobs = [(policy_dir, state.bank, vcfg, first, min(VISITED_JOB, vcfg.episodes - first))
            for first in range(0, vcfg.episodes, VISITED_JOB)]
    advance = hooks.stage("policy states (training mix)", vcfg.episodes)
    parts = []
    workers = max(1, cfg.policy_workers)
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) if workers > 1 else None
    try:
        for part in (in_order(pool, _collect_job, jobs, 2 * workers) if pool else map(_collect_job, jobs)):
            parts.append(part)
            advance(len(set(part.episode.tolist())))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    visited = concat_visited(parts)
    visited.save(state.out / "verifier" / "train_visited.npz")
    return visited


def with_visited(
    cfg: DemoConfig, state: DemoState, train: Any, val: Any, samples: np.ndarray | None, hooks: Hooks
) -> tuple[Any, np.ndarray | None, dict[str, Any]]:
    """`train` (and its policy samples) followed by windows at the base policy's own training-mix states
    (`cover.training.visited`), none of a validation template; unchanged when `cfg.verifier_visited` is None."""
    if cfg.verifier_visited is None:
        return train, samples, {}
    from cover.training.visited import add_visited

    visited = collect_training_states(cfg, state, hooks)
    joined, joined_samples, added = add_visited(train, val, samples, [visited])
    rollouts = len(np.unique(visited.episode))
    info = {"file": str(state.out / "verifier" / "train_visited.npz"), "rollouts": rollouts,
            "decisions": len(visited), "windows": added, "expert_windows": len(train)}
    return joined, joined_samples, info


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The CoVer verifier ensemble, trained with rephrase augmentation (paper §3.2, Alg. 1)."""
    from cover.eval.manifest import verifier_windows
    from cover.training.trainer import train_verifier

    tcfg = verifier_train_config(cfg, tower_dir=state.manifest.get("tower", {}).get("dir", ""))
    train, val = split_for_verifier(cfg, verifier_windows(state, dagger=cfg.verifier_dagger))
    if cfg.verifier_proprio:
        tcfg = with_state(tcfg, train)
    import torch

    with torch_threads(cfg.verifier_threads):  # the only job running: fixed, recorded count (0 = the demo's)
        threads = torch.get_num_threads()
        samples = policy_samples_for(cfg, state, train, hooks)
        train, samples, visited = with_visited(cfg, state, train, val, samples, hooks)
        folder = state.out / "verifier"
        advance = hooks.stage("verifier ensemble", tcfg.steps * tcfg.ensemble)
        result = train_verifier(
            tcfg, train, val, state.bank, folder, on_step=lambda info: advance(1), policy_samples=samples
        )
    state.manifest["verifier"] = {
        "dir": result.verifier_dir,
        "training": result.to_dict(),
        "train_config": str(folder / "train_config.json"),
        "steps": tcfg.steps,
        "batch_size": tcfg.batch_size,
        "ensemble": tcfg.ensemble,
        "preset": cfg.verifier_preset,
        "negatives": dataclasses.asdict(tcfg.negatives),
        "grounding": tcfg.grounding,
        "ensemble_combine": tcfg.ensemble_combine,
        "tower": tcfg.verifier.backbone.image_weights,
        "split": cfg.verifier_split,
        "dagger_windows": int(state.dagger.template_mask(state.train.tasks).sum()) if cfg.verifier_dagger else 0,
        "train_windows": len(train),
        "val_windows": len(val),
        "threads": threads,
        **({"visited": visited} if visited else {}),
    }
    save_manifest(state)
    top1 = "n/a" if result.val_top1 is None else f"{100 * result.val_top1:.1f}%"
    hooks.done(
        "verifier",
        f"{tcfg.ensemble} member(s), {result.train_pairs} pairs, val top-1 {top1} (pool {result.val_pool}, "
        f"{cfg.verifier_split}-held-out)",
    )
