"""Verifier training configuration (paper §3.2 Alg. 1, §4.1-4.2) and its named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from cover.data.features import FeatureCacheConfig
from cover.training.negatives import NegativesConfig
from cover.verifier import VerifierConfig

TrainMode = Literal["cached", "online", "end_to_end"]
LossName = Literal["info_nce", "sigmoid"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything one verifier training run (or one ensemble of runs) depends on."""

    verifier: VerifierConfig = field(default_factory=lambda: VerifierConfig.preset("tiny"))  # head + backbone
    # cached: frozen towers run once into the feature cache and only the head trains (the default, paper §3.2);
    # online: frozen towers run every step (no cache); end_to_end: the image tower trains too, on the fly
    mode: TrainMode = "cached"
    loss: LossName = "info_nce"  # bidirectional InfoNCE (Alg. 1) or the SigLIP sigmoid variant
    steps: int = 2000  # optimizer steps per ensemble member
    batch_size: int = (
        256  # GLOBAL (window, rephrase) pairs per step = in-batch negatives per row (paper §4.1)
    )
    micro_batch_size: int = 0  # > 0: GradCache accumulation over micro-batches of this size per rank; 0 = off
    lr: float = 3e-4  # peak AdamW learning rate
    weight_decay: float = 0.05  # AdamW decay on matrices only (not norms, biases, logit scale)
    betas: tuple[float, float] = (0.9, 0.98)  # AdamW betas (CLIP's large-batch choice)
    eps: float = 1e-6  # AdamW epsilon
    warmup_steps: int = 100  # linear warmup from 0 to `lr`
    min_lr_ratio: float = 0.1  # cosine decay ends at lr * min_lr_ratio
    grad_clip: float = 1.0  # max global gradient norm; 0 disables clipping
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 autocast on CUDA, fp32 elsewhere
    max_rephrases: int | None = None  # cap on |I(l)| per template (template included), e.g. 16 for 16x
    sigmoid_bias_init: float = -10.0  # initial learnable bias of the sigmoid loss (SigLIP)
    seed: int = 0  # member e uses seed + e for its init, data order and dropout
    ensemble: int = 1  # E members differing only in seed, sharing the feature cache (paper §4.1)
    # how the saved ensemble combines its members: "embeddings" (the paper's averaged embeddings) or "scores"
    ensemble_combine: Literal["embeddings", "scores"] = "embeddings"
    checkpoint_every: int = 500  # steps between resumable checkpoints; 0 = only the final one
    keep_checkpoints: int = 2  # newest resumable checkpoints kept per member
    resume: bool = True  # continue from the newest checkpoint found in the output folder
    interrupt_at: int = 0  # > 0: checkpoint at this step, drop all in-memory state and resume from disk
    log_every: int = 20  # steps between console / TensorBoard records
    val_every: int = 0  # steps between held-out retrieval evaluations; 0 = at the end only
    val_pool: int = 64  # retrieval pool: the true action window + distractors from other episodes (appendix)
    val_batch_size: int = 256  # windows per forward pass during evaluation
    tensorboard: bool = (
        True  # write TensorBoard scalars under <out>/tensorboard (needs the `tensorboard` extra)
    )
    wandb_project: str = ""  # non-empty: also log to this Weights & Biases project (needs the `wandb` extra)
    cache: FeatureCacheConfig = field(default_factory=FeatureCacheConfig)  # frozen-feature cache location
    # same-scene negatives beside the in-batch ones (cover.training.negatives); all 0 = the paper's recipe
    negatives: NegativesConfig = field(default_factory=NegativesConfig)
    # probability that a training pair's action history h_t is masked out (as at an episode's first step), so
    # the head cannot score a chunk by how smoothly it continues the expert's past actions alone: in closed
    # loop the history is the policy's own (docs/results.md, "The action history"); 0 = the paper's recipe
    history_dropout: float = 0.0
    # weight of the grounding loss (`cover.training.grounding`): the first fusion layer's attention should fall on
    # the objects the row's instruction names (privileged scene labels; an extension, 0 = the paper's recipe)
    grounding: float = 0.0
    grounding_sigma: float = 0.6  # std of each named object's Gaussian over the patch centres, in patches
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: cuda:<local rank> when available

    def __post_init__(self) -> None:
        positive = (
            "steps",
            "batch_size",
            "ensemble",
            "log_every",
            "val_pool",
            "val_batch_size",
            "keep_checkpoints",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("micro_batch_size", "warmup_steps", "checkpoint_every", "interrupt_at", "val_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(
                f"need lr > 0, weight_decay >= 0, grad_clip >= 0, 0 <= min_lr_ratio <= 1; got lr={self.lr}, "
                f"weight_decay={self.weight_decay}, grad_clip={self.grad_clip}, min_lr_ratio={self.min_lr_ratio}"
            )
        if not 0.0 <= self.history_dropout <= 1.0:
            raise ValueError(f"TrainConfig.history_dropout must be in [0, 1], got {self.history_dropout}")
        if self.grounding < 0 or self.grounding_sigma <= 0:
            raise ValueError(f"TrainConfig needs grounding >= 0 and grounding_sigma > 0, got grounding={self.grounding}, "
                             f"grounding_sigma={self.grounding_sigma}")
        if self.interrupt_at >= self.steps:
            raise ValueError(f"interrupt_at={self.interrupt_at} must be below steps={self.steps}")
        if self.mode == "end_to_end" and not self.verifier.backbone.train_image_encoder:
            raise ValueError(
                "mode='end_to_end' trains the image tower: set verifier.backbone.train_image_encoder=True "
                "(or use TrainConfig.preset(..., mode='end_to_end'), which does)"
            )
        if self.negatives.total and self.loss != "info_nce":
            raise ValueError(f"same-scene negatives enter the InfoNCE denominator; loss={self.loss!r} has none")
        if self.mode != "end_to_end" and self.verifier.backbone.train_image_encoder:
            raise ValueError(
                f"verifier.backbone.train_image_encoder=True only makes sense with mode='end_to_end', got {self.mode!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrainConfig:
        """A named preset, with fields replaced by `overrides`; mode='end_to_end' also unfreezes the image tower."""
        if name not in PRESETS:
            raise ValueError(f"unknown training preset {name!r}; presets: {sorted(PRESETS)}")
        cfg = PRESETS[name]
        if overrides.get("mode") == "end_to_end" and "verifier" not in overrides:
            backbone = dataclasses.replace(cfg.verifier.backbone, train_image_encoder=True)
            overrides["verifier"] = dataclasses.replace(cfg.verifier, backbone=backbone)
        return dataclasses.replace(cfg, **overrides)


def _verifier(name: str, logit_scale_init: float | None = None, **backbone: Any) -> VerifierConfig:
    cfg = VerifierConfig.preset(name)
    if logit_scale_init is not None:
        cfg = dataclasses.replace(cfg, logit_scale_init=logit_scale_init)
    return (
        dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, **backbone)) if backbone else cfg
    )


