"""Disk cache of frozen-tower features (paper appendix "Training Computational Cost Analysis": frozen encoders
dominate the forward cost, so they run ONCE and every epoch, run and ensemble member reads their output).

Image tokens are stored per frame and text tokens per UNIQUE instruction string (rephrases included), each as a
memory-mapped `.npy` table in a folder named by a hash of the backbone's `cache_key`, the storage format, and the
content (image bytes or the text list). A folder is built under a temporary name and renamed into place, so a
reader sees a complete cache or none; `meta.json` records shapes and checksums, and a folder that fails them is
reported and rebuilt.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import torch

log = logging.getLogger(__name__)

CACHE_FORMAT = 1  # bump when the on-disk layout changes: old caches then miss instead of misreading
DEFAULT_ROOT = "~/.cache/cover/features"


class FeatureBackbone(Protocol):
    """What the cache needs of a `cover.backbones.Backbone`."""

    @property
    def cache_key(self) -> str: ...

    def encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class FeatureCacheConfig:
    """Where and how frozen features are cached."""

    root: str = DEFAULT_ROOT  # folder holding one sub-folder per (backbone, content) key
    dtype: Literal["float16", "float32"] = "float16"  # token storage; float16 halves disk and page-cache use
    batch_size: int = 64  # frames or strings per backbone call while building
    verify: Literal["size", "checksum"] = "checksum"  # on load: file sizes only, or full content checksums
    on_corrupt: Literal["rebuild", "error"] = "rebuild"  # what a damaged or mismatched cache folder triggers


class CacheError(RuntimeError):
    """A cache folder is damaged or does not match what was asked for."""


@dataclass
class TokenTable:
    """Memory-mapped per-item tokens: row i holds item i's (P, D) tokens and (P,) mask."""

    tokens: np.ndarray  # (N, P, D) float16/float32 memmap
    mask: np.ndarray  # (N, P) bool memmap
    path: Path  # the cache folder

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def gather(
        self, index: np.ndarray, device: torch.device | str = "cpu"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows `index` (B,) -> tokens (B, P, D) float32, mask (B, P) bool on `device`."""
        index = np.asarray(index)
        tokens = torch.from_numpy(np.ascontiguousarray(self.tokens[index])).to(device, non_blocking=True)
        mask = torch.from_numpy(np.ascontiguousarray(self.mask[index])).to(device, non_blocking=True)
        return tokens.float(), mask


@dataclass
class FeatureCache:
    """Image tokens per frame of one dataset (None: images are encoded on the fly) plus text tokens per instruction."""

    images: TokenTable | None
    texts: TokenTable
    text_index: dict[str, int]  # instruction string -> row of `texts`

    def text_rows(self, texts: list[str]) -> np.ndarray:
        missing = [t for t in texts if t not in self.text_index]
        if missing:
            raise KeyError(f"{len(missing)} instructions are not in the text cache, e.g. {missing[0]!r}")
        return np.asarray([self.text_index[t] for t in texts], dtype=np.int64)


def content_hash(images: np.ndarray) -> str:
    """Hash of the frames' bytes and shape, read in slabs so memory-mapped datasets are not loaded at once."""
    h = hashlib.blake2b(digest_size=16)
    h.update(json.dumps([list(images.shape), str(images.dtype)]).encode())
    step = max(1, (64 << 20) // max(1, images[0].nbytes)) if len(images) else 1
    for start in range(0, len(images), step):
        h.update(np.ascontiguousarray(images[start : start + step]).tobytes())
    return h.hexdigest()


def cache_key(backbone_key: str, kind: str, content: str, dtype: str) -> str:
    """Folder name: the backbone identity (weights + preprocessing), storage format and content together."""
    blob = json.dumps(
        {"backbone": backbone_key, "kind": kind, "content": content, "dtype": dtype, "format": CACHE_FORMAT}
    )
    return f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:24]}"


