"""Pretraining the embedded image tower, so it plays the part of the paper's pretrained SigLIP2 (§3.2).

The paper's verifier reads frozen towers that already know what and where things are. The embedded
`minilm_convnet` backbone's conv net was a seeded *random* init: its patch tokens barely say where the
carrot is, and no head trained on top can rank chunks by where they go. `pretrain_tower` trains the same
`PatchConvNet` once, on training-mix frames only, to say for every object of the suite's vocabulary and for
the gripper whether it is in the frame and in which patch (cross-entropy over the patches against a Gaussian
at its image position, plus the squared error of the expected position for sub-patch precision). The labels
are the privileged `WindowDataset.objects` that generated data carries; evaluation layouts are never seen.
The result is frozen and saved as a folder (`config.json` + `model.safetensors`) that
`BackboneConfig.image_weights` names; the verifier then trains on its cached features as on SigLIP2's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

log = logging.getLogger(__name__)

TOWER_FORMAT = "cover.image_tower"
TOWER_VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"


@dataclass(frozen=True)
class TowerConfig:
    """How the image tower is pretrained (fixed step budget; the same seed gives the same weights)."""

    image_size: int = 128  # input size; must equal the verifier backbone's image_size
    width: int = 128  # channels of the patch tokens; must equal the backbone's image_width
    steps: int = 800  # optimizer steps
    batch_size: int = 64  # frames per step
    lr: float = 2e-3  # peak AdamW learning rate (cosine decay to lr / 10 after a 5 % warmup)
    weight_decay: float = 0.01  # AdamW decay
    sigma_cells: float = 0.6  # std of the Gaussian target over patch centres, in patches
    position_weight: float = 4.0  # weight of the expected-position squared error (image units)
    presence_weight: float = 0.5  # weight of the in-frame / not-in-frame loss
    val_fraction: float = 0.1  # share of frames (whole episodes) held out to report the localisation error
    seed: int = 0  # init, batch order

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.sigma_cells <= 0:
            raise ValueError(
                f"TowerConfig needs steps, batch_size >= 1 and lr, sigma_cells > 0; got steps={self.steps}, "
                f"batch_size={self.batch_size}, lr={self.lr}, sigma_cells={self.sigma_cells}"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")


PRESETS: dict[str, TowerConfig] = {
    "debug": TowerConfig(image_size=64, steps=4, batch_size=8),
    "quick": TowerConfig(image_size=64, steps=150, batch_size=32),
    # 600 steps x 32 frames at 128 px on the full demo's 7.4k frames: held-out localisation error 0.11
    # (800 x 64 at 64 px, a 4 x 4 patch grid: 0.24)
    "demo": TowerConfig(image_size=128, steps=600, batch_size=32),
    "default": TowerConfig(),
}


@dataclass(frozen=True)
class TowerResult:
    """What `pretrain_tower` measured."""

    path: str  # the saved tower folder
    steps: int
    final_loss: float
    val_error: float | None  # mean image-plane error of the expected position of present objects (units of half the image)
    val_presence_accuracy: float | None


class LocalisationHead(nn.Module):
    """Patch tokens (B, P, D) -> per-class patch logits (B, P, O): where each object class is, if anywhere."""

    def __init__(self, width: int, classes: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, classes)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm(tokens))


def patch_centres(grid: int) -> torch.Tensor:
    """(grid*grid, 2) image coordinates in [-1, 1] (x right, y down) of the patch centres, row-major."""
    c = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid * 2 - 1
    ys, xs = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xs.flatten(), ys.flatten()], dim=1)


def localisation_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    centres: torch.Tensor,
    sigma: float,
    position_weight: float,
    presence_weight: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """logits (B, P, O), labels (B, O, 3) = [present, x, y]; centres (P, 2). Returns (loss, parts)."""
    present = labels[..., 0] > 0.5  # (B, O)
    xy = labels[..., 1:3]
    log_p = logits.log_softmax(dim=1)  # over patches
    d2 = ((centres[None, :, None, :] - xy[:, None, :, :]) ** 2).sum(-1)  # (B, P, O)
    target = torch.softmax(-d2 / (2 * sigma**2), dim=1)
    ce = -(target * log_p).sum(1)  # (B, O)
    expected = torch.einsum("bpo,pc->boc", log_p.exp(), centres)
    err2 = ((expected - xy) ** 2).sum(-1)  # (B, O)
    # presence: the log-sum-exp over patches acts as the class's "somewhere in the frame" logit
    presence_logit = torch.logsumexp(logits, dim=1) - math.log(logits.shape[1])
    presence = F.binary_cross_entropy_with_logits(presence_logit, present.float())
    n = present.sum().clamp(min=1)
    ce_m = (ce * present).sum() / n
    pos_m = (err2 * present).sum() / n
    loss = ce_m + position_weight * pos_m + presence_weight * presence
    parts = {"ce": ce_m.detach(), "position": pos_m.detach(), "presence": presence.detach()}
    return loss, parts


def object_labels(objects: np.ndarray) -> np.ndarray:
    """`WindowDataset.objects` (N, O, 6) = [present, img x, img y, world x, y, z] -> (N, O, 3) [present, x, y]."""
    if objects.ndim != 3 or objects.shape[-1] != 6:
        raise ValueError(f"objects must be (N, O, 6), got {objects.shape}")
    return np.ascontiguousarray(objects[..., :3], dtype=np.float32)


def frame_pixels(images: np.ndarray, size: int) -> torch.Tensor:
    """uint8 frames (N, H, W, 3) -> the conv net's input (N, 3, size, size) in [-1, 1], resized where needed."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


