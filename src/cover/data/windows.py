"""Array-backed verifier windows (paper §3.2: tuples (o_t, h_t, l, a_t)) and their episode-wise split."""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from cover.atomic import atomic_path


@dataclass
class ActionStats:
    """Per-dimension action statistics used to normalise actions; stored with every checkpoint."""

    mean: np.ndarray  # (A,) float32
    std: np.ndarray  # (A,) float32, floored so constant dimensions do not divide by zero

    @classmethod
    def from_actions(cls, actions: np.ndarray, mask: np.ndarray | None = None, min_std: float = 1e-3) -> ActionStats:
        """Statistics over (..., A) actions, counting only steps where `mask` (...) is True."""
        flat = actions.reshape(-1, actions.shape[-1]).astype(np.float64)
        if mask is not None:
            flat = flat[mask.reshape(-1)]
        if len(flat) == 0:
            raise ValueError("cannot compute action statistics from zero valid steps")
        return cls(flat.mean(0).astype(np.float32), np.maximum(flat.std(0), min_std).astype(np.float32))

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> ActionStats:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))


# privileged per-frame labels some datasets carry (None when absent)
OPTIONAL_ARRAYS = ("keypoints", "positions", "objects", "counterfactuals", "counterfactual_mask", "counterfactual_objects")


