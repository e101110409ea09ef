"""Stage `data`: expert demos (or synthetic windows), the training rephrase bank and the held-out phrasings."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval.artifacts import write_config, write_json_atomic
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, save_manifest
from cover.eval.progress import Hooks, ticker
from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY


def _split_bank(full_bank: dict[str, list[str]], n_held: int) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """Training bank and held-out phrasings: the tail of each template's rephrases is never trained on."""
    bank, held = {}, {}
    for template, reps in full_bank.items():
        k = min(n_held, max(1, len(reps) // 4))
        bank[template], held[template] = reps[: len(reps) - k], reps[len(reps) - k :]
    return bank, held


def _sim_data(cfg: DemoConfig, folder: Path, hooks: Hooks) -> tuple[Any, Any, dict, dict, dict, dict]:
    """Expert demos of the training mix (policy / verifier data) and of the 7 evaluation tasks (held out)."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows
    from cover.eval.agents import load_redteam_instructions
    from cover.rephrase.bank import build_bank
    from cover.sim.tasks import TASKS

    roots = {"train": folder / "lerobot_train", "heldout": folder / "lerobot_heldout"}
    for name, episodes, split, seed, perturbation, grip, pick in (
        ("train", cfg.episodes, "train", cfg.seed, cfg.perturbation, cfg.grip_perturbation, cfg.counterfactual_pick),
        # unseen layouts of the 7 eval tasks, clean expert paths (the offline metrics score the expert's chunks)
        ("heldout", cfg.heldout_episodes, "eval", cfg.seed + 10_000, 0.0, 0.0, "random"),
    ):
        generate_dataset(
            roots[name], episodes, seed=seed, split=split, workers=2, perturbation=perturbation, overwrite=True,
            progress=ticker(hooks.stage(f"expert demos ({name})", episodes)), grip_perturbation=grip,
            counterfactual_pick=pick,  # type: ignore[arg-type]
        )
    train = load_windows(roots["train"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    heldout = load_windows(roots["heldout"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    bank = build_bank(train.tasks, n=cfg.bank_size, seed=cfg.seed)
    # test-time rephrases of the held-out templates (scaling analysis), from the same offline rephraser
    testtime = build_bank(heldout.tasks, n=cfg.testtime_rephrases, seed=cfg.seed + 1)
    trained = {r for reps in bank.values() for r in reps} | set(train.tasks)
    redteam = load_redteam_instructions()
    by_template = {TASKS[t].instruction: redteam[t]["red_team"] for t in TASKS if t in redteam}
    held = {}
    for template in heldout.tasks:
        unseen = [r for r in testtime.get(template, []) if r not in trained][: cfg.heldout_phrasings]
        held[template] = ([by_template[template]] if template in by_template else []) + unseen
    source = {"kind": "sim", "train_root": str(roots["train"]), "heldout_root": str(roots["heldout"])}
    return train, heldout, bank, held, testtime, source


def _verifier_extra(cfg: DemoConfig, folder: Path, train: Any, hooks: Hooks) -> tuple[Any, dict[str, Any]]:
    """`cfg.verifier_extra_episodes` more expert demos of the training mix, for the verifier only, keeping the
    windows of templates the policy data holds (the training mix is combinatorial: a template the policy data
    never drew has no bank rephrases)."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows

    root = folder / "lerobot_verifier_extra"
    generate_dataset(
        root, cfg.verifier_extra_episodes, seed=cfg.seed + 20_000, split="train", workers=2,
        perturbation=cfg.perturbation, overwrite=True, grip_perturbation=cfg.grip_perturbation,
        progress=ticker(hooks.stage("expert demos (verifier extra)", cfg.verifier_extra_episodes)),
        confusers=cfg.verifier_extra_confusers, counterfactual_pick=cfg.counterfactual_pick,  # type: ignore[arg-type]
    )
    extra = load_windows(root, DEFAULT_HISTORY, DEFAULT_CHUNK)
    kept = extra.of_templates(train.tasks)
    if not len(kept):
        raise ValueError(f"none of the {cfg.verifier_extra_episodes} verifier-extra episodes is of a template the "
                         f"policy data holds; raise episodes or verifier_extra_episodes")
    info = {"root": str(root), "generated_episodes": cfg.verifier_extra_episodes,
            "generated_windows": len(extra), "windows": len(kept),
            "episodes": int(len(np.unique(kept.episode)))}
    return kept, info


def _simpler_data(cfg: DemoConfig, folder: Path, hooks: Hooks) -> tuple[Any, Any, dict, dict, dict, dict]:
    """Expert demos on SIMPLER: training scenes (never an evaluation configuration) and, held out, the seven
    SIMPLER tasks' own episode configurations (`cover.sim.simpler.data`)."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows
    from cover.eval.agents import redteam_entry
    from cover.rephrase.bank import build_bank
    from cover.sim.simpler.env import use_asset_root
    from cover.sim.simpler.tasks import TASKS as SIMPLER_TASKS

    root = use_asset_root(cfg.simpler_assets or None)  # spawned workers inherit $MS_ASSET_DIR
    roots = {"train": folder / "lerobot_train", "heldout": folder / "lerobot_heldout"}
    for name, episodes, split, seed, noise in (
        ("train", cfg.episodes, "train", cfg.seed, cfg.expert_noise),
        ("heldout", cfg.heldout_episodes, "eval", cfg.seed + 10_000, 0.0),  # clean expert paths, as for "sim"
    ):
        generate_dataset(roots[name], episodes, seed=seed, split=split, workers=2, expert_noise=noise,
                         overwrite=True, progress=ticker(hooks.stage(f"SIMPLER expert demos ({name})", episodes)),
                         suite="simpler", scene_labels=cfg.simpler_scene_labels)
    train = load_windows(roots["train"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    heldout = load_windows(roots["heldout"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    bank = build_bank(train.tasks, n=cfg.bank_size, seed=cfg.seed)
    testtime = build_bank(heldout.tasks, n=cfg.testtime_rephrases, seed=cfg.seed + 1)
    trained = {r for reps in bank.values() for r in reps} | set(train.tasks)
    by_template = {t.instruction: redteam_entry(task)["red_team"] for task, t in SIMPLER_TASKS.items()}
    held = {}
    for template in heldout.tasks:
        unseen = [r for r in testtime.get(template, []) if r not in trained][: cfg.heldout_phrasings]
        held[template] = ([by_template[template]] if template in by_template else []) + unseen
    source = {"kind": "simpler", "assets": str(root), "train_root": str(roots["train"]),
              "heldout_root": str(roots["heldout"])}
    return train, heldout, bank, held, testtime, source


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Training and held-out windows plus the training rephrase bank and held-out phrasings."""
    folder = state.out / "data"
    if cfg.data_source == "synthetic":
        from cover.data import synthetic

        base = synthetic.preset(cfg.synthetic_preset)
        data = synthetic.make_synthetic(dataclasses.replace(base, seed=cfg.seed))
        full_bank = synthetic.rephrase_bank()
        bank, held = _split_bank(full_bank, cfg.heldout_phrasings)
        train, heldout = data.split_by_episode(cfg.heldout_fraction, seed=cfg.seed)
        testtime = full_bank
        source = {"kind": "synthetic", "preset": cfg.synthetic_preset}
    elif cfg.data_source == "simpler":
        train, heldout, bank, held, testtime, source = _simpler_data(cfg, folder, hooks)
    else:
        train, heldout, bank, held, testtime, source = _sim_data(cfg, folder, hooks)
    state.train, state.heldout, state.bank, state.heldout_phrasings = train, heldout, bank, held
    state.testtime_bank = testtime
    extra_info: dict[str, Any] = {}
    if cfg.verifier_extra_episodes:
        state.verifier_extra, extra_info = _verifier_extra(cfg, folder, train, hooks)
        state.verifier_extra.save(folder / "verifier_extra.npz")
        extra_info["file"] = str(folder / "verifier_extra.npz")
    train.save(folder / "train.npz")
    heldout.save(folder / "heldout.npz")
    write_json_atomic(folder / "rephrase_bank.json", bank)
    write_json_atomic(folder / "heldout_phrasings.json", held)
    write_json_atomic(folder / "testtime_rephrases.json", testtime)
    write_config(folder, {"demo": cfg, "source": source})
    state.manifest["data"] = {
        "source": source,
        "train": str(folder / "train.npz"),
        "heldout": str(folder / "heldout.npz"),
        "bank": str(folder / "rephrase_bank.json"),
        "heldout_phrasings": str(folder / "heldout_phrasings.json"),
        "testtime_rephrases": str(folder / "testtime_rephrases.json"),
        "train_windows": len(train),
        "heldout_windows": len(heldout),
        "train_episodes": int(len(np.unique(train.episode))),
        "heldout_episodes": int(len(np.unique(heldout.episode))),
        "train_templates": len(train.tasks),
        "bank_rephrases_per_template": float(np.mean([len(v) for v in bank.values()])) if bank else 0.0,
        **({"verifier_extra": extra_info} if extra_info else {}),
    }
    save_manifest(state)
    more = f", {extra_info['windows']} more for the verifier" if extra_info else ""
    hooks.done("data", f"{len(train)} training / {len(heldout)} held-out windows, {len(train.tasks)} templates{more}")
