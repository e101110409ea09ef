"""SigLIP / SigLIP2 / CLIP towers from transformers (paper §3.2 and Table "Verifier model size specifications")."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cover.backbones.base import Backbone, BackboneConfig, BackboneUnavailableError

log = logging.getLogger(__name__)

# model_type values whose vision tower takes SigLIP2's NaFlex inputs (pixel_attention_mask, spatial_shapes)
_NAFLEX_TYPES = ("siglip2",)
# SigLIP text towers were trained on max-length padding without an attention mask
_MAX_LENGTH_PADDING_TYPES = ("siglip", "siglip2")


def _unavailable(model: str, err: Exception) -> BackboneUnavailableError:
    return BackboneUnavailableError(
        f"cannot load the HF backbone {model!r} ({type(err).__name__}: {err}). "
        "If this machine has no model-hub access: on a machine that has it, run "
        f"`AutoModel.from_pretrained({model!r}).save_pretrained(DIR)` and "
        f"`AutoProcessor.from_pretrained({model!r}).save_pretrained(DIR)`, copy DIR here and pass "
        "that local folder as the backbone `model`"
    )


def _load(model: str) -> tuple[nn.Module, Any, Any]:
    """(model, image_processor, tokenizer) from a local folder, the local HF cache, or the hub."""
    from transformers import AutoImageProcessor, AutoModel, AutoProcessor, AutoTokenizer

    looks_local = model.startswith((".", "/", "~")) or Path(model).expanduser().exists()
    if looks_local and not Path(model).expanduser().is_dir():
        raise _unavailable(model, FileNotFoundError(f"no such folder {model}"))
    source = str(Path(model).expanduser()) if looks_local else model
    attempts = [True] if looks_local else [True, False]  # local cache first, then the hub for ids
    last: Exception | None = None
    for local_only in attempts:
        try:
            net = AutoModel.from_pretrained(source, local_files_only=local_only)
            try:
                proc = AutoProcessor.from_pretrained(source, local_files_only=local_only)
                image_proc, tokenizer = proc.image_processor, proc.tokenizer
            except (OSError, ValueError, AttributeError, TypeError):
                image_proc = AutoImageProcessor.from_pretrained(source, local_files_only=local_only)
                tokenizer = AutoTokenizer.from_pretrained(source, local_files_only=local_only)
            return net, image_proc, tokenizer
        except (OSError, ValueError, KeyError) as e:
            last = e
    assert last is not None
    raise _unavailable(model, last)


class _Tower(nn.Module):
    """Holds one sub-model so freezing and parameter groups address the image and text towers separately."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module


class HFBackbone(Backbone):
    """Per-token features: vision tower patch tokens and text tower token states (last_hidden_state)."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__(config)
        net, self.image_processor, self.tokenizer = _load(config.model)
        self.model_type = str(net.config.model_type)
        if not hasattr(net, "vision_model") or not hasattr(net, "text_model"):
            raise ValueError(
                f"{config.model!r} is a {type(net).__name__} without vision_model/text_model towers; "
                "the 'hf' backbone supports SigLIP, SigLIP2 and CLIP dual encoders"
            )
        self.image_tower = _Tower(net.vision_model)
        self.text_tower = _Tower(net.text_model)
        self.image_dim = int(net.config.vision_config.hidden_size)
        self.text_dim = int(net.config.text_config.hidden_size)
        vision_cfg = net.config.vision_config
        # CLIP prepends a class token to its patch tokens; the fusion attends over patches only
        self._expected_patches = (
            None
            if self.model_type in _NAFLEX_TYPES
            else (int(vision_cfg.image_size) // int(vision_cfg.patch_size)) ** 2
        )
        self._text_max = min(config.max_text_tokens, int(net.config.text_config.max_position_embeddings))
        self._config_sha = hashlib.sha256(net.config.to_json_string().encode()).hexdigest()

    def _encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # the model's own processor resizes and normalises (it expects host arrays)
        arrays = list(np.ascontiguousarray(images.cpu().numpy()))
        inputs = self.image_processor(images=arrays, return_tensors="pt")
        device = self.device
        if self.model_type in _NAFLEX_TYPES:
            mask = inputs["pixel_attention_mask"].to(device)
            out = self.image_tower.module(
                pixel_values=inputs["pixel_values"].to(device),
                pixel_attention_mask=mask,
                spatial_shapes=inputs["spatial_shapes"].to(device),
            ).last_hidden_state
            return out, mask.bool()
        out = self.image_tower.module(pixel_values=inputs["pixel_values"].to(device)).last_hidden_state
        assert self._expected_patches is not None
        out = out[:, out.shape[1] - self._expected_patches :]  # drop prefix (class) tokens
        return out, torch.ones(out.shape[:2], dtype=torch.bool, device=device)

    def _encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        padding = "max_length" if self.model_type in _MAX_LENGTH_PADDING_TYPES else True
        enc = self.tokenizer(
            texts,
            padding=padding,
            truncation=True,
            max_length=self._text_max,
            return_tensors="pt",
            return_attention_mask=True,
        )
        device = self.device
        mask = enc["attention_mask"].to(device)
        kwargs = {"input_ids": enc["input_ids"].to(device)}
        if self.model_type not in _MAX_LENGTH_PADDING_TYPES:  # SigLIP runs unmasked, as it was trained
            kwargs["attention_mask"] = mask
        out = self.text_tower.module(**kwargs).last_hidden_state
        return out, mask.bool()

    def _identity(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "kind": cfg.kind,
            "model": cfg.model,
            "model_config_sha": self._config_sha,
            "image_processor": self.image_processor.to_json_string(),
            "max_text_tokens": self._text_max,
            "dtype": cfg.dtype,
        }