@dataclass
class WindowDataset:
    """N windows; shapes documented per field. Every array shares the leading dimension N."""

    images: np.ndarray  # (N, H, W, 3) uint8, the frame o_t
    states: np.ndarray  # (N, S) float32 proprio at t
    histories: np.ndarray  # (N, C, A) float32 actions t-C..t-1 (zeros where history_mask is False)
    history_mask: np.ndarray  # (N, C) bool
    chunks: np.ndarray  # (N, T, A) float32 actions t..t+T-1 (zeros where chunk_mask is False)
    chunk_mask: np.ndarray  # (N, T) bool
    task_index: np.ndarray  # (N,) int64 into `tasks`
    episode: np.ndarray  # (N,) int64 episode id
    timestep: np.ndarray  # (N,) int64 frame index within the episode
    tasks: list[str]  # template instruction per task index
    # (N, 2·P) float32 privileged image keypoints of the frame (x, y in [-1, 1] per point; our generated data:
    # target, receiver), a training signal only, never an observation; None when the dataset has none
    keypoints: np.ndarray | None = None
    # (N, 3·P) float32 privileged world positions (m) of the same points; None when the dataset has none
    positions: np.ndarray | None = None
    # (N, O+1, 6) float32 privileged scene label (`TabletopEnv.scene_objects`): per catalogue object, then the
    # gripper, [present, image x, image y, world x, y, z]; None when the dataset has none
    objects: np.ndarray | None = None
    # (N, NC, T, A) float32 what the expert would do for another task from the same state (imagined
    # counterfactual chunks, hard negatives); zero where `chunk_mask` is False, so the window's chunk_mask
    # applies to them as to `chunks`; None when the dataset has none
    counterfactuals: np.ndarray | None = None
    # (N, NC) bool: counterfactual c exists and covers every real step of the window's chunk
    counterfactual_mask: np.ndarray | None = None
    # (N, NC, 2) int64: the task counterfactual c is for, as the rows of its target and receiver in `objects`
    # (the object catalogue's order), -1 where c does not exist; None when the dataset does not record them
    counterfactual_objects: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.chunks.shape[-1])

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        n = self.images.shape[0]
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "tasks" or (f.name in OPTIONAL_ARRAYS and value is None):
                continue
            if not isinstance(value, np.ndarray):
                raise ValueError(f"WindowDataset.{f.name} must be a numpy array, got {type(value).__name__}")
            if value.shape[0] != n:
                raise ValueError(f"WindowDataset.{f.name} has {value.shape[0]} rows but images has {n}")
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"images must be (N, H, W, 3) uint8, got {self.images.shape} {self.images.dtype}")
        if self.histories.ndim != 3 or self.chunks.ndim != 3 or self.histories.shape[-1] != self.chunks.shape[-1]:
            raise ValueError(
                f"histories (N, C, A) and chunks (N, T, A) must share A, got {self.histories.shape} and {self.chunks.shape}"
            )
        if self.history_mask.shape != self.histories.shape[:2] or self.chunk_mask.shape != self.chunks.shape[:2]:
            raise ValueError("history_mask must be (N, C) and chunk_mask (N, T), matching histories and chunks")
        if self.keypoints is not None and (self.keypoints.ndim != 2 or self.keypoints.shape[1] % 2):
            raise ValueError(f"keypoints must be (N, 2·P) (x, y per point), got {self.keypoints.shape}")
        if self.positions is not None and (self.positions.ndim != 2 or self.positions.shape[1] % 3):
            raise ValueError(f"positions must be (N, 3·P) (x, y, z per point), got {self.positions.shape}")
        self._validate_scene_labels()
        for name in ("histories", "chunks", "states", "keypoints", "positions", "objects", "counterfactuals"):
            if getattr(self, name) is not None and not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"WindowDataset.{name} contains NaN or Inf values")
        if n and (self.task_index.min() < 0 or self.task_index.max() >= len(self.tasks)):
            raise ValueError(f"task_index out of range for {len(self.tasks)} tasks")
        if any(not t.strip() for t in self.tasks):
            raise ValueError("WindowDataset.tasks contains an empty instruction")

    def _validate_scene_labels(self) -> None:
        if self.objects is not None and (self.objects.ndim != 3 or self.objects.shape[2] != 6):
            raise ValueError(f"objects must be (N, O+1, 6) (present, image x, y, world x, y, z), got {self.objects.shape}")
        cf, mask = self.counterfactuals, self.counterfactual_mask
        if (cf is None) != (mask is None):
            raise ValueError("counterfactuals and counterfactual_mask come together: set both or neither")
        if cf is None and self.counterfactual_objects is not None:
            raise ValueError("counterfactual_objects name the tasks of counterfactual chunks; the dataset has none")
        if cf is None or mask is None:
            return
        n, t, a = self.chunks.shape
        if cf.ndim != 4 or cf.shape[2:] != (t, a):
            raise ValueError(f"counterfactuals must be (N, NC, T, A) = (N, NC, {t}, {a}) like chunks, got {cf.shape}")
        if mask.shape != cf.shape[:2] or mask.dtype != np.bool_:
            raise ValueError(f"counterfactual_mask must be (N, NC) = {cf.shape[:2]} bool, got {mask.shape} {mask.dtype}")
        objs = self.counterfactual_objects
        if objs is None:
            return
        if objs.shape != (*cf.shape[:2], 2) or objs.dtype != np.int64:
            raise ValueError(
                f"counterfactual_objects must be (N, NC, 2) = {(*cf.shape[:2], 2)} int64, got {objs.shape} {objs.dtype}"
            )
        rows = self.objects.shape[1] - 1 if self.objects is not None else None
        if rows is None:
            raise ValueError("counterfactual_objects index the scene label's object rows; the dataset has no objects")
        if objs.size and (objs.min() < -1 or objs.max() >= rows):
            raise ValueError(f"counterfactual_objects must be -1 or an object row in [0, {rows}), got "
                             f"[{objs.min()}, {objs.max()}]")

    def instruction(self, i: int) -> str:
        return self.tasks[int(self.task_index[i])]

    def subset(self, idx: np.ndarray) -> WindowDataset:
        idx = np.asarray(idx)
        arrays = {n: a[idx] for n, a in self._arrays().items()}
        return WindowDataset(**arrays, tasks=list(self.tasks))

    def template_mask(self, templates: list[str]) -> np.ndarray:
        """(N,) bool: whether each window's instruction template is one of `templates` (no window is copied)."""
        return np.isin(np.asarray(self.tasks, dtype=object)[self.task_index], list(templates))

    def of_templates(self, templates: list[str]) -> WindowDataset:
        """The windows whose instruction template is one of `templates` (e.g. those a rephrase bank covers)."""
        return self.subset(np.flatnonzero(self.template_mask(templates)))

    def _arrays(self) -> dict[str, np.ndarray]:
        """Every array field that is set (the optional labels only when present)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "tasks"}
        return {n: a for n, a in out.items() if a is not None}

    def split_by_episode(self, val_fraction: float, seed: int = 0) -> tuple[WindowDataset, WindowDataset]:
        """Train/val split by whole episodes, so no frame, neighbour or rephrase of a val window is trained on."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        return self._split_by(self.episode, "episode", val_fraction, seed)

    def split_by_template(self, val_fraction: float, seed: int = 0) -> tuple[WindowDataset, WindowDataset]:
        """Train/val split by whole instruction templates: no val template (nor any rephrase of it, since a bank
        pairs rephrases with their own template's windows only) is trained on. Episodes follow their template."""
        return self._split_by(self.task_index, "template", val_fraction, seed)

    def _split_by(self, keys: np.ndarray, what: str, val_fraction: float, seed: int) -> tuple[WindowDataset, WindowDataset]:
        """Hold out a seeded `val_fraction` of the distinct `keys` (at least one, never all) with all their windows."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        used = np.unique(keys)
        if len(used) < 2:
            raise ValueError(f"a split by {what} needs at least 2 {what}s")
        rng = np.random.default_rng(seed)
        n_val = min(len(used) - 1, max(1, round(len(used) * val_fraction)))
        is_val = np.isin(keys, rng.choice(used, size=n_val, replace=False))
        return self.subset(np.flatnonzero(~is_val)), self.subset(np.flatnonzero(is_val))

    def action_stats(self) -> ActionStats:
        """Statistics over every real step of every window's history and chunk."""
        actions = np.concatenate([self.histories, self.chunks], axis=1)
        mask = np.concatenate([self.history_mask, self.chunk_mask], axis=1)
        return ActionStats.from_actions(actions, mask)

    def save(self, path: str | Path) -> None:
        """Write an .npz atomically (temp file, then rename)."""
        arrays = self._arrays()
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, tasks_json=np.asarray(json.dumps(self.tasks)), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> WindowDataset:
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {
                    f.name: z[f.name]
                    for f in fields(cls)
                    if f.name != "tasks" and (f.name not in OPTIONAL_ARRAYS or f.name in z.files)
                }
                tasks = json.loads(str(z["tasks_json"]))
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path} is not a readable WindowDataset .npz file ({e})") from e
        return cls(**arrays, tasks=tasks)


