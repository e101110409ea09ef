"""Where the verifier head's inputs come from: the frozen-feature cache, or the towers run on the fly.

A source turns (window rows, instruction strings) into the tensors `VerifierHead.fuse` takes and the
action tensors `VerifierHead.encode_actions` takes, so the training step, GradCache and evaluation are written
once for the three training modes (`TrainConfig.mode`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cover.backbones import Backbone
from cover.data.features import FeatureCache
from cover.data.windows import WindowDataset

ContextInputs = tuple[
    torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor
]  # img (B,P,Di), mask, txt (B,L,Dt), mask, proprio states (B,S) (read only by heads with state_dim > 0)


@dataclass
class ActionTensors:
    """A dataset's action windows, moved to the training device once."""

    histories: torch.Tensor  # (N, C, A) float32
    history_mask: torch.Tensor  # (N, C) bool
    chunks: torch.Tensor  # (N, T, A) float32
    chunk_mask: torch.Tensor  # (N, T) bool

    @classmethod
    def of(cls, data: WindowDataset, device: torch.device) -> ActionTensors:
        return cls(
            torch.from_numpy(data.histories).float().to(device),
            torch.from_numpy(data.history_mask).bool().to(device),
            torch.from_numpy(data.chunks).float().to(device),
            torch.from_numpy(data.chunk_mask).bool().to(device),
        )

    def rows(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(histories, chunks, history_mask, chunk_mask) of rows `index` (B,), in encode_actions' order."""
        return self.histories[index], self.chunks[index], self.history_mask[index], self.chunk_mask[index]


class ContextSource:
    """Image + text tower features for rows of one dataset."""

    def __init__(
        self,
        data: WindowDataset,
        device: torch.device,
        backbone: Backbone | None = None,
        cache: FeatureCache | None = None,
    ) -> None:
        """cache.images set: image tokens from the cache, else `backbone` encodes frames (with grad when its image
        tower trains); cache.texts set: text tokens from the cache, else `backbone` encodes the strings."""
        if cache is None and backbone is None:
            raise ValueError("a ContextSource needs a feature cache, a backbone, or both")
        self.data, self.device, self.backbone, self.cache = data, device, backbone, cache
        self.use_image_cache = cache is not None and cache.images is not None
        self.states = torch.from_numpy(np.ascontiguousarray(data.states)).float().to(device)

    def context(self, rows: np.ndarray, texts: list[str]) -> ContextInputs:
        """rows (B,) into the dataset and B instruction strings -> fuse() inputs on the device."""
        if self.use_image_cache:
            assert self.cache is not None
            image, image_mask = self.cache.images.gather(rows, self.device)
        else:
            assert self.backbone is not None
            frames = torch.from_numpy(np.ascontiguousarray(self.data.images[rows])).to(self.device)
            image, image_mask = self.backbone.encode_images(frames)
        if self.cache is not None and self.cache.texts is not None:
            text, text_mask = self.cache.texts.gather(self.cache.text_rows(texts), self.device)
        else:
            assert self.backbone is not None
            text, text_mask = self.backbone.encode_texts(texts)
        return image, image_mask, text, text_mask, self.states[torch.as_tensor(rows, device=self.device)]
