"""A real `Backbone` small enough to build in milliseconds: the seeded conv net + a hashed word embedding.

Tests that need the verifier's wiring (caches, checkpoints, training, DDP) but not MiniLM's language skills use it
instead of loading the pretrained text tower (~10 s per process on a loaded 2-core machine). Word ids come from
crc32, not `hash()`, so spawned processes agree on them.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cover.backbones import BACKBONES
from cover.backbones.base import Backbone, BackboneConfig
from cover.backbones.convnet import PatchConvNet

TEXT_DIM = 12
VOCAB = 211


class HashedWords(nn.Module):
    """Instruction -> one embedding per word (ids by crc32), truncated to `max_tokens`."""

    def __init__(self, max_tokens: int) -> None:
        super().__init__()
        self.max_tokens = max_tokens
        self.embed = nn.Embedding(VOCAB, TEXT_DIM)

    def forward(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        words = [t.lower().split()[: self.max_tokens] for t in texts]
        length = max(len(w) for w in words)
        ids = torch.zeros(len(texts), length, dtype=torch.long)
        mask = torch.zeros(len(texts), length, dtype=torch.bool)
        for i, ws in enumerate(words):
            ids[i, : len(ws)] = torch.tensor([zlib.crc32(w.encode()) % VOCAB for w in ws])
            mask[i, : len(ws)] = True
        tokens = self.embed(ids.to(self.embed.weight.device)) * mask[..., None].to(self.embed.weight.device)
        return tokens, mask


class TinyBackbone(Backbone):
    """`minilm_convnet`'s image tower with a hashed-word text tower; both seeded by `config.seed`."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__(config)
        state = torch.random.get_rng_state()
        torch.manual_seed(config.seed)
        try:
            self.image_tower = PatchConvNet(config.image_size, config.image_width)
            self.text_tower = HashedWords(config.max_text_tokens)
        finally:
            torch.random.set_rng_state(state)
        self.image_dim, self.text_dim = config.image_width, TEXT_DIM

    def _encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.config.image_size
        pixels = images.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        if pixels.shape[-2:] != (size, size):
            pixels = F.interpolate(pixels, size=(size, size), mode="bilinear", align_corners=False)
        tokens = self.image_tower(pixels)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)

    def _encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.text_tower(texts)

    def _identity(self) -> dict[str, Any]:
        return {"kind": "tiny-test", **self.config.to_dict()}


def build_tiny(config: BackboneConfig) -> Backbone:
    return TinyBackbone(config)


@contextmanager
def tiny_backbones() -> Iterator[None]:
    """`build_backbone` of kind `minilm_convnet` builds a `TinyBackbone` inside the block (also in spawned workers)."""
    real = BACKBONES["minilm_convnet"]
    BACKBONES["minilm_convnet"] = build_tiny
    try:
        yield
    finally:
        BACKBONES["minilm_convnet"] = real
