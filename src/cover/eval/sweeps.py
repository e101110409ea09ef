"""Verifier scaling sweeps at embedded scale (paper §4.1, Fig. 4): top-1 retrieval vs five scaling axes.

Axes: rephrase multiplicity (curated banks of 8/16/32/64 phrasings per template), model size (verifier
presets), batch size (in-batch negatives), training epochs, and ensemble size (members differing only in
seed; embeddings averaged). Training and evaluation come in as callables so the sweep itself is only the
loop, the bookkeeping and the plot; `cover.eval.stages.sweeps` supplies the real ones.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

AXES = ("multiplicity", "model_size", "batch_size", "epochs", "ensemble_size")


@dataclass(frozen=True)
class SweepConfig:
    """Values tried along each axis; the other knobs stay at the base verifier config."""

    multiplicities: tuple[int, ...] = (8, 16, 32, 64)  # rephrases per template in the training bank
    model_sizes: tuple[str, ...] = ("tiny", "small", "base")  # verifier presets, smallest first
    batch_sizes: tuple[int, ...] = (16, 32, 64)  # contrastive batch (negatives per positive + 1)
    epochs: tuple[int, ...] = (1, 2, 4)  # passes over the augmented training set
    ensemble_sizes: tuple[int, ...] = (1, 2, 4, 8)  # members averaged at test time
    axes: tuple[str, ...] = AXES  # which axes to run
    base_steps: int = 200  # optimizer steps of every run (except along the epochs axis)
    base_batch_size: int = 64  # batch of every run (except along the batch-size axis)

    def __post_init__(self) -> None:
        unknown = set(self.axes) - set(AXES)
        if unknown:
            raise ValueError(f"unknown sweep axes {sorted(unknown)}; choose from {AXES}")


QUICK = SweepConfig(
    multiplicities=(2, 4, 8, 16), model_sizes=("tiny", "small"), batch_sizes=(16, 64), epochs=(1, 2),
    ensemble_sizes=(1, 2, 4), base_steps=80,
)
FULL = SweepConfig()


def run_sweeps(
    cfg: SweepConfig,
    train: Callable[[str, Any, int], Any],
    evaluate: Callable[[Any], float],
    combine: Callable[[Sequence[Any]], Any],
    progress: Callable[[str], None] | None = None,
) -> dict[str, list[tuple[Any, float]]]:
    """{axis: [(value, top-1 retrieval), ...]}.

    train(axis, value, seed) -> a trained verifier with that one knob changed;
    evaluate(verifier) -> held-out top-1 retrieval; combine(members) -> their ensemble.
    Ensemble sizes reuse the same members (seeds 0..n-1), as the paper trains them independently.
    """
    values = {
        "multiplicity": cfg.multiplicities,
        "model_size": cfg.model_sizes,
        "batch_size": cfg.batch_sizes,
        "epochs": cfg.epochs,
    }
    out: dict[str, list[tuple[Any, float]]] = {}
    for axis in cfg.axes:
        if axis == "ensemble_size":
            members = [train(axis, 1, seed) for seed in range(max(cfg.ensemble_sizes))]
            out[axis] = [(n, float(evaluate(combine(members[:n])))) for n in cfg.ensemble_sizes]
        else:
            out[axis] = [(v, float(evaluate(train(axis, v, 0)))) for v in values[axis]]
        log.info("sweep %s: %s", axis, out[axis])
        if progress:
            progress(axis)
    return out


def plot_sweeps(results: dict[str, list[tuple[Any, float]]], path: str | Path, chance: float | None = None) -> None:
    """One panel per axis: top-1 retrieval vs the axis value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cover.eval.report import save_figure

    axes_names = list(results)
    fig, axes = plt.subplots(1, len(axes_names), figsize=(3.2 * len(axes_names), 3.2), squeeze=False)
    for ax, name in zip(axes[0], axes_names):
        xs = [str(v) for v, _ in results[name]]
        ys = [100 * acc for _, acc in results[name]]
        ax.plot(xs, ys, "o-")
        if chance is not None:
            ax.axhline(100 * chance, color="grey", ls=":", lw=1)
        ax.set_title(name.replace("_", " "))
        ax.set_ylabel("top-1 retrieval (%)")
    save_figure(fig, path)
