"""The CoVer verifier (paper §3.2, Alg. 1 lines 9-11; Fig. "verifier training"): text-aware visual attention
fuses frozen image and text tokens into F_combined, a transformer encodes the action history + future chunk
into A, both are L2-normalised and their cosine is the alignment score s(f, a) = <f, a>.

`VerifierConfig.state_dim` > 0 adds the robot's proprio state at t (for the embedded suite: TCP pose and the
gripper's opening) to the context path, beside the image and the instruction. The paper's verifier reads pixels
and the action history only; this is an extension, off by default (docs/results.md, "The proprio state"): a head
trained without the history cannot tell from a 128 px frame whether the gripper holds the object, and with the
history it learns "the chunk continues h_t", which repeats the policy's mistakes.

The context (image + instruction) and action paths are separate methods because at test time the context is
computed while the policy samples and only `encode_actions` + `score` sit on the critical path (paper §4.5).
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cover.backbones import Backbone, BackboneConfig, build_backbone
from cover.backbones.base import check_images, check_texts
from cover.data.windows import ActionStats
from cover.integrity import SHA256_KEY, check_finite, file_sha256, verify_sha256
from cover.types import ActionSpec

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CHECKPOINT_FORMAT = "cover-verifier"
CHECKPOINT_VERSION = 1
MAX_LOGIT_SCALE = 100.0  # CLIP's clamp on the learnable temperature


class CheckpointError(ValueError):
    """A verifier checkpoint folder is missing, unreadable or does not match its config."""


# ----------------------------------------------------------------------------------------------------------------
# config
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VerifierConfig:
    """Architecture of the verifier head and the backbone it sits on."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)  # frozen image/text towers
    actions: ActionSpec = field(default_factory=ActionSpec)  # action dim A, history C and chunk T
    embed_dim: int = 256  # D, the shared embedding space of f and a
    width: int = 256  # hidden width of the fusion and action transformer
    fusion_heads: int = 4  # attention heads of the text-to-image cross attention
    fusion_layers: int = 1  # stacked cross-attention blocks (text tokens query image patches)
    action_layers: int = 2  # transformer encoder layers over the C + T action steps
    action_heads: int = 4  # attention heads of the action encoder
    dropout: float = 0.0  # dropout inside both transformers
    logit_scale_init: float = 1 / 0.07  # initial InfoNCE temperature 1/tau (CLIP), stored as its log
    # S, proprio state size the context path reads (0 = the paper: image + instruction only); must match the
    # dataset's `states` (the embedded suite: 7 = TCP xyz, roll/pitch/yaw, gripper opening)
    state_dim: int = 0

    def __post_init__(self) -> None:
        for name in ("embed_dim", "width", "fusion_heads", "fusion_layers", "action_layers", "action_heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"VerifierConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.state_dim < 0:
            raise ValueError(f"VerifierConfig.state_dim must be >= 0 (0 = no proprio state), got {self.state_dim}")
        for name in ("fusion_heads", "action_heads"):
            if self.width % getattr(self, name):
                raise ValueError(
                    f"VerifierConfig.width={self.width} must be divisible by {name}={getattr(self, name)}"
                )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"VerifierConfig.dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 < self.logit_scale_init <= MAX_LOGIT_SCALE:
            raise ValueError(
                f"logit_scale_init must be in (0, {MAX_LOGIT_SCALE}], got {self.logit_scale_init}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VerifierConfig:
        if not isinstance(d, dict):
            raise ValueError(f"a VerifierConfig dict is expected, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown VerifierConfig fields {unknown}; known fields: {sorted(known)}")
        d = dict(d)
        if "backbone" in d:
            d["backbone"] = BackboneConfig.from_dict(d["backbone"])
        if "actions" in d:
            d["actions"] = ActionSpec(**d["actions"])
        return cls(**d)

    @classmethod
    def preset(cls, name: str, actions: ActionSpec | None = None) -> VerifierConfig:
        """A named size: embedded `debug`/`tiny`/`small`/`base` or the paper's `clip-b16`/`siglip2-b16`/`siglip2-l16`."""
        if name not in PRESETS:
            raise ValueError(f"unknown verifier preset {name!r}; presets: {sorted(PRESETS)}")
        cfg = PRESETS[name]
        return cfg if actions is None else replace(cfg, actions=actions)


def _head(backbone: BackboneConfig, width: int, fusion: int, action: int, heads: int) -> VerifierConfig:
    return VerifierConfig(
        backbone=backbone,
        embed_dim=width,
        width=width,
        fusion_heads=heads,
        fusion_layers=fusion,
        action_layers=action,
        action_heads=heads,
    )


def _embedded(
    width: int, fusion: int, action: int, heads: int, image_width: int, image_size: int = 128
) -> VerifierConfig:
    backbone = BackboneConfig(kind="minilm_convnet", image_size=image_size, image_width=image_width)
    return _head(backbone, width, fusion, action, heads)


def _paper(model: str, width: int, fusion: int, action: int, heads: int, text_tokens: int) -> VerifierConfig:
    return _head(
        BackboneConfig(kind="hf", model=model, max_text_tokens=text_tokens), width, fusion, action, heads
    )


# Embedded sizes (minilm_convnet backbone) for the offline model-size sweep, and the paper's three backbones
# (appendix table "Verifier model size specifications"). The paper names only the backbones; its compute appendix
# ("Training Computational Cost Analysis": backward ≈ 1.0e9 FLOPs vs forward ≈ 3.3e11 per sample) implies a
# head that is a small fraction of a tower pass, so the heads below cost ~1.8 (B/16) and ~3 (L/16) GFLOPs
# forward+backward per sample at 256 patch tokens (measured with torch's FlopCounterMode).
PRESETS: dict[str, VerifierConfig] = {
    "debug": _embedded(width=32, fusion=1, action=1, heads=2, image_width=32, image_size=32),
    "tiny": _embedded(width=64, fusion=1, action=1, heads=2, image_width=64),
    "small": _embedded(width=128, fusion=1, action=2, heads=4, image_width=128),
    "base": _embedded(width=256, fusion=2, action=4, heads=8, image_width=256),
    "clip-b16": _paper(
        "openai/clip-vit-base-patch16", width=384, fusion=1, action=2, heads=6, text_tokens=77
    ),
    "siglip2-b16": _paper(
        "google/siglip2-base-patch16-224", width=384, fusion=1, action=2, heads=6, text_tokens=64
    ),
    "siglip2-l16": _paper(
        "google/siglip2-large-patch16-256", width=512, fusion=1, action=2, heads=8, text_tokens=64
    ),
}


# ----------------------------------------------------------------------------------------------------------------
# head: every trainable part
# ----------------------------------------------------------------------------------------------------------------
class Attention(nn.Module):
    """Batch-first multi-head attention over `F.scaled_dot_product_attention`.

    Parameters and their layout are `nn.MultiheadAttention`'s (`in_proj_weight` (3W, W) packing q, k, v;
    `in_proj_bias`; `out_proj`), so checkpoints of either load into the other. It skips that module's
    sequence-first transposes and packed-projection copies, which took a quarter of a verifier training step at
    batch 1,024 (`benchmarks/verifier_step.py`)."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        if width % heads:
            raise ValueError(f"attention width {width} must be divisible by its {heads} heads")
        self.width, self.heads, self.dropout = int(width), int(heads), float(dropout)
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)
        nn.init.xavier_uniform_(self.in_proj_weight)  # nn.MultiheadAttention's initialisation
        nn.init.zeros_(self.out_proj.bias)

    def _split(self, x: torch.Tensor, parts: int) -> tuple[torch.Tensor, ...]:
        """(B, L, parts * W) -> `parts` tensors (B, heads, L, W / heads), views without copies."""
        b, n, _ = x.shape
        return x.view(b, n, parts, self.heads, self.width // self.heads).permute(2, 0, 3, 1, 4).unbind(0)

    def forward(self, queries: torch.Tensor, keys: torch.Tensor, key_pad: torch.Tensor | None = None) -> torch.Tensor:
        """queries (B, L, W) attend over keys (B, P, W) (the values too); key_pad (B, P) bool, True = padding,
        never attended to -> (B, L, W). `keys is queries` is self-attention (one packed projection)."""
        w, b = self.in_proj_weight, self.in_proj_bias
        if keys is queries:
            q, k, v = self._split(F.linear(queries, w, b), 3)
        else:
            (q,) = self._split(F.linear(queries, w[: self.width], b[: self.width]), 1)
            k, v = self._split(F.linear(keys, w[self.width :], b[self.width :]), 2)
        mask = None if key_pad is None else ~key_pad.bool()[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(out.transpose(1, 2).reshape(queries.shape))

    def forward_with_weights(
        self, queries: torch.Tensor, keys: torch.Tensor, key_pad: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward` for cross-attention, written out so the attention weights come back too: (output (B, L, W),
        weights (B, L, P) averaged over heads, before dropout). The same function as `forward`, up to float
        rounding; the grounding loss (`cover.training.grounding`) reads the weights."""
        w, b = self.in_proj_weight, self.in_proj_bias
        (q,) = self._split(F.linear(queries, w[: self.width], b[: self.width]), 1)
        k, v = self._split(F.linear(keys, w[self.width :], b[self.width :]), 2)
        logits = (q @ k.transpose(-1, -2)) / math.sqrt(self.width // self.heads)  # (B, heads, L, P)
        if key_pad is not None:
            logits = logits.masked_fill(key_pad.bool()[:, None, None, :], float("-inf"))
        weights = logits.softmax(-1)
        out = F.dropout(weights, self.dropout, self.training) @ v
        return self.out_proj(out.transpose(1, 2).reshape(queries.shape)), weights.mean(1)


class CrossAttentionBlock(nn.Module):
    """Pre-norm block where text tokens (queries) attend over image patches (keys/values), then an MLP."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attn = Attention(width, heads, dropout)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * width, width)
        )

    def forward(self, queries: torch.Tensor, patches: torch.Tensor, patch_pad: torch.Tensor) -> torch.Tensor:
        """queries (B, L, W), patches (B, P, W), patch_pad (B, P) bool True = padding -> (B, L, W)."""
        x = queries + self.attn(self.norm_q(queries), self.norm_kv(patches), patch_pad)
        return x + self.mlp(self.norm_mlp(x))

    def forward_with_weights(
        self, queries: torch.Tensor, patches: torch.Tensor, patch_pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward`, and the attention weights (B, L, P) averaged over heads."""
        out, weights = self.attn.forward_with_weights(self.norm_q(queries), self.norm_kv(patches), patch_pad)
        x = queries + out
        return x + self.mlp(self.norm_mlp(x)), weights


class EncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer (GELU MLP): `nn.TransformerEncoderLayer(norm_first=True,
    activation="gelu", batch_first=True)`, with its parameter names, over `Attention`."""

    def __init__(self, width: int, heads: int, mlp: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = Attention(width, heads, dropout)
        self.linear1, self.linear2 = nn.Linear(width, mlp), nn.Linear(mlp, width)
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.dropout, self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None = None, keep: int | None = None) -> torch.Tensor:
        """x (B, L, W), pad (B, L) bool True = padding -> (B, L, W); with `keep` only the first `keep` positions
        are computed (they still attend over all L): (B, keep, W), the same values at a fraction of the cost."""
        h = self.norm1(x)
        if keep is None:
            x = x + self.dropout1(self.self_attn(h, h, pad))
        else:
            x = x[:, :keep] + self.dropout1(self.self_attn(h[:, :keep], h, pad))
        return x + self.dropout2(self.linear2(self.dropout(F.gelu(self.linear1(self.norm2(x))))))


class Encoder(nn.Module):
    """A stack of `EncoderLayer`s and a final LayerNorm: `nn.TransformerEncoder`'s call, parameter names and
    initialisation (one layer initialised, then copied: every layer starts from the same weights)."""

    def __init__(self, width: int, heads: int, mlp: int, dropout: float, layers: int) -> None:
        super().__init__()
        layer = EncoderLayer(width, heads, mlp, dropout)
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(layers))
        self.norm = nn.LayerNorm(width)

    def forward(
        self, x: torch.Tensor, src_key_padding_mask: torch.Tensor | None = None, keep: int | None = None
    ) -> torch.Tensor:
        """x (B, L, W) -> (B, L, W); `keep`: the last layer computes only the first `keep` positions, all a
        readout of leading tokens needs (a CLS readout: keep = 1) -> (B, keep, W)."""
        *layers, last = self.layers
        for layer in layers:
            x = layer(x, src_key_padding_mask)
        return self.norm(last(x, src_key_padding_mask, keep))


def checked_stats(
    stats: ActionStats, dim: int, what: str, symbol: str, where: str = ""
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) float32 tensors of `stats`, checked to have `dim` finite entries with std > 0."""
    mean = torch.as_tensor(stats.mean, dtype=torch.float32).reshape(-1)
    std = torch.as_tensor(stats.std, dtype=torch.float32).reshape(-1)
    if mean.numel() != dim or std.numel() != dim:
        raise ValueError(
            f"{what} stats have dimension {mean.numel()}/{std.numel()} but the verifier expects {symbol}={dim}"
            + (f" ({where})" if where else "")
        )
    if not (torch.isfinite(mean).all() and torch.isfinite(std).all()) or (std <= 0).any():
        raise ValueError(
            f"{what} stats must be finite with std > 0 (use ActionStats.from_actions, which floors std)"
        )
    return mean, std


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (B, L, W) over the L positions where mask (B, L) is True -> (B, W)."""
    weights = mask.to(x.dtype).unsqueeze(-1)
    return (x * weights).sum(1) / weights.sum(1).clamp_min(1.0)


class VerifierHead(nn.Module):
    """Fusion, action encoder, logit scale and action-statistics buffers: all that training updates."""

    def __init__(self, config: VerifierConfig, image_dim: int, text_dim: int) -> None:
        super().__init__()
        self.config = config
        self.image_dim, self.text_dim = int(image_dim), int(text_dim)
        w, spec = config.width, config.actions
        # -- text-aware visual attention (paper §3.2 "Verifier Training and Architecture") --
        # LayerNorm first: towers differ widely in feature scale (random convnet vs. pretrained ViT)
        self.image_proj = nn.Sequential(nn.LayerNorm(image_dim), nn.Linear(image_dim, w))
        self.text_proj = nn.Sequential(nn.LayerNorm(text_dim), nn.Linear(text_dim, w))
        self.fusion = nn.ModuleList(
            CrossAttentionBlock(w, config.fusion_heads, config.dropout) for _ in range(config.fusion_layers)
        )
        # -- proprio state (an extension, `state_dim` > 0): normalised, embedded, fused beside the image --
        self.state_dim = int(config.state_dim)
        parts = 3
        if self.state_dim:
            self.state_proj = nn.Sequential(nn.Linear(self.state_dim, w), nn.GELU(), nn.Linear(w, w))
            self.register_buffer("state_mean", torch.zeros(self.state_dim))
            self.register_buffer("state_std", torch.ones(self.state_dim))
            parts = 4
        self.fuse_mlp = nn.Sequential(
            nn.LayerNorm(parts * w), nn.Linear(parts * w, w), nn.GELU(), nn.Linear(w, config.embed_dim)
        )
        # -- action encoder over [CLS, h_{t-C..t-1}, a_{t..t+T-1}] --
        steps = spec.history + spec.chunk
        self.action_in = nn.Linear(spec.dim, w)
        self.action_pos = nn.Parameter(torch.randn(1, steps, w) * 0.02)
        self.action_segment = nn.Embedding(2, w)  # 0 = history, 1 = future chunk
        self.action_cls = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.action_encoder = Encoder(w, config.action_heads, 4 * w, config.dropout, config.action_layers)
        self.action_out = nn.Linear(w, config.embed_dim)
        segment = torch.cat([torch.zeros(spec.history), torch.ones(spec.chunk)]).long()
        self.register_buffer("segment_ids", segment, persistent=False)
        # -- temperature and action statistics (checkpointed with the weights) --
        self.log_logit_scale = nn.Parameter(torch.tensor(math.log(config.logit_scale_init)))
        self.register_buffer("action_mean", torch.zeros(spec.dim))
        self.register_buffer("action_std", torch.ones(spec.dim))

    def logit_scale(self) -> torch.Tensor:
        """exp of the learnable log scale, clamped at 100 as in CLIP."""
        return self.log_logit_scale.exp().clamp(max=MAX_LOGIT_SCALE)

    def set_action_stats(self, stats: ActionStats) -> None:
        """Store per-dimension mean/std (A,) used to normalise every action before encoding."""
        mean, std = checked_stats(stats, self.config.actions.dim, "action", "A")
        self.action_mean.copy_(mean)
        self.action_std.copy_(std)

    def action_stats(self) -> ActionStats:
        return ActionStats(self.action_mean.cpu().numpy().copy(), self.action_std.cpu().numpy().copy())

    def set_state_stats(self, stats: ActionStats) -> None:
        """Store per-dimension mean/std (S,) of the proprio state (`ActionStats.from_actions(data.states)`)."""
        if not self.state_dim:
            raise ValueError("this head reads no proprio state (VerifierConfig.state_dim = 0)")
        mean, std = checked_stats(stats, self.state_dim, "state", "S", "VerifierConfig.state_dim")
        self.state_mean.copy_(mean)
        self.state_std.copy_(std)

    def embed_state(self, states: torch.Tensor | None, batch: int) -> torch.Tensor:
        """states (B, S) float -> (B, W); the error names what is missing or misshapen."""
        if states is None:
            raise ValueError(
                f"this verifier reads the proprio state (VerifierConfig.state_dim = {self.state_dim}); pass "
                f"states (B, {self.state_dim}), e.g. the observation's \"observation/state\""
            )
        if not isinstance(states, torch.Tensor):
            states = torch.as_tensor(states)
        if states.ndim != 2 or states.shape != (batch, self.state_dim):
            raise ValueError(f"states must be (B, S) = ({batch}, {self.state_dim}), got {tuple(states.shape)}")
        states = states.to(device=self.state_mean.device, dtype=torch.float32)
        if not torch.isfinite(states).all():
            raise ValueError("states contain NaN or Inf values")
        return self.state_proj((states - self.state_mean) / self.state_std)

    # -- context path ------------------------------------------------------------------------------------------
    def fuse(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """image (B,P,Di) + mask (B,P), text (B,L,Dt) + mask (B,L)[, proprio states (B,S)] -> F_combined (B, D),
        L2-normalised. `states` is read only by a head with `state_dim` > 0 (and required there)."""
        return self._fuse(image_tokens, image_mask, text_tokens, text_mask, states, attending=False)[0]

    def fuse_attending(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`fuse` and, from the same pass, `text_attention`'s map (B, P): what the grounding loss trains."""
        context, attention = self._fuse(image_tokens, image_mask, text_tokens, text_mask, states, attending=True)
        assert attention is not None
        return context, attention

    def _fuse(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None,
        attending: bool,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        check_context_features(
            image_tokens, image_mask, text_tokens, text_mask, self.image_dim, self.text_dim
        )
        image_mask, text_mask = image_mask.bool(), text_mask.bool()
        patches = self.image_proj(image_tokens.float())  # (B, P, W)
        text = self.text_proj(text_tokens.float())  # (B, L, W)
        x, attention = text, None
        for i, block in enumerate(self.fusion):
            if attending and i == 0:
                x, weights = block.forward_with_weights(x, patches, ~image_mask)
                attention = masked_mean(weights, text_mask)  # (B, P)
            else:
                x = block(x, patches, ~image_mask)  # each text token gathers the patches it refers to
        visual = masked_mean(x, text_mask)  # instruction-relevant visual features, (B, W)
        words = masked_mean(text, text_mask)  # (B, W)
        parts = [visual, words, visual * words]
        if self.state_dim:
            parts.append(self.embed_state(states, visual.shape[0]).to(visual.dtype))
        fused = self.fuse_mlp(torch.cat(parts, dim=-1))
        return F.normalize(fused, dim=-1), attention

    def text_attention(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Where the instruction looks: the first fusion layer's attention over the patches, averaged over its
        heads and the real text tokens -> (B, P), each row a distribution over the real patches. `fuse`'s
        inputs (`states` is accepted and unused), so a context source's tuple passes as is."""
        del states
        check_context_features(image_tokens, image_mask, text_tokens, text_mask, self.image_dim, self.text_dim)
        block = self.fusion[0]
        patches, text = self.image_proj(image_tokens.float()), self.text_proj(text_tokens.float())
        _, weights = block.attn.forward_with_weights(block.norm_q(text), block.norm_kv(patches), ~image_mask.bool())
        return masked_mean(weights, text_mask.bool())

    # -- action path -------------------------------------------------------------------------------------------
    def encode_actions(
        self,
        histories: torch.Tensor,
        chunks: torch.Tensor,
        history_mask: torch.Tensor | None = None,
        chunk_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """histories (B,C,A), chunks (B,T,A), masks (B,C)/(B,T) bool (True = real step) -> A (B, D) L2-normalised."""
        history_mask, chunk_mask = check_actions(
            histories, chunks, history_mask, chunk_mask, self.config.actions
        )
        device = self.action_pos.device
        steps = torch.cat([histories, chunks], dim=1).to(device=device, dtype=torch.float32)  # (B, C+T, A)
        valid = torch.cat([history_mask, chunk_mask], dim=1).to(device)  # (B, C+T)
        x = self.action_in((steps - self.action_mean) / self.action_std)
        x = x + self.action_pos + self.action_segment(self.segment_ids)
        x = torch.cat([self.action_cls.expand(x.shape[0], -1, -1), x], dim=1)  # (B, 1+C+T, W)
        # padded steps are keys nobody may attend to, so their values never reach the CLS output
        pad = torch.cat([torch.zeros_like(valid[:, :1]), ~valid], dim=1)
        # Only the CLS output is read, so at inference the last layer computes the CLS position alone: the K·M
        # candidates' critical path (paper §4.5) drops by a third (`benchmarks/latency.py`), values equal up to
        # float rounding (~1e-7). Training keeps every position: the recorded runs' checkpoints reproduce bit for bit.
        keep = None if self.training else 1
        x = self.action_encoder(x, src_key_padding_mask=pad, keep=keep)
        return F.normalize(self.action_out(x[:, 0]), dim=-1)


# ----------------------------------------------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------------------------------------------
def check_context_features(
    image_tokens: torch.Tensor,
    image_mask: torch.Tensor,
    text_tokens: torch.Tensor,
    text_mask: torch.Tensor,
    image_dim: int,
    text_dim: int,
) -> None:
    """Raise ValueError naming the first feature tensor whose shape does not fit."""
    if image_tokens.ndim != 3 or image_tokens.shape[-1] != image_dim:
        raise ValueError(f"image_tokens must be (B, P, {image_dim}), got {tuple(image_tokens.shape)}")
    if text_tokens.ndim != 3 or text_tokens.shape[-1] != text_dim:
        raise ValueError(f"text_tokens must be (B, L, {text_dim}), got {tuple(text_tokens.shape)}")
    if image_mask.shape != image_tokens.shape[:2]:
        raise ValueError(f"image_mask must be {tuple(image_tokens.shape[:2])}, got {tuple(image_mask.shape)}")
    if text_mask.shape != text_tokens.shape[:2]:
        raise ValueError(f"text_mask must be {tuple(text_tokens.shape[:2])}, got {tuple(text_mask.shape)}")
    if image_tokens.shape[0] != text_tokens.shape[0]:
        raise ValueError(
            f"batch sizes differ: {image_tokens.shape[0]} images but {text_tokens.shape[0]} instructions"
        )
    if not image_mask.bool().any(1).all():
        raise ValueError("every image needs at least one valid patch (an image_mask row is all False)")
    if not text_mask.bool().any(1).all():
        raise ValueError("every instruction needs at least one valid token (a text_mask row is all False)")


def check_actions(
    histories: torch.Tensor,
    chunks: torch.Tensor,
    history_mask: torch.Tensor | None,
    chunk_mask: torch.Tensor | None,
    spec: ActionSpec,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate one action batch against `spec`; return the (B, C) and (B, T) bool masks (all True if None)."""
    for name, x, steps, what in (
        ("histories", histories, spec.history, "C"),
        ("chunks", chunks, spec.chunk, "T"),
    ):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim != 3:
            raise ValueError(
                f"{name} must be (B, {what}, A) = (B, {steps}, {spec.dim}), got {tuple(x.shape)}"
            )
        if x.shape[-1] != spec.dim:
            raise ValueError(
                f"{name} action dimension: expected A={spec.dim}, got {x.shape[-1]} (shape {tuple(x.shape)})"
            )
        if x.shape[1] != steps:
            raise ValueError(
                f"{name} must have {what}={steps} steps, got {x.shape[1]} (shape {tuple(x.shape)})"
            )
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a float tensor, got {x.dtype}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or Inf values; padded steps must hold zeros")
    if histories.shape[0] != chunks.shape[0]:
        raise ValueError(
            f"batch sizes differ: histories has {histories.shape[0]} rows, chunks {chunks.shape[0]}"
        )
    masks = []
    for name, mask, x in (("history_mask", history_mask, histories), ("chunk_mask", chunk_mask, chunks)):
        if mask is None:
            mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
        elif tuple(mask.shape) != tuple(x.shape[:2]):
            raise ValueError(f"{name} must be {tuple(x.shape[:2])}, got {tuple(mask.shape)}")
        masks.append(mask.bool())
    return masks[0], masks[1]


def check_batch(n_images: int, instructions: list[str]) -> None:
    check_texts(instructions)
    if len(instructions) != n_images:
        raise ValueError(f"batch sizes differ: {n_images} images but {len(instructions)} instructions")


# ----------------------------------------------------------------------------------------------------------------
# scoring and the text cache (shared with ensembles)
# ----------------------------------------------------------------------------------------------------------------
def cosine_scores(context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Cosine of context (B, D) with actions (B, N, D) -> (B, N); or context (D,) with actions (N, D) -> (N,)."""
    if context.ndim == 1 and actions.ndim == 2:
        return cosine_scores(context[None], actions[None])[0]
    if context.ndim != 2 or actions.ndim != 3:
        raise ValueError(
            f"score takes context (B, D) with actions (B, N, D), or (D,) with (N, D); "
            f"got {tuple(context.shape)} and {tuple(actions.shape)}"
        )
    if context.shape[0] != actions.shape[0] or context.shape[-1] != actions.shape[-1]:
        raise ValueError(
            f"context {tuple(context.shape)} and actions {tuple(actions.shape)} disagree on B or D"
        )
    context = F.normalize(context, dim=-1)
    actions = F.normalize(actions, dim=-1)
    return torch.einsum("bd,bnd->bn", context, actions.to(context.dtype))


def reads_state(verifier: Any) -> bool:
    """Whether a verifier-like object's context path reads the proprio state (`state_dim` > 0)."""
    return bool(getattr(verifier, "state_dim", 0))


def encode_context_at(verifier: Any, images: torch.Tensor, instructions: list[str], states: Any) -> torch.Tensor:
    """`verifier.encode_context` with the proprio state passed only to a verifier that reads it, so verifier-like
    objects with the paper's two-argument signature keep working."""
    if reads_state(verifier):
        return verifier.encode_context(images, instructions, torch.as_tensor(states).float())
    return verifier.encode_context(images, instructions)


def pad_tokens(items: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack per-text (L_i, D) tokens + (L_i,) masks into (B, max L, D) and (B, max L), zero/False padded."""
    length = max(t.shape[0] for t, _ in items)
    tokens = items[0][0].new_zeros(len(items), length, items[0][0].shape[-1])
    mask = torch.zeros(len(items), length, dtype=torch.bool, device=tokens.device)
    for i, (t, m) in enumerate(items):
        tokens[i, : t.shape[0]] = t
        mask[i, : m.shape[0]] = m
    return tokens, mask


class TextFeatureCache:
    """Per-instruction text-tower features kept from boot time (paper §3.3: embeddings cached before the robot moves).

    Features are stored trimmed to each instruction's own tokens, so a cached and a freshly computed
    instruction give identical context embeddings regardless of what else was in the batch. At most
    `max_entries` instructions are kept, least recently used evicted first, so a server fed ever-new prompts
    stays bounded; an evicted instruction is simply recomputed (same features) when it comes back.
    """

    def __init__(self, max_entries: int = 1024) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = max_entries
        self._store: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self._lock = threading.Lock()  # a context worker may look up while another thread adds

    def __len__(self) -> int:
        return len(self._store)

    def __contains__(self, text: str) -> bool:
        return text in self._store

    def clear(self) -> None:
        with self._lock:
            self._store.clear()

    def _get(self, texts: list[str]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """The cached entries among `texts`, each marked as just used."""
        with self._lock:
            hits = {t: self._store[t] for t in dict.fromkeys(texts) if t in self._store}
            for t in hits:
                self._store.move_to_end(t)
        return hits

    @staticmethod
    def _compute(backbone: Backbone, texts: list[str]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        tokens, mask = backbone.encode_texts(texts)
        out = []
        for i in range(len(texts)):
            n = int(mask[i].nonzero().max()) + 1 if mask[i].any() else 1
            out.append((tokens[i, :n], mask[i, :n]))
        return out

    def add(self, backbone: Backbone, texts: list[str]) -> None:
        check_texts(texts)
        hits = self._get(texts)
        todo = [t for t in dict.fromkeys(texts) if t not in hits]
        fresh = self._compute(backbone, todo) if todo else []  # outside the lock: the text tower is slow
        with self._lock:
            self._store.update(zip(todo, fresh))
            while len(self._store) > self.max_entries:
                self._store.popitem(last=False)

    def lookup(self, backbone: Backbone, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """B instructions -> (B, L, Dt), (B, L); misses are computed now but not stored (memory stays bounded)."""
        check_texts(texts)
        found = self._get(texts)
        misses = [t for t in dict.fromkeys(texts) if t not in found]
        found.update(zip(misses, self._compute(backbone, misses)) if misses else {})
        device = backbone.device
        items = [found[t] for t in texts]
        tokens, mask = pad_tokens([(t.to(device), m.to(device)) for t, m in items])
        return tokens, mask


# ----------------------------------------------------------------------------------------------------------------
# checkpoints: config.json + model.safetensors, written atomically, never unpickled
# ----------------------------------------------------------------------------------------------------------------
def write_checkpoint(directory: str | Path, meta: dict[str, Any], tensors: dict[str, torch.Tensor]) -> Path:
    """Write config.json + model.safetensors into a temp folder next to `directory`, then rename it into place."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp / WEIGHTS_FILE))
        meta = {**meta, SHA256_KEY: {WEIGHTS_FILE: file_sha256(tmp / WEIGHTS_FILE)}}  # checked on load
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        old = None
        if directory.exists() or directory.is_symlink():
            # a fresh name each time: a copy that could not be removed never blocks the next save
            old = directory.with_name(f".{directory.name}.old.{os.getpid()}.{uuid.uuid4().hex[:8]}")
            os.replace(directory, old)
        os.replace(tmp, directory)
        if old is not None:
            if old.is_symlink():
                old.unlink()  # a link to a checkpoint elsewhere: drop the link, spare its target
            else:
                shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return directory


def read_checkpoint(
    directory: str | Path, expected_type: str | None = None
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(metadata, tensors) of a checkpoint folder; CheckpointError names the missing or broken part."""
    from safetensors.torch import load_file

    directory = Path(directory)
    meta = read_checkpoint_meta(directory)
    if expected_type is not None and meta["type"] != expected_type:
        raise CheckpointError(
            f"{directory} holds a {meta['type']!r} checkpoint, not a {expected_type!r}; "
            "load it with cover.ensemble.load_verifier, which detects the type"
        )
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(
            f"{weights} is missing; a checkpoint folder needs {CONFIG_FILE} and {WEIGHTS_FILE}"
        )
    try:
        tensors = load_file(str(weights))  # parsing untrusted bytes is safe with safetensors
    except Exception as e:  # safetensors raises its own error type for truncated or corrupt files
        raise CheckpointError(
            f"{weights} is corrupt or truncated ({type(e).__name__}: {e}); re-save the model"
        ) from e
    # A flipped bit inside a tensor still parses: only the digest recorded at save time catches it.
    verify_sha256(weights, meta.get(SHA256_KEY, {}).get(WEIGHTS_FILE), CheckpointError)
    check_finite(tensors, weights, CheckpointError)
    return meta, tensors


def read_checkpoint_meta(directory: str | Path) -> dict[str, Any]:
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"no checkpoint folder at {directory}")
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(
            f"{path} is missing; a checkpoint folder needs {CONFIG_FILE} and {WEIGHTS_FILE}"
        )
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is not valid JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT or "config" not in meta:
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} config (missing 'format' or 'config')")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {meta.get('version')}, this code reads {CHECKPOINT_VERSION}"
        )
    if meta.get("type") not in ("verifier", "ensemble", "privileged"):
        raise CheckpointError(f"{path} has unknown checkpoint type {meta.get('type')!r}")
    digests = meta.get(SHA256_KEY, {})  # absent in checkpoints written before digests were recorded
    if not isinstance(digests, dict) or not all(isinstance(v, str) for v in digests.values()):
        raise CheckpointError(f"{path} has a malformed {SHA256_KEY!r} field (expected {{file: hex digest}})")
    try:
        meta["config"] = VerifierConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path} holds a config that does not parse: {e}") from e
    return meta


def load_module_strict(
    module: nn.Module, tensors: dict[str, torch.Tensor], prefix: str, source: Path
) -> None:
    """Load `prefix`-ed tensors into module; CheckpointError names any missing, unexpected or mis-shaped key."""
    own = module.state_dict()
    got = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(got))
    unexpected = sorted(set(got) - set(own))
    if missing:
        raise CheckpointError(
            f"{source}: key {prefix}{missing[0]} is missing ({len(missing)} missing in all)"
        )
    if unexpected:
        raise CheckpointError(
            f"{source}: unexpected key {prefix}{unexpected[0]} ({len(unexpected)} unexpected); "
            "the weights do not match config.json"
        )
    for k, v in got.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise CheckpointError(
                f"{source}: key {prefix}{k} has shape {tuple(v.shape)} but config.json implies {tuple(own[k].shape)}"
            )
    module.load_state_dict(got, strict=True)


def checkpoint_tensors(backbone: Backbone, heads: dict[str, nn.Module]) -> dict[str, torch.Tensor]:
    """Head weights under their prefixes, plus the image tower only when it was trained end-to-end."""
    tensors: dict[str, torch.Tensor] = {}
    for prefix, head in heads.items():
        tensors.update({prefix + k: v for k, v in head.state_dict().items()})
    if backbone.image_trainable:
        tensors.update({"backbone.image_tower." + k: v for k, v in backbone.image_tower.state_dict().items()})
    return tensors


def checkpoint_meta(kind: str, config: VerifierConfig, backbone: Backbone, members: int) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "type": kind,
        "members": members,
        "backbone_cache_key": backbone.cache_key,
        "config": config.to_dict(),
    }


def resolve_backbone(
    meta: dict[str, Any], tensors: dict[str, torch.Tensor], backbone: Backbone | None, source: Path
) -> Backbone:
    """Build the checkpoint's backbone (or check a given one) and restore a trained image tower."""
    config: VerifierConfig = meta["config"]
    if backbone is None:
        backbone = build_backbone(config.backbone)
    elif backbone.cache_key != meta.get("backbone_cache_key"):
        log.warning("the backbone passed to from_pretrained differs from the one %s was trained with", source)
    if backbone.image_trainable:
        load_module_strict(backbone.image_tower, tensors, "backbone.image_tower.", source)
    return backbone


# ----------------------------------------------------------------------------------------------------------------
# the verifier
# ----------------------------------------------------------------------------------------------------------------
class VerifierScoring:
    """What a single verifier and an ensemble share on top of encode_context / encode_actions."""

    def score(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """context (B, D), actions (B, N, D) -> (B, N) cosine; also (D,), (N, D) -> (N,)."""
        return cosine_scores(context, actions)

    def encode_context_texts(
        self, image: torch.Tensor, instructions: list[str], states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One image (1, H, W, 3) uint8 [and its state (1, S)] under K instructions -> (K, D) contexts, the image
        tower run once."""
        check_images(image)
        if image.shape[0] != 1:
            raise ValueError(f"encode_context_texts takes one image (1, H, W, 3), got {tuple(image.shape)}")
        check_texts(instructions)
        image_tokens, image_mask = self.backbone.encode_images(image)
        text_tokens, text_mask = self.text_cache.lookup(self.backbone, instructions)
        k = len(instructions)
        return self.encode_context_features(
            image_tokens.expand(k, *image_tokens.shape[1:]), image_mask.expand(k, -1), text_tokens, text_mask,
            None if states is None else torch.as_tensor(states).reshape(1, -1).expand(k, -1),
        )

    def forward(
        self,
        images: torch.Tensor,
        instructions: list[str],
        histories: torch.Tensor,
        chunks: torch.Tensor,
        history_mask: torch.Tensor | None = None,
        chunk_mask: torch.Tensor | None = None,
        states: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One window batch -> (f (B, D), a (B, D)), the two sides of the InfoNCE logits."""
        return self.encode_context(images, instructions, states), self.encode_actions(
            histories, chunks, history_mask, chunk_mask
        )

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What an optimizer should see: the head(s), plus the image tower in end-to-end mode."""
        return [p for p in self.parameters() if p.requires_grad]


class Verifier(VerifierScoring, nn.Module):
    """Frozen backbone (outside the head) + one trainable `VerifierHead`."""

    def __init__(
        self, config: VerifierConfig, backbone: Backbone | None = None, head: VerifierHead | None = None
    ):
        super().__init__()
        self.config = config
        self.backbone = backbone if backbone is not None else build_backbone(config.backbone)
        self.head = (
            head
            if head is not None
            else VerifierHead(config, self.backbone.image_dim, self.backbone.text_dim)
        )
        check_head_fits(self.head, self.backbone)
        self.text_cache = TextFeatureCache()

    # -- context -----------------------------------------------------------------------------------------------
    def cache_texts(self, instructions: list[str]) -> None:
        """Boot time: compute and keep the text-tower features of these instructions."""
        self.text_cache.add(self.backbone, instructions)

    def encode_context(
        self, images: torch.Tensor, instructions: list[str], states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """images (B, H, W, 3) uint8 + B instructions [+ proprio states (B, S)] -> f (B, D) L2-normalised."""
        check_images(images)
        check_batch(images.shape[0], instructions)
        image_tokens, image_mask = self.backbone.encode_images(images)
        text_tokens, text_mask = self.text_cache.lookup(self.backbone, instructions)
        return self.head.fuse(image_tokens, image_mask, text_tokens, text_mask, states)

    def encode_context_features(
        self,
        image_tokens: torch.Tensor,
        image_mask: torch.Tensor,
        text_tokens: torch.Tensor,
        text_mask: torch.Tensor,
        states: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Precomputed tower features (B,P,Di)/(B,P), (B,L,Dt)/(B,L) [+ states (B,S)] -> f (B, D)."""
        return self.head.fuse(image_tokens, image_mask, text_tokens, text_mask, states)

    # -- actions and scores ------------------------------------------------------------------------------------
    def encode_actions(
        self,
        histories: torch.Tensor,
        chunks: torch.Tensor,
        history_mask: torch.Tensor | None = None,
        chunk_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """histories (B,C,A), chunks (B,T,A) -> a (B, D) L2-normalised."""
        return self.head.encode_actions(histories, chunks, history_mask, chunk_mask)

    def set_action_stats(self, stats: ActionStats) -> None:
        self.head.set_action_stats(stats)

    @property
    def state_dim(self) -> int:
        """S the context path reads (0 = none)."""
        return self.head.state_dim

    def logit_scale(self) -> torch.Tensor:
        return self.head.logit_scale()

    # -- checkpoints -------------------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """config.json (resolved config) + model.safetensors (head + action stats), atomically."""
        meta = checkpoint_meta("verifier", self.config, self.backbone, members=1)
        return write_checkpoint(directory, meta, checkpoint_tensors(self.backbone, {"head.": self.head}))

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, backbone: Backbone | None = None, device: str | torch.device = "cpu"
    ) -> Verifier:
        """Load a `save_pretrained` folder (head in eval mode); pass `backbone` to share already-built towers."""
        directory = Path(directory)
        meta, tensors = read_checkpoint(directory, expected_type="verifier")
        shared = backbone is not None
        backbone = resolve_backbone(meta, tensors, backbone, directory)
        head = VerifierHead(meta["config"], backbone.image_dim, backbone.text_dim)
        load_module_strict(head, tensors, "head.", directory)
        model = cls(meta["config"], backbone, head).to(device)
        # a shared backbone keeps the mode its owner set; everything loaded here starts in eval mode
        (model.head if shared else model).eval()
        return model


def check_head_fits(head: VerifierHead, backbone: Backbone) -> None:
    if (head.image_dim, head.text_dim) != (backbone.image_dim, backbone.text_dim):
        raise ValueError(
            f"head expects image/text dims {head.image_dim}/{head.text_dim} but the backbone gives "
            f"{backbone.image_dim}/{backbone.text_dim}; build the head from this backbone's dims"
        )
