"""Test-time ensembling (paper §4.1): E verifiers with one architecture, differing only in their seeds, share
ONE backbone pass. Two rules combine them (`combine`):

- "embeddings" (the paper's): context and action embeddings are averaged, re-normalised, then compared by
  cosine. Independently trained heads do not share an embedding space, so the m(m-1) cross-member products
  c_i·a_j in that cosine are noise, and retrieval falls past two members (docs/results.md).
- "scores": the mean of the members' own cosines. It is computed as one cosine too: the members' unit
  embeddings concatenated and scaled by 1/sqrt(E) are unit vectors whose dot product is (1/E) Σ c_i·a_i, so
  the critical path still scores one (E·D) action embedding per candidate.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from cover.backbones import Backbone
from cover.backbones.base import check_images
from cover.data.windows import ActionStats
from cover.verifier import (
    CheckpointError,
    TextFeatureCache,
    Verifier,
    VerifierConfig,
    VerifierHead,
    VerifierScoring,
    check_batch,
    check_head_fits,
    checkpoint_meta,
    checkpoint_tensors,
    load_module_strict,
    read_checkpoint,
    read_checkpoint_meta,
    resolve_backbone,
    write_checkpoint,
)

Combine = Literal["embeddings", "scores"]
COMBINE_RULES = ("embeddings", "scores")


def mean_embedding(embeddings: list[torch.Tensor]) -> torch.Tensor:
    """E tensors (..., D), each L2-normalised -> their mean, re-normalised (..., D)."""
    return F.normalize(torch.stack(embeddings).mean(0), dim=-1)


def score_embedding(embeddings: list[torch.Tensor]) -> torch.Tensor:
    """E tensors (..., D), each L2-normalised -> (..., E·D) unit vectors whose dot product is the mean member cosine."""
    return torch.cat(embeddings, dim=-1) / len(embeddings) ** 0.5


def combine_embeddings(embeddings: list[torch.Tensor], combine: Combine) -> torch.Tensor:
    if combine == "embeddings":
        return mean_embedding(embeddings)
    if combine == "scores":
        return score_embedding(embeddings)
    raise ValueError(f"unknown ensemble combine rule {combine!r}; expected one of {COMBINE_RULES}")


class VerifierEnsemble(VerifierScoring, nn.Module):
    """E verifier heads over one shared frozen backbone; the same methods as `Verifier`."""

    def __init__(
        self, backbone: Backbone, heads: list[VerifierHead], config: VerifierConfig, combine: Combine = "embeddings"
    ) -> None:
        super().__init__()
        if not heads:
            raise ValueError("an ensemble needs at least one verifier head")
        if combine not in COMBINE_RULES:
            raise ValueError(f"unknown ensemble combine rule {combine!r}; expected one of {COMBINE_RULES}")
        self.combine: Combine = combine
        for i, head in enumerate(heads):
            if head.config != config:
                raise ValueError(f"ensemble member {i} has a different architecture than the ensemble config")
            check_head_fits(head, backbone)
        self.config = config
        self.backbone = backbone
        self.heads = nn.ModuleList(heads)
        self.text_cache = TextFeatureCache()

    @classmethod
    def from_verifiers(cls, verifiers: list[Verifier], combine: Combine = "embeddings") -> VerifierEnsemble:
        """Combine separately trained verifiers; the first one's backbone serves all members."""
        if not verifiers:
            raise ValueError("from_verifiers needs at least one verifier")
        keys = {v.backbone.cache_key for v in verifiers}
        if len(keys) != 1:
            raise ValueError("ensemble members must share one backbone (same towers and preprocessing)")
        if any(v.backbone.image_trainable for v in verifiers[1:]):
            raise ValueError("members with end-to-end trained image towers cannot share one backbone pass")
        return cls(verifiers[0].backbone, [v.head for v in verifiers], verifiers[0].config, combine)

    @classmethod
    def pool(cls, models: list[Verifier | VerifierEnsemble], combine: Combine = "scores") -> VerifierEnsemble:
        """Every head of `models` (single verifiers and ensembles, e.g. separate training runs of one recipe) in one
        ensemble over the first model's backbone. The models must read the same frozen towers (same backbone
        cache key: same weights and preprocessing, wherever the files sit) and have one head architecture. Each
        head keeps its own action statistics. "scores" is the default: heads of separate runs share no
        embedding space, so their averaged embeddings would mix unrelated coordinates (module docstring)."""
        if not models:
            raise ValueError("pool needs at least one verifier or ensemble")
        first = models[0]
        heads: list[tuple[VerifierHead, VerifierConfig]] = []
        for i, model in enumerate(models):
            if model.backbone.cache_key != first.backbone.cache_key:
                raise ValueError(
                    f"model {i} reads other frozen towers than model 0 (backbone cache key "
                    f"{model.backbone.cache_key} != {first.backbone.cache_key}); only heads over the same towers pool"
                )
            if model.backbone.image_trainable:
                raise ValueError(f"model {i} trained its image tower end to end; its heads cannot share a backbone pass")
            own = list(model.heads) if isinstance(model, VerifierEnsemble) else [model.head]
            for head in own:
                # the tower may sit at another path in another run; the cache key above says it is the same one
                config = dataclasses.replace(head.config, backbone=first.config.backbone)
                if config != first.config:
                    raise ValueError(f"model {i} has another head architecture than model 0: {_config_diff(config, first.config)}")
                heads.append((head, config))
        for head, config in heads:  # only once every model passed: a refused pool leaves its inputs as they were
            head.config = config
        return cls(first.backbone, [head for head, _ in heads], first.config, combine)

    def __len__(self) -> int:
        return len(self.heads)

    # -- context -----------------------------------------------------------------------------------------------
    def cache_texts(self, instructions: list[str]) -> None:
        """Boot time: compute and keep the text-tower features of these instructions."""
        self.text_cache.add(self.backbone, instructions)

    def encode_context(
        self, images: torch.Tensor, instructions: list[str], states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """images (B, H, W, 3) uint8 + B instructions [+ states (B, S)] -> averaged f (B, D); one backbone pass
        for all members."""
        check_images(images)
        check_batch(images.shape[0], instructions)
        image_tokens, image_mask = self.backbone.encode_images(images)
        text_tokens, text_mask = self.text_cache.lookup(self.backbone, instructions)
        return self.encode_context_features(image_tokens, image_mask, text_tokens, text_mask, states)

    def encode_context_features(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Precomputed tower features [+ states (B, S)] -> combined f (B, D), or (B, E·D) with combine="scores"."""
        return combine_embeddings(
            [h.fuse(image_tokens, image_mask, text_tokens, text_mask, states) for h in self.heads], self.combine
        )

    @property
    def state_dim(self) -> int:
        """S the context path reads (0 = none); members share one config."""
        return self.heads[0].state_dim

    # -- actions and scores ------------------------------------------------------------------------------------
    def encode_actions(
        self,
        histories: torch.Tensor,
        chunks: torch.Tensor,
        history_mask: torch.Tensor | None = None,
        chunk_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """histories (B,C,A), chunks (B,T,A) -> combined a (B, D), or (B, E·D) with combine="scores"."""
        return combine_embeddings(
            [h.encode_actions(histories, chunks, history_mask, chunk_mask) for h in self.heads], self.combine
        )

    def set_action_stats(self, stats: ActionStats) -> None:
        for head in self.heads:
            head.set_action_stats(stats)

    # -- checkpoints -------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """config.json (type "ensemble", E members) + model.safetensors with keys members.<i>.*, atomically."""
        meta = checkpoint_meta("ensemble", self.config, self.backbone, members=len(self.heads))
        meta["combine"] = self.combine
        heads = {f"members.{i}.": h for i, h in enumerate(self.heads)}
        return write_checkpoint(directory, meta, checkpoint_tensors(self.backbone, heads))

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        backbone: Backbone | None = None,
        device: str | torch.device = "cpu",
        combine: Combine | None = None,
    ) -> VerifierEnsemble:
        """Load a `save_pretrained` folder; `combine` overrides the rule it was saved with."""
        directory = Path(directory)
        meta, tensors = read_checkpoint(directory, expected_type="ensemble")
        members = meta.get("members")
        if not isinstance(members, int) or members < 1:
            raise read_error(directory, f"'members' must be a positive integer, got {members!r}")
        shared = backbone is not None
        backbone = resolve_backbone(meta, tensors, backbone, directory)
        config: VerifierConfig = meta["config"]
        extra = sorted(
            {k.split(".")[1] for k in tensors if k.startswith("members.")} - {str(i) for i in range(members)}
        )
        if extra:
            raise read_error(
                directory, f"weights hold member {extra[0]} but config.json says members={members}"
            )
        heads = []
        for i in range(members):
            head = VerifierHead(config, backbone.image_dim, backbone.text_dim)
            load_module_strict(head, tensors, f"members.{i}.", directory)
            heads.append(head)
        rule = combine or meta.get("combine", "embeddings")
        if rule not in COMBINE_RULES:
            raise read_error(directory, f"'combine' must be one of {COMBINE_RULES}, got {rule!r}")
        model = cls(backbone, heads, config, rule).to(device)
        (model.heads if shared else model).eval()  # a shared backbone keeps its owner's mode
        return model


def _config_diff(a: VerifierConfig, b: VerifierConfig) -> str:
    """The top-level fields where two verifier configs differ, as 'name a != b'."""
    diffs = [f"{f.name} {getattr(a, f.name)!r} != {getattr(b, f.name)!r}" for f in dataclasses.fields(a)
             if getattr(a, f.name) != getattr(b, f.name)]
    return "; ".join(diffs) or "(no field differs)"


def read_error(directory: Path, message: str) -> CheckpointError:
    return CheckpointError(f"{directory}: {message}")


def load_verifier(
    directory: str | Path,
    backbone: Backbone | None = None,
    device: str | torch.device = "cpu",
    combine: Combine | None = None,
) -> Verifier | VerifierEnsemble:
    """Load whichever was saved in `directory`: a single `Verifier` or a `VerifierEnsemble` (`combine` overrides
    an ensemble's rule)."""
    meta = read_checkpoint_meta(directory)
    if meta["type"] == "ensemble":
        return VerifierEnsemble.from_pretrained(directory, backbone=backbone, device=device, combine=combine)
    return Verifier.from_pretrained(directory, backbone=backbone, device=device)


__all__ = ["COMBINE_RULES", "VerifierEnsemble", "combine_embeddings", "load_verifier", "mean_embedding", "score_embedding"]
