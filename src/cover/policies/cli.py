"""`cover train policy`: train the embedded flow policy (π0, or π0 (rephrase) with --rephrase-bank)."""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY


@dataclass(frozen=True)
class TrainPolicyArgs:
    """Train a flow-matching base policy on a LeRobot v3.0 dataset folder."""

    data: Path  # LeRobot v3.0 dataset folder (e.g. written by `cover data generate`)
    out: Path  # checkpoint directory to write (config.json + model.safetensors)
    # more LeRobot datasets trained on with it, e.g. DAgger episodes (`cover data generate --driver POLICY`)
    extra_data: tuple[Path, ...] = ()
    rephrase_bank: Path | None = None  # JSON {template: [rephrases]}: trains "π0 (rephrase)"
    preset: Literal["tiny", "quick", "default"] = "default"  # PolicyTrainConfig preset
    steps: int | None = None  # override the preset's optimizer steps
    seed: int | None = None  # override the preset's seed
    device: str | None = None  # override the preset's torch device
    num_threads: int | None = None  # torch CPU threads while training (1 avoids stalls on a shared CPU)
    history: int = DEFAULT_HISTORY  # action-history steps C when reading windows
    chunk: int = DEFAULT_CHUNK  # chunk steps T (the policy predicts T actions)


def train_policy(argv: list[str]) -> None:
    args = tyro.cli(TrainPolicyArgs, args=argv)
    from tqdm import tqdm

    from cover.data.lerobot import load_windows
    from cover.policies.training import TRAIN_PRESETS, load_rephrase_bank
    from cover.policies.training import train_policy as run

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    overrides = {
        k: getattr(args, k)
        for k in ("steps", "seed", "device", "num_threads")
        if getattr(args, k) is not None
    }
    cfg = dataclasses.replace(TRAIN_PRESETS[args.preset], **overrides)
    bank = load_rephrase_bank(args.rephrase_bank) if args.rephrase_bank else None
    data = load_windows(args.data, args.history, args.chunk)
    if args.extra_data:
        from cover.data.windows import concat_windows

        data = concat_windows([data, *(load_windows(root, args.history, args.chunk) for root in args.extra_data)])
    with tqdm(total=cfg.steps, desc="policy", unit="step") as bar:

        def progress(step: int, total: int, loss: float) -> None:
            bar.update(step - bar.n)
            bar.set_postfix(loss=f"{loss:.4f}")

        result = run(cfg, data, args.out, rephrase_bank=bank, progress=progress)
    summary = {k: v for k, v in result.to_dict().items() if k != "loss_curve"}
    print(json.dumps(summary, indent=2))
