"""Checks that weights read from disk are the weights that were written: sha256 digests and finite values.

Every checkpoint writer records the sha256 of each weights file in its config.json; loaders recompute it
before parsing (a flipped bit in a tensor's bytes still parses as a valid safetensors file) and refuse
tensors holding NaN or inf (a model that diverged before it was saved).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import torch

SHA256_KEY = "sha256"  # config.json field: {weights file name: hex digest}


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(2**20):
            digest.update(block)
    return digest.hexdigest()


def verify_sha256(path: str | Path, expected: str | None, error: type[Exception] = ValueError) -> None:
    """Raise `error` naming `path` when its sha256 differs from the recorded one (None: nothing recorded)."""
    if expected is None:
        return
    actual = file_sha256(path)
    if actual != expected:
        raise error(
            f"{path} does not match the sha256 recorded in its config.json ({actual[:16]}... vs "
            f"{expected[:16]}...): the file is corrupt or was replaced; restore it or re-save the model"
        )


def check_finite(
    tensors: Mapping[str, torch.Tensor], path: str | Path, error: type[Exception] = ValueError
) -> None:
    """Raise `error` naming `path` and the first tensor that holds NaN or inf."""
    for key, value in tensors.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise error(
                f"{path}: tensor {key!r} holds {bad} non-finite value(s) of {value.numel()}; the model "
                "diverged before it was saved or the file is damaged; use an earlier checkpoint"
            )