def concat_windows(parts: list[WindowDataset]) -> WindowDataset:
    """One WindowDataset from several (e.g. expert demos + policy-driven, expert-labelled episodes).

    Tasks are merged by instruction (the first part's order, then new ones), task indices remapped to them, and
    each part's episode ids offset past the previous parts' so no two episodes share an id (a split by episode
    stays a split by episode). Every part must carry the same optional labels and array shapes."""
    if not parts:
        raise ValueError("concat_windows needs at least one WindowDataset")
    names = set(parts[0]._arrays())
    for i, part in enumerate(parts[1:], 1):
        if set(part._arrays()) != names:
            raise ValueError(
                f"part {i} has arrays {sorted(set(part._arrays()))}, part 0 has {sorted(names)}: "
                "every part must carry the same labels (generate them with the same scene_labels setting)"
            )
    tasks: list[str] = []
    for part in parts:
        tasks += [t for t in part.tasks if t not in tasks]
    arrays: dict[str, list[np.ndarray]] = {n: [] for n in names}
    offset = 0
    for part in parts:
        remap = np.asarray([tasks.index(t) for t in part.tasks], dtype=np.int64)
        for n, a in part._arrays().items():
            if n == "task_index":
                a = remap[a]
            elif n == "episode":
                a = a + offset
            arrays[n].append(a)
        if len(part):
            offset = int(arrays["episode"][-1].max()) + 1
    try:
        merged = {n: np.concatenate(a) for n, a in arrays.items()}
    except ValueError as e:
        raise ValueError(f"the parts' array shapes differ ({e}); they need the same image size and window") from e
    return WindowDataset(**merged, tasks=tasks)