PRESETS: dict[str, TrainConfig] = {
    # 4 steps in 2 GradCache micro-batches, interrupted at step 2 and resumed from disk: exercises every path
    "debug": TrainConfig(
        verifier=_verifier("debug"),
        steps=4,
        batch_size=16,
        micro_batch_size=4,
        warmup_steps=1,
        checkpoint_every=2,
        interrupt_at=2,
        log_every=1,
        val_pool=8,
        tensorboard=False,
    ),
    # minutes on a laptop CPU: the synthetic task or a small simulator dataset. A sharper initial temperature
    # (logit scale 30 instead of CLIP's 14.3) learned faster on the synthetic task in a few hundred steps.
    "quick": TrainConfig(
        verifier=_verifier("tiny", logit_scale_init=30.0, image_size=64),
        steps=300,
        batch_size=256,
        lr=2e-3,
        warmup_steps=30,
        checkpoint_every=100,
        log_every=10,
    ),
    # the demo's simulator expert data (~6k windows, 158 tasks) on a 2-core CPU, ensemble of 3. On the demo's
    # held-out tasks (pool 64, benchmarks/verifier_accuracy.py) the "tiny" head memorises the training windows
    # (train loss 4.5 -> 1.7 over 1500 steps while held-out top-1 stays at 5-8%, with lr 1e-3 or 2e-3 alike);
    # the "small" head (width 128, 2 action layers) generalises: one member 16.7% at 400 steps, 18.0% at 600;
    # three members 18.3% at 400 steps and 22.5% at 600. Batch 64 instead of 128 fell back to 6%.
    "demo": TrainConfig(
        verifier=_verifier("small", logit_scale_init=30.0, image_size=64),
        steps=600,
        batch_size=128,
        lr=1e-3,
        warmup_steps=60,
        ensemble=3,
        checkpoint_every=0,
        log_every=20,
    ),
    # a single-GPU run on a real dataset
    "default": TrainConfig(
        verifier=_verifier("small"),
        steps=5000,
        batch_size=2048,
        micro_batch_size=512,
        lr=5e-4,
        warmup_steps=250,
        checkpoint_every=500,
    ),
    # paper §4.2: 1B verifier (ViT-L/16 SigLIP2), batch 32,768, 2k steps on 8 GPUs, 16x rephrases, ensemble of 3.
    # The paper does not state lr / warmup / decay; these are CLIP-style large-batch values.
    "paper": TrainConfig(
        verifier=_verifier("siglip2-l16"),
        steps=2000,
        batch_size=32768,
        micro_batch_size=1024,
        lr=5e-4,
        weight_decay=0.1,
        warmup_steps=100,
        max_rephrases=16,
        ensemble=3,
        checkpoint_every=250,
        log_every=10,
        val_every=500,
    ),
}
