"""Training data from a named source: a LeRobot v3.0 folder, a saved WindowDataset `.npz`, or "synthetic"."""

from __future__ import annotations

from pathlib import Path

from cover.data.augment import load_rephrase_bank
from cover.data.windows import WindowDataset

SYNTHETIC = "synthetic"


def load_source(source: str, history: int, chunk: int, synthetic_preset: str = "small") -> WindowDataset:
    """All windows of `source`; C = history and T = chunk for LeRobot folders (an .npz keeps its own)."""
    if source == SYNTHETIC:
        from cover.data.synthetic import SyntheticConfig, make_synthetic, preset

        base = preset(synthetic_preset)
        return make_synthetic(SyntheticConfig(**{**base.__dict__, "history": history, "chunk": chunk}))
    path = Path(source).expanduser()
    if path.suffix == ".npz" and path.is_file():
        return WindowDataset.load(path)
    if path.is_dir() and (path / "meta" / "info.json").is_file():
        from cover.data.lerobot import load_windows  # pyarrow-backed reader, imported only when used

        return load_windows(path, history, chunk)
    raise FileNotFoundError(
        f"--data {source!r} is neither 'synthetic', a WindowDataset .npz file, nor a LeRobot v3.0 folder "
        "(one with meta/info.json); generate one with `cover data generate`"
    )


def load_split(
    source: str, history: int, chunk: int, val_fraction: float, seed: int, synthetic_preset: str = "small",
    by: str = "episode",
) -> tuple[WindowDataset, WindowDataset | None]:
    """(train, val) split by whole episodes or, with by="template", whole instruction templates (no frame or
    rephrase of a val episode / template is trained on); val_fraction 0 -> no validation set."""
    data = load_source(source, history, chunk, synthetic_preset)
    if val_fraction <= 0:
        return data, None
    if by == "template":
        return data.split_by_template(val_fraction, seed=seed)
    return data.split_by_episode(val_fraction, seed=seed)


def load_bank(path: str | Path | None, source: str) -> dict[str, list[str]] | None:
    """The rephrase bank at `path`; without one, the synthetic bank for synthetic data, else None (templates only)."""
    if path is not None:
        return load_rephrase_bank(path)
    if source == SYNTHETIC:
        from cover.data.synthetic import rephrase_bank

        return rephrase_bank()
    return None
