"""`cover train verifier`: parse a frozen config, load data, call `train_verifier` (with a progress bar)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from cover.training.config import LossName, TrainMode
from cover.training.negatives import NegativesConfig


@dataclass(frozen=True)
class TrainVerifierArgs:
    """Train a CoVer verifier (or an ensemble) with rephrase-augmented contrastive learning (paper §3.2)."""

    out: Path  # output folder: verifier/, member-*/checkpoints, tensorboard/, result.json
    data: str = "synthetic"  # LeRobot v3.0 folder, WindowDataset .npz, or "synthetic"
    preset: Literal["debug", "quick", "default", "paper"] = "quick"  # TrainConfig preset
    rephrase_bank: Path | None = (
        None  # JSON {template: [rephrases]}; default: synthetic bank / templates only
    )
    synthetic_preset: Literal["tiny", "small", "demo"] = "small"  # size of the synthetic dataset
    val_fraction: float = 0.2  # share of episodes (or templates) held out for retrieval; 0 = no validation
    val_split: Literal["episode", "template"] = "episode"  # hold out whole episodes, or whole templates
    image_weights: str | None = None  # pretrained image tower folder (`cover train tower`) for the embedded backbone
    image_size: int | None = None  # frame size of the embedded image tower (must match image_weights)
    negatives: NegativesConfig = NegativesConfig()  # same-scene negatives per row (all 0 = the paper's recipe)
    policy: Path | None = None  # base-policy checkpoint whose samples are the policy negatives
    policy_samples: int = 8  # samples per training window drawn from --policy
    policy_rephrased: int = 0  # of those, drawn under a --rephrase-bank rephrase of the window's template
    ensemble_combine: Literal["embeddings", "scores"] | None = None  # how ensemble members are combined
    ensemble: int | None = None  # E members differing only in seed
    steps: int | None = None  # optimizer steps per member
    batch_size: int | None = None  # global pairs per step (in-batch negatives)
    micro_batch_size: int | None = None  # GradCache micro-batch per process; 0 = off
    lr: float | None = None  # peak learning rate
    mode: TrainMode | None = None  # cached | online | end_to_end
    loss: LossName | None = None  # info_nce | sigmoid
    max_rephrases: int | None = None  # cap on instructions per template (template included)
    seed: int | None = None  # base seed (member e uses seed + e)
    resume: bool | None = None  # continue from the newest checkpoint in --out
    cache_dir: str | None = None  # feature-cache folder
    device: Literal["auto", "cpu", "cuda"] | None = None  # training device
    tensorboard: bool | None = None  # TensorBoard scalars under --out/tensorboard
    num_threads: int | None = None  # torch CPU threads (1 avoids stalls on a shared CPU)
    history_dropout: float | None = None  # share of pairs trained with the action history masked (1 = never a history)
    grounding: float | None = None  # weight of the loss putting the words' attention on the objects they name (scene labels)
    visited: tuple[Path, ...] = ()  # `cover data visited` files: windows at the base policy's own states, added to training
    proprio: bool = False  # the context also reads the robot's proprio state at t (VerifierConfig.state_dim from the data)


def _config(args: TrainVerifierArgs):
    from cover.training.config import TrainConfig

    fields = ("ensemble", "steps", "batch_size", "micro_batch_size", "lr", "mode", "loss", "max_rephrases",
              "seed", "resume", "device", "tensorboard", "ensemble_combine", "history_dropout", "grounding")  # fmt: skip
    overrides = {k: getattr(args, k) for k in fields if getattr(args, k) is not None}
    cfg = TrainConfig.preset(args.preset, negatives=args.negatives, **overrides)
    towers = {k: v for k, v in (("image_weights", args.image_weights), ("image_size", args.image_size)) if v is not None}
    if towers:
        v = cfg.verifier
        cfg = dataclasses.replace(cfg, verifier=dataclasses.replace(v, backbone=dataclasses.replace(v.backbone, **towers)))
    if args.cache_dir is not None:
        cfg = dataclasses.replace(cfg, cache=dataclasses.replace(cfg.cache, root=args.cache_dir))
    return cfg


def train_verifier(argv: list[str]) -> None:
    args = tyro.cli(TrainVerifierArgs, args=argv)
    from tqdm import tqdm

    from cover.training.sources import load_bank, load_split
    from cover.training.trainer import train_verifier as run

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.num_threads is not None:
        import torch

        torch.set_num_threads(args.num_threads)
    cfg = _config(args)
    spec = cfg.verifier.actions
    train, val = load_split(
        args.data, spec.history, spec.chunk, args.val_fraction, cfg.seed, args.synthetic_preset, args.val_split
    )
    if args.proprio:
        from cover.eval.stages.verifier import with_state

        cfg = with_state(cfg, train)
    bank = load_bank(args.rephrase_bank, args.data)
    samples = None
    if cfg.negatives.policy:
        if args.policy is None:
            raise SystemExit("--negatives.policy > 0 needs --policy: the base-policy checkpoint to sample negatives from")
        from cover.policies.flow import FlowPolicy
        from cover.training.negatives import sample_policy_chunks

        if args.policy_rephrased and bank is None:
            raise SystemExit("--policy-rephrased > 0 draws samples under rephrases: pass --rephrase-bank")
        samples = sample_policy_chunks(
            FlowPolicy.from_pretrained(args.policy), train, args.policy_samples, cfg.seed,
            rephrases=bank, rephrased=args.policy_rephrased,
        )
    if args.visited:
        from cover.eval.visited import VisitedStates
        from cover.training.visited import add_visited

        train, samples, _ = add_visited(train, val, samples, [VisitedStates.load(p) for p in args.visited])
    main_rank = int(os.environ.get("RANK", "0")) == 0
    with tqdm(total=cfg.steps * cfg.ensemble, desc="verifier", unit="step", disable=not main_rank) as bar:

        def on_step(info) -> None:
            bar.update(1)
            bar.set_postfix(
                member=info.member, loss=f"{info.loss:.3f}", top1=f"{info.top1_context_to_action:.2f}"
            )

        result = run(cfg, train, val, bank, args.out, on_step=on_step, policy_samples=samples)
    if main_rank:
        print(json.dumps(result.to_dict(), indent=2))


@dataclass(frozen=True)
class PoolVerifiersArgs:
    """Options of `cover train pool-verifiers`."""

    verifiers: tuple[str, ...]  # verifier or ensemble folders, e.g. the <out>/verifier of several training runs
    out: str  # folder for the pooled ensemble (config.json + model.safetensors)
    combine: Literal["scores", "embeddings"] = "scores"  # heads of separate runs share no embedding space: scores


def pool_verifiers(argv: list[str]) -> None:
    """Every head of several trained verifiers (same frozen towers, one head architecture) in one ensemble."""
    args = tyro.cli(PoolVerifiersArgs, args=argv)
    from cover.ensemble import VerifierEnsemble, load_verifier
    from cover.verifier import CheckpointError

    if not args.verifiers:
        raise SystemExit("--verifiers needs at least one verifier or ensemble folder")
    try:
        models = [load_verifier(v) for v in args.verifiers]
        pooled = VerifierEnsemble.pool(models, args.combine)
    except (CheckpointError, ValueError, FileNotFoundError) as err:
        raise SystemExit(f"cover train pool-verifiers: {err}") from err
    pooled.save_pretrained(args.out)
    sizes = ", ".join(f"{v}: {len(m) if isinstance(m, VerifierEnsemble) else 1}" for v, m in zip(args.verifiers, models))
    print(f"pooled {len(pooled)} heads ({sizes}) into {args.out} (combine {args.combine})")
