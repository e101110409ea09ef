"""Verifier scaling sweeps (paper §4.1, Fig. 4) on the demo's data: `cover eval sweeps`, not a default stage."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval import offline as off
from cover.eval import sweeps as sw
from cover.eval.artifacts import write_config, write_json_atomic
from cover.eval.demo_config import PAPER_NEGATIVES, PRESETS, QUICK, DemoConfig
from cover.eval.manifest import MANIFEST, DemoState, state_from_manifest
from cover.eval.progress import Hooks
from cover.eval.stages.offline import heldout_instructions
from cover.eval.stages.verifier import verifier_train_config


def curated_banks(templates: list[str], sizes: tuple[int, ...], seed: int = 0) -> dict[int, dict[str, list[str]]]:
    """{size: bank} of k-means-curated subsets of one large offline bank (paper appendix: 8x..64x).

    Templates whose rephraser yields fewer distinct rephrases than a size keep all of theirs at that size.
    """
    from cover.rephrase.bank import build_bank
    from cover.rephrase.curate import curate, minilm_embedder

    big = build_bank(templates, n=max(sizes), seed=seed)
    embed = minilm_embedder()
    out: dict[int, dict[str, list[str]]] = {int(s): {} for s in sizes}
    for size in sizes:
        rich = {t: r for t, r in big.items() if len(set(r)) > size}
        picked = curate(rich, (size,), embed, seed)[int(size)] if rich else {}
        for t, reps in big.items():
            out[int(size)][t] = picked.get(t, list(dict.fromkeys(reps))[:size])
    return out


def sweeps_run(state: DemoState, cfg: sw.SweepConfig, folder: Path, base: DemoConfig, hooks: Hooks | None = None,
               seed: int = 0) -> dict[str, list[tuple[Any, float]]]:
    """Fig. 4 at embedded scale: held-out top-1 retrieval (held-out phrasing) vs each scaling axis."""
    from cover.ensemble import VerifierEnsemble
    from cover.training.trainer import train_verifier
    from cover.verifier import Verifier

    hooks = hooks or Hooks()
    n_eps = len(np.unique(state.train.episode))
    train, val = state.train.split_by_episode(max(0.1, 2.5 / n_eps), seed=seed)
    banks = curated_banks(train.tasks, cfg.multiplicities, seed) if "multiplicity" in cfg.axes else {}
    instructions = heldout_instructions(state.heldout, state.heldout_phrasings, seed + 3)
    pool = min(64, len(state.heldout))
    count = [0]

    def train_one(axis: str, value: Any, member_seed: int) -> Any:
        # the paper's axes (Fig. 4) with its in-batch negatives only, over the demo's image tower
        over: dict[str, Any] = {
            "ensemble": 1, "seed": seed + member_seed, "steps": cfg.base_steps, "batch_size": cfg.base_batch_size,
            "negatives": PAPER_NEGATIVES, "tower_dir": state.manifest.get("tower", {}).get("dir", ""),
        }
        bank = state.bank
        if axis == "multiplicity":
            bank = banks[int(value)]
        elif axis == "model_size":
            over["verifier_size"] = value
        elif axis == "batch_size":
            over["batch_size"] = int(value)
        elif axis == "epochs":
            from cover.data.augment import rephrase_pairs

            pairs = len(rephrase_pairs(train, bank, None))
            over["steps"] = max(1, round(int(value) * pairs / cfg.base_batch_size))
        count[0] += 1
        tcfg = verifier_train_config(base, **over)
        run_dir = folder / "runs" / f"{axis}-{value}-s{member_seed}"
        result = train_verifier(tcfg, train, val, bank, run_dir)
        return Verifier.from_pretrained(result.verifier_dir)

    def evaluate(verifier: Any) -> float:
        verifier.eval()
        return off.retrieval_accuracy(verifier, state.heldout, instructions, pool, seed)

    advance = hooks.stage("verifier sweeps", len(cfg.axes))
    result = sw.run_sweeps(
        cfg, train_one, evaluate, lambda members: VerifierEnsemble.from_verifiers(list(members)),
        progress=lambda _axis: advance(1),
    )
    write_json_atomic(folder / "sweeps.json", result)
    write_config(folder, {"sweeps": cfg, "demo": base, "pool": pool})
    sw.plot_sweeps(result, folder / "sweeps.png", chance=1.0 / pool)
    return result


def sweeps_from_manifest(manifest: dict[str, Any], cfg: sw.SweepConfig, out: str | Path, seed: int = 0,
                         base: DemoConfig | None = None) -> dict[str, list[tuple[Any, float]]]:
    state = state_from_manifest(manifest)
    base = base or PRESETS.get(manifest.get("preset", "quick"), QUICK)
    base = dataclasses.replace(base, out=str(state.out))
    result = sweeps_run(state, cfg, Path(out), base, seed=seed)
    manifest["sweeps"] = {"json": str(Path(out) / "sweeps.json"), "plot": str(Path(out) / "sweeps.png")}
    write_json_atomic(state.out / MANIFEST, manifest)
    return result
