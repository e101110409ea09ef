"""Held-out top-1 action retrieval (pool 64) of a verifier trained on a window dataset within a time budget.

Trains a verifier (or ensemble) with `cover.training.trainer.train_verifier` on `train.npz` + a rephrase bank,
then measures `cover.eval.offline.retrieval_accuracy` (the offline evaluation's own pools and tie rule) on
`heldout.npz` under the templates and under held-out phrasings. Prints training wall time and steps/s, so the
cost of a preset on this machine can be extrapolated.

    MUJOCO_GL=egl .venv/bin/python benchmarks/verifier_accuracy.py --data artifacts/demo/data --preset demo
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cover.data.features import FeatureCacheConfig
from cover.data.windows import WindowDataset
from cover.ensemble import load_verifier
from cover.eval.offline import retrieval_accuracy, subsample
from cover.training.config import TrainConfig
from cover.training.trainer import train_verifier


def heldout_phrasing_per_window(data: WindowDataset, phrasings: dict[str, list[str]], seed: int) -> list[str]:
    """One held-out phrasing per window (seeded), the template where a task has none."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(data)):
        options = phrasings.get(data.instruction(i)) or [data.instruction(i)]
        out.append(options[int(rng.integers(len(options)))])
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="artifacts/demo/data", help="folder with train.npz, heldout.npz, banks")
    p.add_argument("--preset", default="demo", help="TrainConfig preset")
    p.add_argument("--steps", type=int, default=0, help="override the preset's steps (0: keep)")
    p.add_argument("--batch-size", type=int, default=0, help="override the preset's batch size (0: keep)")
    p.add_argument("--ensemble", type=int, default=3)
    p.add_argument("--lr", type=float, default=0.0, help="override the preset's lr (0: keep)")
    p.add_argument("--image-size", type=int, default=0, help="override the backbone image size (0: keep)")
    p.add_argument("--size", default="", help="override the verifier preset (tiny/small/...)")
    p.add_argument("--max-train-windows", type=int, default=0, help="subsample training windows (0: all)")
    p.add_argument("--budget-s", type=float, default=180.0, help="training wall-time budget to check against")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--cache", default="", help="feature cache folder (default: a temp folder)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        torch.set_num_threads(args.threads)

    data = Path(args.data)
    train = WindowDataset.load(data / "train.npz")
    heldout = WindowDataset.load(data / "heldout.npz")
    bank = json.loads((data / "rephrase_bank.json").read_text())
    phrasing_file = data / "heldout_phrasings.json"
    phrasings = json.loads(phrasing_file.read_text()) if phrasing_file.is_file() else {}
    if args.max_train_windows:
        train, _ = subsample(train, args.max_train_windows, args.seed)

    cfg = TrainConfig.preset(args.preset)
    verifier = cfg.verifier
    if args.size:
        from cover.verifier import VerifierConfig

        size = VerifierConfig.preset(args.size)
        verifier = dataclasses.replace(
            size, backbone=verifier.backbone, logit_scale_init=verifier.logit_scale_init
        )
    if args.image_size:
        verifier = dataclasses.replace(
            verifier, backbone=dataclasses.replace(verifier.backbone, image_size=args.image_size)
        )
    overrides: dict = dict(
        verifier=verifier, ensemble=args.ensemble, seed=args.seed, tensorboard=False, checkpoint_every=0,
        resume=False, device="cpu",
    )  # fmt: skip
    if args.steps:
        overrides["steps"] = args.steps
        overrides["warmup_steps"] = min(cfg.warmup_steps, max(1, args.steps // 10))
    if args.batch_size:
        overrides["batch_size"] = args.batch_size
    if args.lr:
        overrides["lr"] = args.lr

    with tempfile.TemporaryDirectory(prefix="verifier-accuracy-") as tmp:
        overrides["cache"] = FeatureCacheConfig(root=args.cache or os.path.join(tmp, "cache"))
        cfg = dataclasses.replace(cfg, **overrides)
        # the feature cache is built once and shared by the members: time it apart from the optimizer steps
        t0 = time.perf_counter()
        timing: dict[str, float] = {}

        def on_step(info) -> None:
            if info.member == 0 and info.step == 1:
                timing["first_step"] = time.perf_counter()

        result = train_verifier(cfg, train, None, bank, Path(tmp) / "run", on_step=on_step)
        t1 = time.perf_counter()
        model = load_verifier(result.verifier_dir)
        model.eval()
        templates = [heldout.instruction(i) for i in range(len(heldout))]
        top1_t = retrieval_accuracy(model, heldout, templates, pool_size=64, seed=0)
        top1_h = retrieval_accuracy(
            model, heldout, heldout_phrasing_per_window(heldout, phrasings, 0), pool_size=64, seed=0
        )
    start = timing.get("first_step", t0)
    train_s = t1 - start
    total_steps = cfg.steps * cfg.ensemble
    load = os.getloadavg()[0]
    v = cfg.verifier
    print(
        f"preset={args.preset} head(width={v.width}, fusion={v.fusion_layers}, action={v.action_layers}) "
        f"image_size={v.backbone.image_size} image_width={v.backbone.image_width} steps={cfg.steps} "
        f"batch={cfg.batch_size} lr={cfg.lr} ensemble={cfg.ensemble} pairs={result.train_pairs}"
    )
    print(
        f"feature cache {start - t0:.1f}s | training {train_s:.1f}s for {total_steps} steps "
        f"({total_steps / train_s:.2f} steps/s, load avg {load:.2f}, {torch.get_num_threads()} threads) | "
        f"budget {args.budget_s:.0f}s {'OK' if train_s <= args.budget_s else 'EXCEEDED'}"
    )
    print(f"final train loss per member: {[round(m.final_loss, 3) for m in result.members]}")
    print(
        f"held-out top-1 @ pool 64: templates {100 * top1_t:.1f}% | held-out phrasings {100 * top1_h:.1f}% "
        f"(chance {100 / 64:.1f}%, {len(heldout)} windows)"
    )


if __name__ == "__main__":
    main()
