"""`cover train tower`: pretrain the embedded image tower on a generated dataset's privileged object labels."""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro


@dataclass(frozen=True)
class TrainTowerArgs:
    """Pretrain the image tower (cover.backbones.tower) on training-mix frames; name the result in
    `BackboneConfig.image_weights` to use it in a verifier."""

    data: Path  # LeRobot v3.0 dataset (from `cover data generate`) or WindowDataset .npz with object labels
    out: Path  # output folder: config.json + model.safetensors
    preset: Literal["debug", "quick", "demo", "default"] = "default"  # cover.backbones.tower.PRESETS key
    steps: int | None = None  # optimizer steps (fixed budget)
    batch_size: int | None = None  # frames per step
    image_size: int | None = None  # must match the verifier backbone's image_size
    seed: int | None = None  # init and batch order
    num_threads: int | None = None  # torch CPU threads


def train_tower(argv: list[str]) -> None:
    args = tyro.cli(TrainTowerArgs, args=argv)
    import torch
    from tqdm import tqdm

    from cover.backbones.tower import PRESETS, pretrain_tower
    from cover.training.sources import load_source

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.num_threads is not None:
        torch.set_num_threads(args.num_threads)
    overrides = {k: getattr(args, k) for k in ("steps", "batch_size", "image_size", "seed") if getattr(args, k) is not None}
    cfg = dataclasses.replace(PRESETS[args.preset], **overrides)
    data = load_source(str(args.data), 1, 1)
    with tqdm(total=cfg.steps, desc="tower", unit="step") as bar:

        def progress(step: int, loss: float) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}")

        result = pretrain_tower(data, args.out, cfg, progress=progress)
    print(json.dumps(dataclasses.asdict(result), indent=2))
