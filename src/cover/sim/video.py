"""Writing rollout media: mp4 videos (imageio-ffmpeg) and captioned image grids (PNG), atomically."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cover.atomic import atomic_path


def _as_frames(frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or len(arr) == 0:
        raise ValueError(f"frames must be a non-empty (T, H, W, 3) sequence of images, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 images (0..255), got dtype {arr.dtype}")
    # H.264 in yuv420p needs even sides: pad the last row/column by repetition rather than resampling
    pad_h, pad_w = arr.shape[1] % 2, arr.shape[2] % 2
    if pad_h or pad_w:
        arr = np.pad(arr, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return arr


def record_video(frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike[str], fps: float = 5.0) -> Path:
    """Write `frames` ((T, H, W, 3) uint8) as an H.264 mp4 at `fps` (Bridge control rate by default); returns the path."""
    import imageio.v2 as imageio

    arr = _as_frames(frames)
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    out = Path(path)
    with atomic_path(out) as tmp:
        writer = imageio.get_writer(
            str(tmp), format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=1,
            ffmpeg_log_level="error",
        )
        try:
            for frame in arr:
                writer.append_data(frame)
        finally:
            writer.close()
    return out


def image_grid(images: Sequence[np.ndarray], captions: Sequence[str] | None = None, columns: int = 4) -> np.ndarray:
    """Tile equally sized (H, W, 3) uint8 images into rows of `columns`, each with an optional caption below.

    Captions may hold several lines ("\n"); every cell reserves room for the longest.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not images:
        raise ValueError("image_grid needs at least one image")
    h, w = images[0].shape[:2]
    if any(im.shape != images[0].shape for im in images):
        raise ValueError("image_grid needs images of one shape")
    if captions is not None and len(captions) != len(images):
        raise ValueError(f"got {len(captions)} captions for {len(images)} images")
    font = ImageFont.load_default()
    line_h = 13
    caption_h = 4 + line_h * max(c.count("\n") + 1 for c in captions) if captions is not None else 0
    rows = (len(images) + columns - 1) // columns
    canvas = Image.new("RGB", (columns * w, rows * (h + caption_h)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, im in enumerate(images):
        x, y = (i % columns) * w, (i // columns) * (h + caption_h)
        canvas.paste(Image.fromarray(im), (x, y))
        if captions is not None:
            for j, line in enumerate(captions[i].split("\n")):
                draw.text((x + 4, y + h + 2 + j * line_h), line, fill=(20, 20, 20), font=font)
    return np.asarray(canvas)


def save_png(image: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write an (H, W, 3) uint8 image as an optimised PNG, atomically."""
    from PIL import Image

    out = Path(path)
    with atomic_path(out) as tmp:
        Image.fromarray(np.asarray(image, np.uint8)).save(tmp, format="PNG", optimize=True)
    return out
