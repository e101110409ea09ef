"""`cover data rephrase-bank`: the offline rephrase bank and its k-means curated subsets."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from cover.atomic import write_text_atomic


@dataclass(frozen=True)
class BankConfig:
    """Build N rephrases per template instruction, then curate subsets by k-means over MiniLM embeddings."""

    out: str  # bank JSON to write; curated subsets go next to it as <stem>.<size>.json
    n: int = 128  # rephrases per instruction (paper appendix: 128)
    sizes: tuple[int, ...] = (8, 16, 32, 64)  # curated subset sizes (paper: 8x/16x/32x/64x); empty = none
    seed: int = 0  # rephrase sampling and k-means seed
    templates: tuple[str, ...] = field(default_factory=tuple)  # instructions; empty = every training/eval template
    dataset: str | None = None  # or: take the instructions from this LeRobot dataset's tasks


def _write_json(path: Path, data: object) -> None:
    write_text_atomic(path, json.dumps(data, indent=1))


def _default_templates() -> list[str]:
    from cover.sim.tasks import EVAL_TASKS, TRAIN_COMBINATIONS, instruction_for

    out = [instruction_for(target, receiver) for target, receiver in TRAIN_COMBINATIONS]
    out += [t.instruction for t in EVAL_TASKS]
    return list(dict.fromkeys(out))


def build_bank(argv: list[str]) -> None:
    from tqdm import tqdm

    from cover.rephrase.bank import SceneRephraser
    from cover.rephrase.curate import curate

    cfg = tyro.cli(BankConfig, args=argv)
    if cfg.templates:
        templates = list(cfg.templates)
    elif cfg.dataset:
        from cover.data.lerobot import read_meta

        templates = read_meta(cfg.dataset).tasks
    else:
        templates = _default_templates()
    rephraser = SceneRephraser()
    bank = {t: rephraser.rephrase(t, cfg.n, seed=cfg.seed) for t in tqdm(templates, desc="rephrasing", unit="instr")}
    out = Path(cfg.out)
    _write_json(out, bank)
    print(f"wrote {out} ({len(bank)} instructions, {sum(map(len, bank.values()))} rephrases)")
    if cfg.sizes:
        for size, sub in curate(bank, cfg.sizes, seed=cfg.seed).items():
            path = out.with_name(f"{out.stem}.{size}.json")
            _write_json(path, sub)
            print(f"wrote {path}")
