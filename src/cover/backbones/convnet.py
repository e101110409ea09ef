"""The offline default backbone: pretrained MiniLM-L6 text tower + a small conv net giving patch tokens (seeded random
init, or pretrained on the training mix by `cover.backbones.tower`)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cover.backbones.base import Backbone, BackboneConfig
from cover.backbones.minilm import MiniLMText, default_minilm_path

CONVNET_ARCH = "convnet-v1"  # bump when the layers below change, so cached features are invalidated
GRID_STRIDE = 16  # four stride-2 stages: a 128 px image becomes an 8 x 8 grid of 64 patch tokens


def sincos_2d(height: int, width: int, dim: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine position code (height*width, dim), as in MAE/ViT; zeros where dim is not /4."""
    quarter = dim // 4
    code = torch.zeros(height * width, dim)
    if quarter == 0:
        return code
    omega = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    parts = []
    for pos in (ys.flatten(), xs.flatten()):
        angle = pos[:, None] * omega[None, :]
        parts += [angle.sin(), angle.cos()]
    code[:, : 4 * quarter] = torch.cat(parts, dim=1)
    return code


class PatchConvNet(nn.Module):
    """(B, 3, S, S) float in [-1, 1] -> (B, (S/16)^2, width) patch tokens carrying a fixed position code."""

    def __init__(self, image_size: int, width: int) -> None:
        super().__init__()
        if image_size % GRID_STRIDE:
            raise ValueError(f"convnet image_size must be a multiple of {GRID_STRIDE}, got {image_size}")
        chans = [3, 32, 64, 128, width]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [
                nn.Conv2d(cin, cout, 3, stride=2, padding=1),
                nn.GroupNorm(min(8, cout), cout),
                nn.GELU(),
            ]
        layers.append(nn.Conv2d(width, width, 1))
        self.net = nn.Sequential(*layers)
        self.grid = image_size // GRID_STRIDE
        # a conv net alone is nearly translation-equivariant; the fixed code lets attention pooling keep
        # *where* an object is, which decides the direction of the right action
        self.register_buffer("position", sincos_2d(self.grid, self.grid, width), persistent=False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        feats = self.net(pixels)  # (B, width, g, g)
        tokens = feats.flatten(2).transpose(1, 2)  # (B, g*g, width)
        return tokens + self.position.to(tokens.dtype)


class MiniLMConvNetBackbone(Backbone):
    """MiniLM-L6 (pretrained, frozen) for instructions; a seeded random-init conv net for frames."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__(config)
        if config.image_size % GRID_STRIDE:  # checked before the text tower is loaded
            raise ValueError(
                f"convnet image_size must be a multiple of {GRID_STRIDE}, got {config.image_size}"
            )
        self.text_path = config.text_model or default_minilm_path()
        self.text_tower = MiniLMText(self.text_path, max_tokens=config.max_text_tokens)
        # the seed fixes the random init, so frozen features (and their cache) are reproducible
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(config.seed)
        try:
            self.image_tower = PatchConvNet(config.image_size, config.image_width)
        finally:
            torch.random.set_rng_state(gen_state)
        self.image_weights_sha = ""
        if config.image_weights:  # a pretrained tower (cover.backbones.tower) replaces the random init
            from cover.backbones.tower import load_tower_state

            state, self.image_weights_sha = load_tower_state(config.image_weights, config.image_size, config.image_width)
            self.image_tower.load_state_dict(state)
        self.image_dim = config.image_width
        self.text_dim = self.text_tower.dim

    def _encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.config.image_size
        pixels = images.permute(0, 3, 1, 2).float() / 127.5 - 1.0  # (B, 3, H, W) in [-1, 1]
        if pixels.shape[-2:] != (size, size):
            pixels = F.interpolate(
                pixels, size=(size, size), mode="bilinear", antialias=True, align_corners=False
            )
        tokens = self.image_tower(pixels)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)

    def _encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.text_tower.encode_texts(texts)

    def _identity(self) -> dict[str, Any]:
        cfg = self.config
        config_file = Path(self.text_path, "config.json")
        return {
            "kind": cfg.kind,
            "arch": CONVNET_ARCH,
            "seed": cfg.seed,
            "image_weights_sha": self.image_weights_sha,  # the pretrained tower's weights, not its path
            "image_size": cfg.image_size,
            "image_width": cfg.image_width,
            "text_config_sha": hashlib.sha256(config_file.read_bytes()).hexdigest(),
            "text_weights": _weights_signature(Path(self.text_path)),
            "max_text_tokens": cfg.max_text_tokens,
            "dtype": cfg.dtype,
        }


def _weights_signature(folder: Path) -> list[tuple[str, int]]:
    """Names and byte sizes of a model folder's weight files: cheap, and changes when the weights do."""
    files = sorted(p for p in folder.iterdir() if p.suffix in (".safetensors", ".bin"))
    return [(p.name, p.stat().st_size) for p in files]