def _file_checksum(path: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(16 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _open_table(folder: Path, key: str, verify: str) -> TokenTable:
    """Open a finished cache folder, raising CacheError naming what does not match."""
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CacheError(f"{folder}: meta.json is missing or unreadable ({e})") from e
    if meta.get("key") != key or meta.get("format") != CACHE_FORMAT:
        raise CacheError(
            f"{folder}: written for key {meta.get('key')!r}, format {meta.get('format')}; expected {key!r}"
        )
    arrays = {}
    for name in ("tokens", "mask"):
        path = folder / f"{name}.npy"
        info = meta["files"][name]
        if not path.is_file() or path.stat().st_size != info["bytes"]:
            raise CacheError(f"{path} is missing or truncated (expected {info['bytes']} bytes)")
        if verify == "checksum" and _file_checksum(path) != info["checksum"]:
            raise CacheError(
                f"{path} does not match its recorded checksum (the file was modified or corrupted)"
            )
        try:
            arrays[name] = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as e:
            raise CacheError(f"{path} is not a readable .npy file ({e})") from e
        if list(arrays[name].shape) != info["shape"] or str(arrays[name].dtype) != info["dtype"]:
            raise CacheError(f"{path} holds {arrays[name].shape} {arrays[name].dtype}, meta.json says {info}")
    return TokenTable(tokens=arrays["tokens"], mask=arrays["mask"], path=folder)


def _encoded_batches(
    n: int,
    encode: Callable[[int, int], tuple[torch.Tensor, torch.Tensor]],
    cfg: FeatureCacheConfig,
    progress: Callable[[int], None] | None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    for start in range(0, n, cfg.batch_size):
        stop = min(n, start + cfg.batch_size)
        tok, msk = encode(start, stop)
        yield tok.detach().float().cpu().numpy().astype(cfg.dtype), msk.detach().cpu().numpy().astype(bool)
        if progress is not None:
            progress(stop - start)


def _write_table(
    folder: Path,
    key: str,
    n: int,
    encode: Callable[[int, int], tuple[torch.Tensor, torch.Tensor]],
    cfg: FeatureCacheConfig,
    progress: Callable[[int], None] | None,
    fixed_width: bool,
) -> None:
    """Encode items [0, n) in batches into a temp folder, then rename it to `folder` (atomic publish).

    fixed_width: every batch has the same token count P (images), so batches stream straight to disk;
    otherwise (texts, padded per batch) they are held until the longest is known, then padded to it.
    """
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    try:
        batches = _encoded_batches(n, encode, cfg, progress)
        first = next(batches)
        pending = [first] if fixed_width else [first, *batches]
        width = max(b[1].shape[1] for b in pending)
        tokens_mm = np.lib.format.open_memmap(
            tmp / "tokens.npy", mode="w+", dtype=cfg.dtype, shape=(n, width, first[0].shape[2])
        )
        mask_mm = np.lib.format.open_memmap(tmp / "mask.npy", mode="w+", dtype=bool, shape=(n, width))
        row = 0
        for tok_np, msk_np in itertools.chain(pending, batches if fixed_width else []):
            b, p = msk_np.shape
            if p > width:
                raise ValueError(f"the backbone returned {p} tokens for a batch after returning {width}")
            tokens_mm[row : row + b, :p] = tok_np  # open_memmap starts zeroed: padding stays 0 / False
            mask_mm[row : row + b, :p] = msk_np
            row += b
        tokens_mm.flush()
        mask_mm.flush()
        del tokens_mm, mask_mm
        files = {}
        for name in ("tokens", "mask"):
            path = tmp / f"{name}.npy"
            arr = np.load(path, mmap_mode="r")
            files[name] = {
                "shape": list(arr.shape),
                "dtype": str(arr.dtype),
                "bytes": path.stat().st_size,
                "checksum": _file_checksum(path),
            }
            del arr
        meta = {"key": key, "format": CACHE_FORMAT, "files": files}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        try:
            os.rename(tmp, folder)
        except OSError:
            if not folder.exists():
                raise
            log.info("another process published %s first; using its copy", folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _cached_table(
    key: str,
    n: int,
    encode: Callable[[int, int], tuple[torch.Tensor, torch.Tensor]],
    cfg: FeatureCacheConfig,
    progress: Callable[[int], None] | None,
    fixed_width: bool,
) -> tuple[TokenTable, bool]:
    """(table, hit): open the cache folder for `key`, or build it; a damaged folder is reported, then rebuilt."""
    if n < 1:
        raise ValueError("cannot cache features of zero items")
    folder = Path(cfg.root).expanduser() / key
    if folder.exists():
        try:
            table = _open_table(folder, key, cfg.verify)
            if len(table) != n:
                raise CacheError(f"{folder}: holds {len(table)} rows, expected {n}")
            return table, True
        except CacheError as e:
            if cfg.on_corrupt == "error":
                raise CacheError(f"{e}; delete {folder} to rebuild it") from e
            log.warning("feature cache %s is unusable (%s); rebuilding it", folder, e)
            shutil.rmtree(folder)
    log.info("building feature cache %s (%d items)", folder, n)
    _write_table(folder, key, n, encode, cfg, progress, fixed_width)
    return _open_table(folder, key, cfg.verify), False


@torch.no_grad()
def image_features(
    backbone: FeatureBackbone,
    images: np.ndarray,
    cfg: FeatureCacheConfig = FeatureCacheConfig(),
    progress: Callable[[int], None] | None = None,
) -> tuple[TokenTable, bool]:
    """Per-frame image tokens for (N, H, W, 3) uint8 frames; returns (table, cache_hit)."""
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (N, H, W, 3) uint8, got {images.shape} {images.dtype}")
    key = cache_key(backbone.cache_key, "img", content_hash(images), cfg.dtype)

    def encode(start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor]:
        return backbone.encode_images(torch.from_numpy(np.ascontiguousarray(images[start:stop])))

    return _cached_table(key, len(images), encode, cfg, progress, fixed_width=True)


@torch.no_grad()
def text_features(
    backbone: FeatureBackbone,
    texts: list[str],
    cfg: FeatureCacheConfig = FeatureCacheConfig(),
    progress: Callable[[int], None] | None = None,
) -> tuple[TokenTable, dict[str, int], bool]:
    """Text tokens per unique string of `texts`; returns (table, string -> row, cache_hit)."""
    unique = list(dict.fromkeys(texts))
    if not unique:
        raise ValueError("text_features needs at least one instruction")
    content = hashlib.sha256(json.dumps(unique).encode()).hexdigest()
    key = cache_key(backbone.cache_key, "txt", content, cfg.dtype)

    def encode(start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor]:
        return backbone.encode_texts(unique[start:stop])

    table, hit = _cached_table(key, len(unique), encode, cfg, progress, fixed_width=False)
    return table, {t: i for i, t in enumerate(unique)}, hit


def feature_cache(
    backbone: FeatureBackbone,
    images: np.ndarray | None,
    texts: list[str],
    cfg: FeatureCacheConfig = FeatureCacheConfig(),
) -> FeatureCache:
    """Image (unless `images` is None) and text caches for one dataset and its instruction strings."""
    image_table, image_hit = image_features(backbone, images, cfg) if images is not None else (None, None)
    text_table, index, text_hit = text_features(backbone, texts, cfg)
    log.info(
        "feature cache: images %s, texts %s",
        {True: "hit", False: "built", None: "not cached"}[image_hit],
        "hit" if text_hit else "built",
    )
    return FeatureCache(images=image_table, texts=text_table, text_index=index)
