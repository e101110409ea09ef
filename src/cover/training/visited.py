"""Training windows at the base policy's own states (DAgger-style, Ross et al., 2011), for the verifier.

The verifier's expert windows (`cover data generate`) hold the expert's states and the expert's action history;
at test time (paper §3.3, Alg. 2) it scores the policy's candidates at states the *policy* reached, after the
history the policy executed. Measured at such states (`cover.eval.visited`), a verifier trained on expert windows
alone ranks the candidates at chance in normalised units (docs/results.md, "The oracle in normalised units").

`visited_windows` turns a `VisitedStates` file recorded on the training mix
(`cover.eval.visited.collect_training_visited`: training scenes and layouts, never an evaluation task) into
training windows: the frame and proprio state the policy saw, its executed history, the scripted expert's chunk
from that state as the true chunk, and `samples` of the recorded K·M candidates as the window's policy
samples — the slots the same-scene negatives and the listwise ranking term (`cover.training.negatives`) rank by
their normalised distance to the expert's chunk. `join_visited` appends them to the expert windows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from cover.data.windows import WindowDataset, concat_windows, fit_steps

if TYPE_CHECKING:
    from cover.eval.visited import VisitedStates

# labels the expert windows carry and visited states do not; the verifier's training reads none of them (the
# counterfactuals' tasks are rows of `objects`, so they go with it: joined data has no mirrored pairs)
_SCENE_LABELS = ("keypoints", "positions", "objects", "counterfactual_objects")


def candidate_columns(num_rephrases: int, num_samples: int, count: int) -> np.ndarray:
    """`count` distinct candidate rows of a rephrase-major K·M grid, spread over the rephrases first: slot s takes
    rephrase k = s mod K and sample (k + s div K) mod M, so a full pass over the rephrases comes before a second
    sample of any of them, and the sample index varies with the rephrase."""
    k, m = num_rephrases, num_samples
    if not 1 <= count <= k * m:
        raise ValueError(f"count must be in [1, K·M = {k * m}], got {count}")
    s = np.arange(count)
    return (s % k) * m + (s % k + s // k) % m


def visited_windows(
    visited: VisitedStates, history: int, chunk: int, samples: int, exclude_templates: Iterable[str] = ()
) -> tuple[WindowDataset, np.ndarray]:
    """(windows, policy_samples (N, samples, chunk, A)) from `visited`'s decisions; decisions whose instruction
    is in `exclude_templates` (a verifier's held-out validation templates) are dropped.

    history: the C last executed actions each window keeps (at most the recorded ones); chunk: T, the expert
    chunk's steps kept (zero-padded and masked when the recorded chunk is shorter)."""
    if visited.timestep is None or visited.states is None:
        raise ValueError(
            "this visited-state file has no timesteps or proprio states (recorded before they were kept); collect "
            "it again with collect_training_visited"
        )
    c_rec = visited.histories.shape[1]
    if history < 1 or history > c_rec:
        raise ValueError(f"history must be in [1, {c_rec}] (the recorded executed actions), got {history}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    excluded = set(exclude_templates)
    keep = np.asarray([ins not in excluded for ins in visited.instructions], bool)
    if not keep.any():
        raise ValueError("every visited decision's instruction is an excluded template: nothing to train on")
    idx = np.flatnonzero(keep)
    tasks = list(dict.fromkeys(visited.instructions[i] for i in idx))
    task_index = np.asarray([tasks.index(visited.instructions[i]) for i in idx], np.int64)
    chunks, chunk_mask = fit_steps(visited.references[idx], chunk)
    cols = candidate_columns(visited.num_rephrases, visited.num_samples, samples)
    policy, _ = fit_steps(visited.candidates[idx][:, cols], chunk)
    windows = WindowDataset(
        images=visited.images[idx],
        states=np.asarray(visited.states[idx], np.float32),
        histories=visited.histories[idx, c_rec - history:].astype(np.float32),
        history_mask=visited.history_mask[idx, c_rec - history:],
        chunks=chunks,
        chunk_mask=chunk_mask,
        task_index=task_index,
        episode=np.asarray(visited.episode[idx], np.int64),
        timestep=np.asarray(visited.timestep[idx], np.int64),
        tasks=tasks,
    )
    return windows, policy


def join_visited(
    expert: WindowDataset, expert_samples: np.ndarray | None, visited: WindowDataset, visited_samples: np.ndarray
) -> tuple[WindowDataset, np.ndarray | None]:
    """The expert windows followed by the visited ones (episode ids offset past the expert's,
    `concat_windows`), with their policy samples in the same order (each part's first
    min(S_expert, S_visited) samples).

    The expert windows' scene labels (keypoints, positions, objects, counterfactual_objects) are dropped: visited states have none and the
    verifier does not read them. Counterfactual chunks stay; the visited windows get none (mask False), so no
    counterfactual slot of theirs enters a denominator."""
    if visited.images.shape[1:] != expert.images.shape[1:]:
        raise ValueError(
            f"visited frames are {visited.images.shape[1:]}, the expert windows' {expert.images.shape[1:]}: record "
            "the visited states at the data's image size"
        )
    first = dataclasses.replace(expert, **{name: None for name in _SCENE_LABELS})
    second = visited
    if expert.counterfactuals is not None:
        nc = expert.counterfactuals.shape[1]
        second = dataclasses.replace(
            visited,
            counterfactuals=np.zeros((len(visited), nc, *visited.chunks.shape[1:]), np.float32),
            counterfactual_mask=np.zeros((len(visited), nc), bool),
        )
    joined = concat_windows([first, second])
    if expert_samples is None:
        return joined, None
    s = min(expert_samples.shape[1], visited_samples.shape[1])
    return joined, np.concatenate([expert_samples[:, :s], visited_samples[:, :s]]).astype(np.float32)


def add_visited(
    train: WindowDataset, val: WindowDataset | None, samples: np.ndarray | None, visited: Sequence[VisitedStates]
) -> tuple[WindowDataset, np.ndarray | None, int]:
    """(train followed by the visited decisions' windows, their policy samples, the number of windows added): the
    windows take train's history and chunk sizes and as many policy samples as train has; none is of a `val`
    template (validation stays on templates never trained on)."""
    held_out = {val.instruction(i) for i in range(len(val))} if val is not None else set()
    count = samples.shape[1] if samples is not None else 1  # no policy negatives: the samples are dropped
    parts = [visited_windows(v, train.histories.shape[1], train.chunks.shape[1], count, held_out) for v in visited]
    windows = concat_windows([w for w, _ in parts])
    joined, joined_samples = join_visited(train, samples, windows, np.concatenate([s for _, s in parts]))
    return joined, joined_samples, len(windows)