def build_windows(
    actions: np.ndarray, history: int, chunk: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut one episode's (L, A) actions into L windows: histories (L,C,A), history_mask, chunks (L,T,A), chunk_mask.

    Steps before the episode start and after its end are zero-padded with mask False.
    """
    length, dim = actions.shape
    padded = np.zeros((history + length + chunk, dim), dtype=np.float32)
    padded[history : history + length] = actions
    valid = np.zeros(history + length + chunk, dtype=bool)
    valid[history : history + length] = True
    t = np.arange(length)[:, None]
    hist_idx = t + np.arange(history)[None, :]  # padded index of steps t-C..t-1
    chunk_idx = t + history + np.arange(chunk)[None, :]  # padded index of steps t..t+T-1
    return padded[hist_idx], valid[hist_idx], padded[chunk_idx], valid[chunk_idx]


def driven_windows(
    executed: np.ndarray, expert_chunks: np.ndarray, history: int, chunk: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Windows of a driven episode: histories from the (L, A) actions that ran (as `build_windows`), chunks from
    the (L, Ts, A) expert chunk imagined at each frame, cut to `chunk` steps or zero-padded with mask False."""
    length = executed.shape[0]
    if expert_chunks.ndim != 3 or expert_chunks.shape[0] != length or expert_chunks.shape[2] != executed.shape[1]:
        raise ValueError(
            f"expert_chunks must be (L, T, A) = ({length}, T, {executed.shape[1]}), got {expert_chunks.shape}"
        )
    hist, hmask, _, _ = build_windows(executed, history, chunk)
    chunks, cmask = fit_steps(expert_chunks, chunk)
    return hist, hmask, chunks, cmask


def fit_steps(chunks: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Chunks (..., Ts, A) -> (..., T, A) float32, cut to T steps or zero-padded, and the (..., T) mask of real
    steps (numpy; `cover.inference.verified.fit_chunks` is the same on torch tensors at deployment)."""
    keep = min(t, chunks.shape[-2])
    out = np.zeros((*chunks.shape[:-2], t, chunks.shape[-1]), np.float32)
    out[..., :keep, :] = chunks[..., :keep, :]
    return out, np.broadcast_to(np.arange(t) < keep, out.shape[:-1]).copy()


def fit_counterfactuals(
    counterfactuals: np.ndarray, mask: np.ndarray, chunk_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Stored counterfactual chunks (L, NC, Ts, A) + mask (L, NC) -> (L, NC, T, A) + mask for windows whose
    chunks have T steps (`chunk_mask` (L, T)).

    Longer chunks are cut to T; shorter ones are zero-padded, and a counterfactual then stays valid only where
    the window's chunk has no real step beyond Ts. Steps where `chunk_mask` is False (past the episode's end)
    are zeroed, so one chunk_mask serves the true chunk and its counterfactuals alike.
    """
    stored, t = counterfactuals.shape[2], chunk_mask.shape[1]
    out, _ = fit_steps(counterfactuals, t)
    mask = np.asarray(mask, bool).copy()
    if t > stored:
        mask &= ~chunk_mask[:, stored:].any(axis=1, keepdims=True)
    out[~(chunk_mask[:, None, :] & mask[:, :, None])] = 0.0  # (L, NC, T) steps that are not real
    return out, mask
