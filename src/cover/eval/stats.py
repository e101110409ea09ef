"""Uncertainty of closed-loop success rates, as pure functions: outcomes in, intervals out.

* `wilson_interval`: the Wilson score interval of one binomial proportion (one (row, task) cell). Unlike the
  normal approximation it stays inside [0, 1] and is not degenerate at 0 / n or n / n.
* `bootstrap_interval`: a percentile bootstrap of the average over tasks of per-task success rates (a row's
  ID or OOD average), and with a second set of outcomes, of the difference of two such averages under a PAIRED
  design: outcome j of task t in both sets comes from the same layout and seeds, so one resample of j's
  serves both (the layout-to-layout variation cancels in the difference). Tasks are resampled separately
  (stratified): each task's layouts are its own.

A difference is called significant only when its interval excludes 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval (same units as the estimate)."""

    estimate: float
    low: float
    high: float
    confidence: float

    @property
    def half_width(self) -> float:
        return 0.5 * (self.high - self.low)

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    def scaled(self, factor: float) -> Interval:
        """The same interval in other units (e.g. ×100 for percent)."""
        return Interval(factor * self.estimate, factor * self.low, factor * self.high, self.confidence)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "half_width": self.half_width, "significant": self.excludes_zero}


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """Wilson score interval of a proportion successes / n (as fractions in [0, 1])."""
    if n < 1:
        raise ValueError(f"a proportion needs n >= 1 trials, got n = {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n] = [0, {n}], got {successes}")
    z = _z(confidence)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # exact ends at 0 / n and n / n (the formula gives them up to rounding)
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return Interval(p, float(low), float(high), confidence)


def _as_tasks(outcomes: Sequence[Any], name: str) -> list[np.ndarray]:
    tasks = [np.asarray(o, dtype=np.float64).reshape(-1) for o in outcomes]
    if not tasks or any(len(t) == 0 for t in tasks):
        raise ValueError(f"{name} needs at least one task, each with at least one outcome")
    return tasks


def bootstrap_interval(
    outcomes: Sequence[Any],
    baseline: Sequence[Any] | None = None,
    num_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Interval:
    """Percentile-bootstrap interval of mean_t(mean(outcomes[t])), minus mean_t(mean(baseline[t])) when given.

    `outcomes[t]` holds task t's per-episode outcomes (0 / 1 or any number); `baseline[t]` must be paired with
    it: the same length, entry j from the same layout and seeds. Each resample draws, per task, indices with
    replacement and uses them for both sets.
    """
    a = _as_tasks(outcomes, "outcomes")
    b = _as_tasks(baseline, "baseline") if baseline is not None else None
    if b is not None and [len(t) for t in a] != [len(t) for t in b]:
        raise ValueError(
            f"paired outcomes need the same episodes per task, got {[len(t) for t in a]} vs {[len(t) for t in b]}"
        )
    if num_resamples < 1:
        raise ValueError(f"num_resamples must be >= 1, got {num_resamples}")
    _z(confidence)
    # per task: the per-episode differences (paired) or outcomes; resampling them is the paired bootstrap
    values = [x - y for x, y in zip(a, b)] if b is not None else a
    rng = np.random.default_rng(seed)
    means = np.zeros(num_resamples)
    for v in values:
        idx = rng.integers(0, len(v), size=(num_resamples, len(v)))  # (R, n_t)
        means += v[idx].mean(axis=1)
    means /= len(values)
    # float sums leave about 1e-16 where the exact mean is 0 (e.g. 1/5 + 2/5 - 3/5): an interval that ends at 0
    # would be called significant by that rounding alone. Means of 0 / 1 outcomes over tens of episodes differ
    # by far more than 1e-12, so rounding there removes only the noise.
    means = np.round(means, 12) + 0.0  # + 0.0: no -0.0
    estimate = float(np.round(np.mean([v.mean() for v in values]), 12) + 0.0)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return Interval(estimate, float(low), float(high), confidence)
