"""The privileged verifier: a *diagnostic* ceiling, never a deployable model (issue "CoVer's effect, for real").

Its context tower reads the true object positions (`WindowDataset.objects`: presence, image and world position
of every vocabulary object and of the gripper, plus the object's identity) instead of pixels; everything else —
text tower, fusion, action encoder, loss, negatives, step budget — is the verifier's own. What it reaches offline
bounds what training the same head can reach with perfect perception: a gap between it and the pixel verifier
is a perception gap (the image tower), no gap is a head / objective / data gap.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cover.data.features import TokenTable
from cover.data.windows import WindowDataset
from cover.ensemble import combine_embeddings
from cover.verifier import TextFeatureCache, VerifierHead, cosine_scores, load_module_strict, read_checkpoint


def object_tokens(objects: np.ndarray) -> TokenTable:
    """(N, O, 6) [present, img x, img y, world x, y, z] -> a token table (N, O, 6 + O): the row plus a one-hot
    identity; the mask keeps present objects only."""
    if objects is None or objects.ndim != 3 or objects.shape[-1] != 6:
        raise ValueError(
            "the privileged verifier needs WindowDataset.objects (N, O, 6); regenerate the data with "
            "`cover data generate` (scene labels on)"
        )
    n, o, _ = objects.shape
    ident = np.broadcast_to(np.eye(o, dtype=np.float32), (n, o, o))
    tokens = np.concatenate([objects.astype(np.float32), ident], axis=-1)
    return TokenTable(tokens=tokens, mask=objects[..., 0] > 0.5, path=Path("privileged-objects"))


def _key(image: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).digest()


class PrivilegedVerifier:
    """Scores like a verifier (`cover.eval.offline.VerifierLike`), but looks each frame's true object labels up
    in the datasets it was given; a frame it does not know is an error."""

    def __init__(self, directory: str | Path, datasets: list[WindowDataset], backbone: Any = None) -> None:
        from cover.backbones import build_backbone

        meta, tensors = read_checkpoint(directory, expected_type="privileged")
        config = meta["config"]
        self.backbone = backbone or build_backbone(config.backbone)
        self.combine = meta.get("combine", "embeddings")
        self.heads = []
        for i in range(int(meta["members"])):
            head = VerifierHead(config, int(meta["image_dim"]), self.backbone.text_dim)
            load_module_strict(head, tensors, f"members.{i}.", Path(directory))
            self.heads.append(head.eval())
        self.text_cache = TextFeatureCache()
        self.rows: dict[bytes, tuple[int, int]] = {}
        self.tables = [object_tokens(d.objects) for d in datasets]
        for t, d in enumerate(datasets):
            for i in range(len(d)):
                self.rows.setdefault(_key(d.images[i]), (t, i))

    @torch.no_grad()
    def encode_context(
        self, images: torch.Tensor, instructions: list[str], states: torch.Tensor | None = None
    ) -> torch.Tensor:
        found = [self.rows.get(_key(img.numpy())) for img in images]
        if any(f is None for f in found):
            raise KeyError("a frame the privileged verifier has no object labels for; pass its dataset at init")
        tokens = torch.from_numpy(np.stack([self.tables[t].tokens[i] for t, i in found]))
        mask = torch.from_numpy(np.stack([self.tables[t].mask[i] for t, i in found]))
        text, text_mask = self.text_cache.lookup(self.backbone, list(instructions))
        return combine_embeddings([h.fuse(tokens, mask, text, text_mask, states) for h in self.heads], self.combine)

    @torch.no_grad()
    def encode_actions(self, histories, chunks, history_mask=None, chunk_mask=None) -> torch.Tensor:
        return combine_embeddings(
            [h.encode_actions(histories, chunks, history_mask, chunk_mask) for h in self.heads], self.combine
        )

    @property
    def state_dim(self) -> int:
        return self.heads[0].state_dim

    def score(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return cosine_scores(F.normalize(context, dim=-1), F.normalize(actions, dim=-1))


def train_privileged(
    cfg: Any, train: WindowDataset, val: WindowDataset | None, bank: dict | None, out_dir: str | Path,
    policy_samples: np.ndarray | None = None,
) -> Any:
    """`train_verifier` with object-label tokens in place of the image tower's (mode "cached")."""
    from cover.training.trainer import train_verifier

    tokens = (object_tokens(train.objects), None if val is None else object_tokens(val.objects))
    return train_verifier(cfg, train, val, bank, out_dir, policy_samples=policy_samples, image_tokens=tokens)
