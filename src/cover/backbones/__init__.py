"""Frozen image and text towers behind one interface (`Backbone`), looked up by the typed `BackboneConfig.kind`."""

from __future__ import annotations

from collections.abc import Callable

from cover.backbones.base import Backbone, BackboneConfig, BackboneKind, BackboneUnavailableError
from cover.backbones.minilm import MINILM_DIM, MiniLMText


def _build_hf(cfg: BackboneConfig) -> Backbone:
    from cover.backbones.hf import HFBackbone

    return HFBackbone(cfg)


def _build_minilm_convnet(cfg: BackboneConfig) -> Backbone:
    from cover.backbones.convnet import MiniLMConvNetBackbone

    return MiniLMConvNetBackbone(cfg)


BACKBONES: dict[str, Callable[[BackboneConfig], Backbone]] = {
    "hf": _build_hf,
    "minilm_convnet": _build_minilm_convnet,
}


def build_backbone(cfg: BackboneConfig) -> Backbone:
    """Build the towers named by `cfg.kind` and freeze the ones that are not trained."""
    if cfg.kind not in BACKBONES:
        raise ValueError(f"unknown backbone kind {cfg.kind!r}; registered kinds: {sorted(BACKBONES)}")
    return BACKBONES[cfg.kind](cfg).freeze()


__all__ = [
    "BACKBONES",
    "MINILM_DIM",
    "Backbone",
    "BackboneConfig",
    "BackboneKind",
    "BackboneUnavailableError",
    "MiniLMText",
    "build_backbone",
]