def _lr(step: int, cfg: TowerConfig) -> float:
    warm = max(1, int(0.05 * cfg.steps))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    p = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * p)))


def pretrain_tower(
    data: Any,
    out: str | Path,
    cfg: TowerConfig = PRESETS["default"],
    progress: Callable[[int, float], None] | None = None,
) -> TowerResult:
    """Train a `PatchConvNet` on `data` (a WindowDataset with `objects`) for `cfg.steps` steps; save it to `out`."""
    from cover.backbones.convnet import PatchConvNet

    if getattr(data, "objects", None) is None:
        raise ValueError(
            "tower pretraining needs the privileged `objects` labels (LeRobot feature observation.objects); "
            "regenerate the data with `cover data generate`"
        )
    labels_all = object_labels(data.objects)
    episodes = np.unique(data.episode)
    rng = np.random.default_rng(cfg.seed)
    n_val = int(round(len(episodes) * cfg.val_fraction)) if cfg.val_fraction > 0 and len(episodes) > 1 else 0
    val_eps = rng.choice(episodes, size=n_val, replace=False) if n_val else np.array([], dtype=episodes.dtype)
    is_val = np.isin(data.episode, val_eps)
    train_rows, val_rows = np.flatnonzero(~is_val), np.flatnonzero(is_val)

    gen_state = torch.random.get_rng_state()
    torch.manual_seed(cfg.seed)
    try:
        net = PatchConvNet(cfg.image_size, cfg.width)
        head = LocalisationHead(cfg.width, labels_all.shape[1])
    finally:
        torch.random.set_rng_state(gen_state)
    centres = patch_centres(net.grid)
    params = list(net.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    order = np.random.default_rng([cfg.seed, 1])
    loss_value = float("nan")
    net.train()
    for step in range(cfg.steps):
        rows = train_rows[order.integers(0, len(train_rows), size=min(cfg.batch_size, len(train_rows)))]
        pixels = frame_pixels(data.images[np.sort(rows)], cfg.image_size)
        labels = torch.from_numpy(labels_all[np.sort(rows)])
        loss, _ = localisation_loss(
            head(net(pixels)), labels, centres, cfg.sigma_cells * 2 / net.grid, cfg.position_weight, cfg.presence_weight
        )
        for group in opt.param_groups:
            group["lr"] = _lr(step, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        loss_value = float(loss.detach())
        if progress is not None:
            progress(step + 1, loss_value)
    net.eval()
    val_error = val_presence = None
    if len(val_rows):
        val_error, val_presence = localisation_error(net, head, data.images[val_rows], labels_all[val_rows], cfg.image_size)
        log.info("tower: held-out localisation error %.3f, presence accuracy %.3f", val_error, val_presence)
    path = save_tower(out, net, cfg, {"frames": int(len(train_rows)), "classes": int(labels_all.shape[1])})
    return TowerResult(str(path), cfg.steps, loss_value, val_error, val_presence)


@torch.no_grad()
def localisation_error(
    net: nn.Module, head: LocalisationHead, images: np.ndarray, labels: np.ndarray, size: int, batch: int = 128
) -> tuple[float, float]:
    """(mean image-plane error of present objects' expected positions, presence accuracy) on held-out frames."""
    errs, correct, count = [], 0, 0
    for i in range(0, len(images), batch):
        logits = head(net(frame_pixels(images[i : i + batch], size)))
        lab = torch.from_numpy(labels[i : i + batch])
        present = lab[..., 0] > 0.5
        centres = patch_centres(int(math.isqrt(logits.shape[1])))
        expected = torch.einsum("bpo,pc->boc", logits.softmax(1), centres)
        errs.append(((expected - lab[..., 1:3]).norm(dim=-1))[present])
        presence = (torch.logsumexp(logits, dim=1) - math.log(logits.shape[1])) > 0
        correct += int((presence == present).sum())
        count += present.numel()
    return float(torch.cat(errs).mean()), correct / max(1, count)


def save_tower(out: str | Path, net: nn.Module, cfg: TowerConfig, data_summary: dict[str, Any]) -> Path:
    """Write config.json + model.safetensors (the conv net only) to `out`, atomically (temp folder, rename)."""
    from cover.verifier import write_checkpoint

    meta = {
        "format": TOWER_FORMAT,
        "version": TOWER_VERSION,
        "image_size": cfg.image_size,
        "width": cfg.width,
        "train_config": dataclasses.asdict(cfg),
        "data": data_summary,
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    return write_checkpoint(out, meta, tensors)


def load_tower_state(folder: str | Path, image_size: int, width: int) -> tuple[dict[str, torch.Tensor], str]:
    """(conv-net state dict, sha256 of the weights file) of a saved tower, checked against the backbone's sizes."""
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg_path, weights = folder / CONFIG, folder / WEIGHTS
    if not cfg_path.is_file() or not weights.is_file():
        raise FileNotFoundError(
            f"no pretrained image tower at {folder} (expected {CONFIG} and {WEIGHTS}); "
            f"make one with `cover train tower --data DIR --out {folder}`"
        )
    meta = json.loads(cfg_path.read_text())
    if meta.get("format") != TOWER_FORMAT:
        raise ValueError(f"{cfg_path} is not an image tower (format {meta.get('format')!r}, expected {TOWER_FORMAT!r})")
    if (meta["image_size"], meta["width"]) != (image_size, width):
        raise ValueError(
            f"the tower at {folder} was trained at image_size={meta['image_size']}, width={meta['width']}; the "
            f"backbone asks for image_size={image_size}, image_width={width}: set the backbone to match"
        )
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    return load_file(str(weights)), digest
