"""Runtime monitor over verifier scores (paper appendix "Temporal Dynamics of Verifier Scores").

Successful rollouts keep high scores; failing ones tend to show a steady decline. The monitor keeps a
per-step trace (selected, best and mean score, chosen rephrase), flags low-confidence steps whose best
score falls below a threshold, reports the recent trend, and exports the trace as records / JSON for plots.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cover.atomic import write_text_atomic


@dataclass(frozen=True)
class StepScore:
    """One chunk boundary of one episode."""

    episode: int  # episode index since the monitor was created
    step: int  # chunk boundary within the episode
    selected: float  # s_{k*, j*}, the score of the executed chunk
    best: float  # max over all scored candidates
    mean: float  # mean over all scored candidates (unscored ones, e.g. skipped by the gate, excluded)
    k: int  # chosen rephrase index
    j: int  # chosen sample index
    rephrase: str  # the chosen rephrase l'_{k*}
    low_confidence: bool  # best < threshold: the verifier doubts every proposal


class ScoreMonitor:
    """Collects `StepScore`s; `threshold` marks low-confidence steps."""

    def __init__(self, threshold: float = 0.0) -> None:
        self.threshold = float(threshold)
        self.steps: list[StepScore] = []
        self._episode = -1
        self._step = 0

    def new_episode(self) -> None:
        self._episode += 1
        self._step = 0

    def record(self, scores: Any, k: int, j: int, rephrase: str, selected: float | None = None) -> StepScore:
        """Add one step from the (K, M) score grid (NaN = not scored) and the chosen (k, j)."""
        grid = np.asarray(scores, dtype=np.float64)
        finite = grid[np.isfinite(grid)]
        if finite.size == 0:
            raise ValueError("record() needs at least one finite score; got an all-NaN or empty grid")
        if self._episode < 0:
            self.new_episode()
        chosen = float(grid[k, j]) if selected is None else float(selected)
        best = float(finite.max())
        entry = StepScore(
            episode=self._episode,
            step=self._step,
            selected=chosen,
            best=best,
            mean=float(finite.mean()),
            k=int(k),
            j=int(j),
            rephrase=rephrase,
            low_confidence=best < self.threshold,
        )
        self.steps.append(entry)
        self._step += 1
        return entry

    def episode(self, index: int | None = None) -> list[StepScore]:
        """Steps of episode `index` (default: the current one)."""
        index = self._episode if index is None else index
        return [s for s in self.steps if s.episode == index]

    def trend(self, window: int = 5) -> float:
        """Least-squares slope of the selected score over the current episode's last `window` steps (per step).

        A persistently negative slope is the failure signature the paper describes; NaN with < 2 steps.
        """
        ys = np.array([s.selected for s in self.episode()[-window:]], dtype=np.float64)
        if ys.size < 2:
            return math.nan
        xs = np.arange(ys.size, dtype=np.float64)
        return float(np.polyfit(xs, ys, 1)[0])

    def low_confidence_steps(self) -> list[StepScore]:
        return [s for s in self.steps if s.low_confidence]

    def to_records(self) -> list[dict[str, Any]]:
        return [asdict(s) for s in self.steps]

    def save_json(self, path: str | Path) -> Path:
        """Write the trace as a JSON list of records (atomically)."""
        return write_text_atomic(path, json.dumps({"threshold": self.threshold, "steps": self.to_records()}, indent=1))
