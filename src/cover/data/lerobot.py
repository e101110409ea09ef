"""LeRobot v3.0 datasets on local disk: an atomic writer, and a reader that yields verifier windows.

Layout (LeRobot `CODEBASE_VERSION = "v3.0"`; many episodes per file, relational metadata):

    meta/info.json                                   schema, fps, counts, path templates
    meta/stats.json                                  per-feature min/max/mean/std/count/quantiles
    meta/tasks.parquet                               task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, offsets, files, stats
    data/chunk-XXX/file-XXX.parquet                  one row per frame
    videos/<key>/chunk-XXX/file-XXX.mp4              only for `video` features

Frames hold `observation.state`, `action`, the camera (an `image` feature: PNG bytes in a struct
{bytes, path}, or a `video` feature decoded from mp4) and the bookkeeping columns `timestamp`,
`frame_index`, `episode_index`, `index`, `task_index`. The same reader serves our generated datasets and
users' real ones (e.g. Bridge V2 converted to LeRobot): only the feature keys differ (`FeatureKeys`).
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cover.data.windows import (
    OPTIONAL_ARRAYS,
    WindowDataset,
    build_windows,
    driven_windows,
    fit_counterfactuals,
)
from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

logger = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot default)
DEFAULT_DATA_FILE_SIZE_MB = 100  # a data file is closed once its frames reach this many MB
DEFAULT_VIDEO_FILE_SIZE_MB = 200
STAGE_SUFFIX = ".partial"  # staging folders: .<root name>.<writer pid>.<random>.partial next to root
_STAGE = re.compile(r"^\..+?(?:\.(?P<pid>\d+))?\.[^.]+\.partial$")
LEGACY_STAGE_AGE_S = 3600.0  # a staging folder without a pid in its name is stale after this long untouched
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # stats keys q01 q10 q50 q90 q99, as LeRobot writes them

# Columns every LeRobot frame carries; LeRobot lists them in info.json with shape (1,) and no names.
BOOKKEEPING_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CAMERA_DTYPES = ("image", "video")
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64", "bool")

# Keys of our generated datasets; the camera name follows LeRobot's Bridge V2 conversion.
IMAGE_KEY = "observation.images.image_0"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
# privileged per-frame labels of generated data: where the named objects are in image_0 (see
# `TabletopEnv.image_keypoints`); a training signal for policies, not an observation
KEYPOINTS_KEY = "observation.keypoints"
KEYPOINT_NAMES = ("target_x", "target_y", "receiver_x", "receiver_y")
# the same points in the world frame (m), LeRobot's name for privileged simulator state
POSITIONS_KEY = "observation.environment_state"
POSITION_NAMES = tuple(f"{who}_{axis}" for who in ("target", "receiver") for axis in "xyz")
# privileged scene label of generated data (`TabletopEnv.scene_objects`): a row per catalogue object, then the
# gripper, of OBJECT_FIELDS, flattened to ((O + 1)·6,); a training signal, never an observation
OBJECTS_KEY = "observation.objects"
OBJECT_FIELDS = ("present", "image_x", "image_y", "x", "y", "z")
# what the expert would do from the same state for another task (`cover.sim.expert.imagine_chunk`): NC chunks
# of T actions flattened to (NC·T·A,), and a (NC,) bool mask of which exist (see `cover.data.generate`)
COUNTERFACTUAL_KEY = "action.counterfactual"
COUNTERFACTUAL_MASK_KEY = "action.counterfactual_mask"
COUNTERFACTUAL_NAMES = ("other_target", "other_receiver")  # c = 0, 1
# which task each counterfactual chunk is for: per c, the row of its target and of its receiver in the scene
# label (`OBJECTS_KEY`, the object catalogue's order), -1 where c does not exist; (2·NC,) int64
COUNTERFACTUAL_OBJECTS_KEY = "action.counterfactual_objects"
COUNTERFACTUAL_ROLES = ("target", "receiver")
# driven (DAgger-style) episodes: the action that actually ran at each frame (the driver's or the expert's), and
# the expert's own T-step chunk from the frame's state (`imagine_chunk`). Verifier windows of such episodes take
# their history h_t from what ran and their future from that coherent expert chunk, so the head sees the history
# a deployed policy would have produced and learns what should come next, not what continues it
EXECUTED_KEY = "action.executed"
EXPERT_CHUNK_KEY = "action.expert_chunk"


class DatasetFormatError(ValueError):
    """A dataset folder that is not a readable LeRobot v3.0 dataset; the message names the file and the fix."""


# ----------------------------------------------------------------------------------------------- features


def camera_feature(height: int, width: int, video: bool = False, fps: int | None = None) -> dict[str, Any]:
    """info.json entry of an RGB camera stored as PNG frames (`image`) or an mp4 stream (`video`)."""
    feat: dict[str, Any] = {
        "dtype": "video" if video else "image",
        "shape": [int(height), int(width), 3],
        "names": ["height", "width", "channels"],
    }
    if video:
        feat["info"] = {
            "video.height": int(height),
            "video.width": int(width),
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        }
    return feat


def vector_feature(dim: int, names: Sequence[str] | None = None, dtype: str = "float32") -> dict[str, Any]:
    """info.json entry of a (dim,) numeric vector such as the state or the action."""
    if names is not None and len(names) != dim:
        raise ValueError(f"vector_feature got {len(names)} names for dim {dim}")
    return {"dtype": dtype, "shape": [int(dim)], "names": list(names) if names is not None else None}


BRIDGE_ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def default_features(
    image_size: int,
    state_dim: int,
    action_dim: int = 7,
    video: bool = False,
    fps: int = 5,
    keypoints: bool = False,
    object_names: Sequence[str] | None = None,
    counterfactual_chunk: int = 0,
    driven_chunk: int = 0,
) -> dict[str, dict[str, Any]]:
    """Features of our generated datasets: one square camera, the proprio state and the Bridge action, plus
    (`keypoints`) the target's and receiver's image positions under `KEYPOINTS_KEY` and their world positions
    under `POSITIONS_KEY`; (`object_names`, the rows of the scene label: catalogue objects then "gripper") the
    scene label under `OBJECTS_KEY`; (`counterfactual_chunk` = T > 0) len(COUNTERFACTUAL_NAMES) counterfactual
    chunks of T actions under `COUNTERFACTUAL_KEY`, their mask under `COUNTERFACTUAL_MASK_KEY` and the scene-label
    rows of their tasks' target and receiver under `COUNTERFACTUAL_OBJECTS_KEY`; (`driven_chunk` =
    T > 0, driven data) the executed action under `EXECUTED_KEY` and the expert's T-step chunk under
    `EXPERT_CHUNK_KEY`."""
    action_names = BRIDGE_ACTION_NAMES if action_dim == len(BRIDGE_ACTION_NAMES) else None
    features = {
        IMAGE_KEY: camera_feature(image_size, image_size, video=video, fps=fps),
        STATE_KEY: vector_feature(state_dim),
        ACTION_KEY: vector_feature(action_dim, action_names),
    }
    if keypoints:
        features[KEYPOINTS_KEY] = vector_feature(len(KEYPOINT_NAMES), KEYPOINT_NAMES)
        features[POSITIONS_KEY] = vector_feature(len(POSITION_NAMES), POSITION_NAMES)
    if object_names is not None:
        names = [f"{obj}_{f}" for obj in object_names for f in OBJECT_FIELDS]
        features[OBJECTS_KEY] = vector_feature(len(names), names)
    if counterfactual_chunk > 0:
        dim_names = action_names or [f"a{i}" for i in range(action_dim)]
        names = [f"{c}_t{t}_{d}" for c in COUNTERFACTUAL_NAMES for t in range(counterfactual_chunk) for d in dim_names]
        features[COUNTERFACTUAL_KEY] = vector_feature(len(names), names)
        features[COUNTERFACTUAL_MASK_KEY] = vector_feature(len(COUNTERFACTUAL_NAMES), COUNTERFACTUAL_NAMES, dtype="bool")
        roles = [f"{c}_{r}" for c in COUNTERFACTUAL_NAMES for r in COUNTERFACTUAL_ROLES]
        features[COUNTERFACTUAL_OBJECTS_KEY] = vector_feature(len(roles), roles, dtype="int64")
    if driven_chunk > 0:
        dim_names = action_names or [f"a{i}" for i in range(action_dim)]
        features[EXECUTED_KEY] = vector_feature(action_dim, action_names)
        features[EXPERT_CHUNK_KEY] = vector_feature(
            driven_chunk * action_dim, [f"t{t}_{d}" for t in range(driven_chunk) for d in dim_names]
        )
    return features


def _validate_features(features: Mapping[str, Mapping[str, Any]]) -> None:
    for key, ft in features.items():
        if not key or "/" in key:
            raise ValueError(f"feature name {key!r} must be non-empty and contain no '/' (LeRobot rule)")
        if key in BOOKKEEPING_FEATURES:
            raise ValueError(f"feature {key!r} is written by the writer itself; remove it from `features`")
        dtype, shape = ft.get("dtype"), ft.get("shape")
        if dtype not in CAMERA_DTYPES + NUMERIC_DTYPES:
            raise ValueError(f"feature {key!r} has dtype {dtype!r}; use one of {CAMERA_DTYPES + NUMERIC_DTYPES}")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s > 0 for s in shape):
            raise ValueError(f"feature {key!r} needs a shape of positive ints, got {shape!r}")
        if dtype in CAMERA_DTYPES and (len(shape) != 3 or shape[2] != 3):
            raise ValueError(f"camera feature {key!r} must have shape [H, W, 3], got {list(shape)}")
        if dtype not in CAMERA_DTYPES and len(shape) != 1:
            raise ValueError(f"numeric feature {key!r} must be a vector [D], got shape {list(shape)}")


def _arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    """Arrow type matching what LeRobot's `datasets` features produce for one info.json entry."""
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int32": pa.int32(), "int64": pa.int64(), "bool": pa.bool_()}[
        ft["dtype"]
    ]
    if list(ft["shape"]) == [1]:
        return scalar
    return pa.list_(scalar, int(ft["shape"][0]))


# ------------------------------------------------------------------------------------------------ stats


def _array_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot per-feature statistics of (N, ...) values over axis 0: min/max/mean/std/count/quantiles."""
    v = values.astype(np.float64)
    stats = {
        "min": v.min(0),
        "max": v.max(0),
        "mean": v.mean(0),
        "std": v.std(0),
        "count": np.array([len(v)]),
    }
    qs = np.quantile(v, QUANTILES, axis=0)
    for q, value in zip(QUANTILES, qs):
        stats[f"q{round(q * 100):02d}"] = value
    return stats


def _image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of (N, H, W, 3) uint8 frames on the [0, 1] scale, each shaped (3, 1, 1)."""
    # LeRobot normalises images to [0, 1] and keeps channel stats as (C, 1, 1) so they broadcast over (C, H, W).
    # A strided subsample keeps the quantiles cheap; the mean over it differs from the full mean by < 1e-3.
    sub = images[:, ::2, ::2, :].reshape(-1, 3).astype(np.float64) / 255.0
    stats = _array_stats(sub)
    stats = {k: (v if k == "count" else v.reshape(3, 1, 1)) for k, v in stats.items()}
    stats["count"] = np.array([len(images)])
    return stats


def aggregate_stats(per_episode: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from episode statistics: exact min/max/mean/std; count-weighted mean of quantiles."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in per_episode[0]:
        eps = [ep[key] for ep in per_episode]
        counts = np.array([float(ep["count"][0]) for ep in eps])
        w = (counts / counts.sum()).reshape(-1, *([1] * np.ndim(eps[0]["mean"])))
        means = np.stack([ep["mean"] for ep in eps])
        mean = (w * means).sum(0)
        # pooled variance: E[x^2] - E[x]^2 with E[x^2] = std^2 + mean^2 per episode
        second = (w * (np.stack([ep["std"] for ep in eps]) ** 2 + means**2)).sum(0)
        agg = {
            "min": np.min(np.stack([ep["min"] for ep in eps]), 0),
            "max": np.max(np.stack([ep["max"] for ep in eps]), 0),
            "mean": mean,
            "std": np.sqrt(np.maximum(second - mean**2, 0.0)),
            "count": np.array([int(counts.sum())]),
        }
        for q in QUANTILES:
            name = f"q{round(q * 100):02d}"
            if all(name in ep for ep in eps):
                agg[name] = (w * np.stack([ep[name] for ep in eps])).sum(0)
        out[key] = agg
    return out


def _jsonable(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------------- writing


def encode_png(image: np.ndarray, compress_level: int = 1) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes (lossless; level 1 trades a larger file for ~5x faster encoding)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    """PNG (or any PIL-readable) bytes -> (H, W, 3) uint8."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"))


def _tasks_table(tasks: Sequence[str]) -> pa.Table:
    """tasks.parquet as pandas writes `DataFrame({"task_index": ...}, index=tasks)`: LeRobot reads it with
    `pd.read_parquet` and looks tasks up by the index, so the pandas metadata naming the index column matters."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(list(tasks), pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class _VideoStream:
    """One mp4 file per (camera, data file) fed frame by frame through imageio-ffmpeg (h264, yuv420p)."""

    def __init__(self, path: Path, height: int, width: int, fps: int) -> None:
        try:
            import imageio_ffmpeg
        except ImportError as e:
            raise ImportError("video features need imageio-ffmpeg: pip install 'cover[sim]'") from e
        path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self._gen = imageio_ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            output_params=["-crf", "18", "-g", "2"],  # near-lossless; short GOP for cheap random access
            ffmpeg_log_level="error",
        )
        self._gen.send(None)

    def write(self, frame: np.ndarray) -> None:
        self._gen.send(np.ascontiguousarray(frame))
        self.frames += 1

    def close(self) -> None:
        self._gen.close()


@dataclass
class _Episode:
    frames: dict[str, list[Any]] = field(default_factory=dict)
    tasks: list[str] = field(default_factory=list)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_stages(parent: Path) -> list[Path]:
    """Delete staging folders under `parent` whose writer died (its pid is gone); returns what was removed.

    A killed writer never reaches `abort()`, so its `.partial` folder would stay forever; the next writer in
    the same folder cleans it. Folders of live writers are kept; so are pid-less ones (written by older
    versions) until untouched for LEGACY_STAGE_AGE_S.
    """
    removed = []
    for path in Path(parent).iterdir() if Path(parent).is_dir() else []:
        match = _STAGE.match(path.name)
        if match is None or not path.is_dir():
            continue
        pid = match.group("pid")
        stale = (
            not _alive(int(pid))
            if pid is not None
            else time.time() - path.stat().st_mtime > LEGACY_STAGE_AGE_S
        )
        if stale:
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
            logger.info("removed %s, left by a dataset writer that did not finish", path)
    return removed


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset frame by frame; nothing appears at `root` until `finalize()`.

    Frames are staged in a sibling temp folder that is renamed onto `root` at the end, so an
    interrupted run never leaves a half-written dataset. Use as a context manager to abort on error.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        *,
        split: str = "train",
        overwrite: bool = False,
        chunks_size: int = DEFAULT_CHUNKS_SIZE,
        data_files_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_MB,
        video_files_size_in_mb: int = DEFAULT_VIDEO_FILE_SIZE_MB,
        png_compress_level: int = 1,
    ) -> None:
        _validate_features(features)
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise FileExistsError(f"{self.root} already exists; choose a new folder or pass overwrite=True")
        self.fps = int(fps)
        self.features = {k: dict(v) for k, v in features.items()}
        self.robot_type = robot_type
        self.split = split
        self.overwrite = overwrite
        self.chunks_size = chunks_size
        self.data_files_size_in_mb = data_files_size_in_mb
        self.video_files_size_in_mb = video_files_size_in_mb
        self.png_compress_level = png_compress_level
        self.root.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_stages(self.root.parent)
        self._stage = Path(
            tempfile.mkdtemp(prefix=f".{self.root.name}.{os.getpid()}.", suffix=STAGE_SUFFIX, dir=self.root.parent)
        )
        self._schema = pa.schema(
            [(k, _arrow_type(ft)) for k, ft in self.features.items() if ft["dtype"] != "video"]
            + [(k, _arrow_type(ft)) for k, ft in BOOKKEEPING_FEATURES.items()]
        )
        self._video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self._tasks: dict[str, int] = {}
        self._episode = _Episode()
        self._episode_rows: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._total_frames = 0
        self._file = (0, 0)  # (chunk_index, file_index) of the open data file
        self._file_bytes = 0
        self._file_frames = 0
        self._writer: pq.ParquetWriter | None = None
        self._videos: dict[str, _VideoStream] = {}
        self._done = False

    # -- context manager: abort on error so no staging folder is left behind
    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.finalize()

    @property
    def num_episodes(self) -> int:
        return len(self._episode_rows)

    @property
    def num_frames(self) -> int:
        return self._total_frames

    def add_frame(self, frame: Mapping[str, Any], task: str) -> None:
        """Buffer one frame: a value per feature (camera (H, W, 3) uint8, vectors (D,)) and its task string."""
        if self._done:
            raise RuntimeError("the writer is finalized; open a new LeRobotWriter")
        if not isinstance(task, str) or not task.strip():
            raise ValueError(f"every frame needs a non-empty task string, got {task!r}")
        missing = [k for k in self.features if k not in frame]
        if missing:
            raise KeyError(f"frame is missing features {missing}; it has {sorted(frame)}")
        for key, ft in self.features.items():
            value = np.asarray(frame[key])
            if ft["dtype"] in CAMERA_DTYPES:
                if value.shape != tuple(ft["shape"]) or value.dtype != np.uint8:
                    raise ValueError(f"{key} must be {tuple(ft['shape'])} uint8, got {value.shape} {value.dtype}")
            elif value.shape != tuple(ft["shape"]):
                raise ValueError(f"{key} must have shape {tuple(ft['shape'])}, got {value.shape}")
            self._episode.frames.setdefault(key, []).append(value)
        self._episode.tasks.append(task)

    def save_episode(self) -> int:
        """Write the buffered frames as one episode; returns its episode_index."""
        ep, length = self._episode, len(self._episode.tasks)
        if length == 0:
            raise ValueError("save_episode called with no frames; call add_frame first")
        episode_index = len(self._episode_rows)
        for task in ep.tasks:
            self._tasks.setdefault(task, len(self._tasks))
        self._maybe_roll_file()
        chunk_index, file_index = self._file
        frame_index = np.arange(length, dtype=np.int64)
        columns: dict[str, np.ndarray] = {k: np.stack(v) for k, v in ep.frames.items()}
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(length, episode_index, dtype=np.int64)
        columns["index"] = self._total_frames + frame_index
        columns["task_index"] = np.array([self._tasks[t] for t in ep.tasks], dtype=np.int64)

        arrays = []
        for name in self._schema.names:
            ft = self.features.get(name) or BOOKKEEPING_FEATURES[name]
            values = columns[name]
            if ft["dtype"] == "image":
                png = [encode_png(img, self.png_compress_level) for img in values]
                arrays.append(pa.StructArray.from_arrays([pa.array(png, pa.binary()), pa.nulls(length, pa.string())], ["bytes", "path"]))
            elif list(ft["shape"]) == [1]:
                arrays.append(pa.array(values.reshape(-1), self._schema.field(name).type))
            else:
                flat = pa.array(values.reshape(-1), self._schema.field(name).type.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, int(ft["shape"][0])))
        table = pa.Table.from_arrays(arrays, schema=self._schema)
        if self._writer is None:
            path = self._stage / DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, self._schema, compression="snappy")
        self._writer.write_table(table)
        self._file_bytes += table.nbytes

        row: dict[str, Any] = {
            "episode_index": episode_index,
            "tasks": sorted(set(ep.tasks), key=ep.tasks.index),
            "length": length,
            "data/chunk_index": chunk_index,
            "data/file_index": file_index,
            "dataset_from_index": self._total_frames,
            "dataset_to_index": self._total_frames + length,
        }
        for key in self._video_keys:
            stream = self._videos.get(key)
            if stream is None:
                h, w, _ = self.features[key]["shape"]
                path = self._stage / VIDEO_PATH.format(video_key=key, chunk_index=chunk_index, file_index=file_index)
                stream = self._videos[key] = _VideoStream(path, h, w, self.fps)
            start = stream.frames
            for img in columns[key]:
                stream.write(img)
            row[f"videos/{key}/chunk_index"] = chunk_index
            row[f"videos/{key}/file_index"] = file_index
            row[f"videos/{key}/from_timestamp"] = start / self.fps
            row[f"videos/{key}/to_timestamp"] = (start + length) / self.fps
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0

        stats = {}
        for key, ft in {**self.features, **BOOKKEEPING_FEATURES}.items():
            values = columns[key]
            stats[key] = _image_stats(values) if ft["dtype"] in CAMERA_DTYPES else _array_stats(values.reshape(length, -1))
        for key, st in stats.items():
            for name, value in st.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        self._episode_rows.append(row)
        self._episode_stats.append(stats)
        self._total_frames += length
        self._file_frames += length
        self._episode = _Episode()
        return episode_index

    def _maybe_roll_file(self) -> None:
        """Start the next data (and video) file once the open one holds `data_files_size_in_mb`."""
        if self._writer is None or self._file_bytes < self.data_files_size_in_mb * 1024**2:
            return
        self._close_files()
        chunk, file = self._file
        self._file = (chunk + 1, 0) if file == self.chunks_size - 1 else (chunk, file + 1)
        self._file_bytes = 0
        self._file_frames = 0

    def _close_files(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        for stream in self._videos.values():
            stream.close()
        self._videos = {}

    def abort(self) -> None:
        """Drop everything written so far; `root` is left untouched."""
        try:
            self._close_files()
        finally:
            shutil.rmtree(self._stage, ignore_errors=True)
            self._done = True

    def finalize(self) -> Path:
        """Write the metadata and move the dataset into place atomically; returns `root`."""
        if self._done:
            raise RuntimeError("finalize called twice (or after abort)")
        if self._episode.tasks:
            raise RuntimeError(f"{len(self._episode.tasks)} frames were added but not saved; call save_episode first")
        if not self._episode_rows:
            self.abort()
            raise ValueError("no episodes were saved; a LeRobot dataset needs at least one episode")
        self._close_files()
        meta = self._stage / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        tasks = sorted(self._tasks, key=self._tasks.get)
        pq.write_table(_tasks_table(tasks), self._stage / TASKS_PATH)
        episodes_path = self._stage / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        columns = {k: [row[k] for row in self._episode_rows] for k in self._episode_rows[0]}
        pq.write_table(pa.Table.from_pydict(columns), episodes_path)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episode_rows),
            "total_frames": self._total_frames,
            "total_tasks": len(tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": self.video_files_size_in_mb,
            "fps": self.fps,
            "splits": {self.split: f"0:{len(self._episode_rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self._video_keys else None,
            "features": {**self.features, **BOOKKEEPING_FEATURES},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "stats.json").write_text(json.dumps(_jsonable(aggregate_stats(self._episode_stats)), indent=4))
        self._publish()
        self._done = True
        logger.info("wrote %d episodes / %d frames to %s", len(self._episode_rows), self._total_frames, self.root)
        return self.root

    def _publish(self) -> None:
        old = None
        if self.root.exists():  # overwrite=True: swap, then delete the old copy
            old = self.root.with_name(f".{self.root.name}.old-{os.getpid()}")
            os.replace(self.root, old)
        os.replace(self._stage, self.root)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def write_dataset(
    root: str | Path,
    episodes: Iterable[Mapping[str, Any]],
    fps: int,
    features: Mapping[str, Mapping[str, Any]],
    robot_type: str | None = None,
    **writer_kwargs: Any,
) -> Path:
    """Write whole episodes: each a mapping feature -> (L, ...) array plus "task" (str, or L strings)."""
    with LeRobotWriter(root, fps, features, robot_type, **writer_kwargs) as writer:
        for ep in episodes:
            length = len(next(iter(ep[k] for k in features)))
            tasks = [ep["task"]] * length if isinstance(ep["task"], str) else list(ep["task"])
            for t in range(length):
                writer.add_frame({k: ep[k][t] for k in features}, tasks[t])
            writer.save_episode()
        return writer.finalize()


# ---------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class FeatureKeys:
    """Which columns of a LeRobot dataset hold the camera, the proprio state and the action."""

    image: str | None = None  # camera feature; None = the first `image`/`video` feature in info.json
    state: str | None = STATE_KEY  # proprio vector; None = no state (zeros of width 0)
    action: str = ACTION_KEY  # the action vector (A,)
    keypoints: str | None = KEYPOINTS_KEY  # privileged image keypoints, read when the dataset has them
    positions: str | None = POSITIONS_KEY  # privileged world positions of the same points, likewise
    objects: str | None = OBJECTS_KEY  # privileged scene label ((O + 1)·6,), likewise
    counterfactual: str | None = COUNTERFACTUAL_KEY  # imagined counterfactual chunks (NC·T·A,), likewise
    counterfactual_mask: str | None = COUNTERFACTUAL_MASK_KEY  # their (NC,) bool mask, read with them
    # their tasks' (target, receiver) scene-label rows (2·NC,), read when present (older data lacks them)
    counterfactual_objects: str | None = COUNTERFACTUAL_OBJECTS_KEY
    executed: str | None = EXECUTED_KEY  # driven data: the action that ran, read when the dataset has it
    expert_chunk: str | None = EXPERT_CHUNK_KEY  # driven data: the expert's (T·A,) chunk, read with it


@dataclass
class LeRobotMeta:
    """Validated metadata of one dataset folder."""

    root: Path
    info: dict[str, Any]
    tasks: list[str]  # by task_index
    episodes: dict[str, np.ndarray]  # episode-table columns (no stats/ columns), one entry per episode
    stats: dict[str, Any] | None

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info["features"]

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") in CAMERA_DTYPES]

    def episode_row(self, episode_index: int) -> dict[str, Any]:
        hits = np.flatnonzero(self.episodes["episode_index"] == episode_index)
        if len(hits) == 0:
            raise DatasetFormatError(
                f"episode {episode_index} is not listed in {self.root / 'meta/episodes'}; "
                f"available: 0..{len(self.episodes['episode_index']) - 1}"
            )
        return {k: v[hits[0]] for k, v in self.episodes.items()}


def _fail(msg: str) -> DatasetFormatError:
    return DatasetFormatError(msg)


def _read_parquet(path: Path, what: str, **kwargs: Any) -> pa.Table:
    if not path.is_file():
        raise _fail(f"missing {what} file {path}; the dataset is partial: regenerate it or copy the file back")
    try:
        return pq.read_table(path, **kwargs)
    except (pa.ArrowInvalid, OSError) as e:
        raise _fail(f"{path} is not a readable parquet file ({e}); regenerate the dataset") from e


def _task_strings(table: pa.Table, path: Path) -> list[str]:
    """Task strings ordered by task_index, whether pandas stored the index as `task` or `__index_level_0__`."""
    if "task_index" not in table.column_names:
        raise _fail(f"{path} has no `task_index` column (columns: {table.column_names})")
    candidates = ["task", "__index_level_0__"]
    meta = table.schema.metadata or {}
    if b"pandas" in meta:
        index_cols = [c for c in json.loads(meta[b"pandas"]).get("index_columns", []) if isinstance(c, str)]
        candidates = index_cols + candidates
    name = next((c for c in candidates if c in table.column_names), None)
    if name is None:
        raise _fail(f"{path} has no task-string column (looked for {candidates}; columns: {table.column_names})")
    order = np.argsort(table.column("task_index").to_numpy())
    tasks = [str(t) for t in np.asarray(table.column(name).to_pylist(), dtype=object)[order]]
    if sorted(table.column("task_index").to_pylist()) != list(range(len(tasks))):
        raise _fail(f"{path}: task_index must be 0..{len(tasks) - 1} without gaps")
    return tasks


def read_meta(root: str | Path) -> LeRobotMeta:
    """Read and validate meta/ of a LeRobot v3.0 dataset folder."""
    root = Path(root)
    if not root.is_dir():
        raise _fail(f"{root} is not a folder; pass the dataset root (the folder that holds meta/ and data/)")
    info_path = root / INFO_PATH
    if not info_path.is_file():
        raise _fail(f"missing {info_path}; {root} is not a LeRobot dataset (or was only partly copied)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise _fail(f"{info_path} is not valid JSON ({e}); regenerate the dataset") from e
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise _fail(
            f"{info_path}: codebase_version is {version!r} but this reader needs {CODEBASE_VERSION!r}; convert "
            "older datasets with LeRobot's `convert_dataset_v21_to_v30` script"
        )
    for key in ("fps", "features", "data_path", "total_episodes", "total_frames"):
        if key not in info:
            raise _fail(f"{info_path} lacks the field `{key}`; regenerate the dataset")
    tasks = _task_strings(_read_parquet(root / TASKS_PATH, "tasks"), root / TASKS_PATH)
    ep_files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise _fail(f"no episode metadata under {root / 'meta/episodes'} (expected chunk-000/file-000.parquet)")
    tables = []
    for path in ep_files:
        t = _read_parquet(path, "episodes")
        keep = [c for c in t.column_names if not c.startswith("stats/")]
        tables.append(t.select(keep))
    episodes_table = pa.concat_tables(tables, promote_options="default")
    required = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"]
    for col in required:
        if col not in episodes_table.column_names:
            raise _fail(f"{ep_files[0]} lacks the column `{col}`; regenerate the dataset")
    episodes = {c: np.asarray(episodes_table.column(c).to_pylist(), dtype=object) for c in episodes_table.column_names}
    for c in required:
        episodes[c] = episodes[c].astype(np.int64)
    if len(episodes["episode_index"]) != int(info["total_episodes"]):
        raise _fail(
            f"{info_path} says total_episodes={info['total_episodes']} but meta/episodes lists "
            f"{len(episodes['episode_index'])}; the dataset is partial: regenerate it"
        )
    stats_path = root / STATS_PATH
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else None
    return LeRobotMeta(root=root, info=info, tasks=tasks, episodes=episodes, stats=stats)


def _column_to_numpy(table: pa.Table, name: str, dim: int, path: Path) -> np.ndarray:
    """A (list-of-)number column -> (N, dim) float32."""
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        values = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
    else:
        values = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float32)
    if values.size != len(table) * dim:
        raise _fail(f"{path}: column `{name}` holds {values.size} values for {len(table)} frames, expected {dim} per frame")
    return values.reshape(len(table), dim)


def _decode_images(table: pa.Table, key: str, root: Path, path: Path) -> list[np.ndarray]:
    out = []
    for item in table.column(key).to_pylist():
        if isinstance(item, dict) and item.get("bytes"):
            out.append(decode_png(item["bytes"]))
        elif isinstance(item, dict) and item.get("path"):
            out.append(decode_png((root / item["path"]).read_bytes()))
        else:
            raise _fail(f"{path}: an `{key}` frame has neither PNG bytes nor a path; regenerate the dataset")
    return out


def _read_video_frames(path: Path, first: int, count: int) -> np.ndarray:
    try:
        import imageio_ffmpeg
    except ImportError as e:
        raise ImportError("reading video features needs imageio-ffmpeg: pip install 'cover[sim]'") from e
    if not path.is_file():
        raise _fail(f"missing video file {path}; the dataset is partial: regenerate it or copy the file back")
    reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
    meta = next(reader)
    w, h = meta["size"]
    frames = []
    try:
        for i, raw in enumerate(reader):
            if i >= first + count:
                break
            if i >= first:
                frames.append(np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 3))
    finally:
        reader.close()
    if len(frames) != count:
        raise _fail(f"{path} has too few frames for the episode ({len(frames)} of {count} from frame {first})")
    return np.stack(frames)


@dataclass
class EpisodeFrames:
    """One episode read back: arrays in frame order."""

    episode_index: int
    images: np.ndarray | None  # (L, H, W, 3) uint8, or None when no camera was requested
    states: np.ndarray  # (L, S) float32
    actions: np.ndarray  # (L, A) float32
    task_index: np.ndarray  # (L,) int64
    keypoints: np.ndarray | None = None  # (L, 2·P) float32 when the dataset has `FeatureKeys.keypoints`
    positions: np.ndarray | None = None  # (L, 3·P) float32 when the dataset has `FeatureKeys.positions`
    objects: np.ndarray | None = None  # (L, O + 1, 6) float32 when the dataset has `FeatureKeys.objects`
    counterfactuals: np.ndarray | None = None  # (L, NC, T, A) float32, T as stored, with the mask feature
    counterfactual_mask: np.ndarray | None = None  # (L, NC) bool
    counterfactual_objects: np.ndarray | None = None  # (L, NC, 2) int64 (target, receiver) rows, -1 = none
    executed: np.ndarray | None = None  # (L, A) float32 driven data: the action that ran
    expert_chunks: np.ndarray | None = None  # (L, T, A) float32 driven data: the expert's chunk from each frame


def read_episodes(
    root: str | Path, episodes: Sequence[int] | None = None, keys: FeatureKeys = FeatureKeys(), images: bool = True
) -> tuple[LeRobotMeta, list[EpisodeFrames]]:
    """Read whole episodes (all by default) with the camera, state and action named by `keys`."""
    meta = read_meta(root)
    feats = meta.features
    image_key = keys.image if keys.image is not None else (meta.camera_keys[0] if meta.camera_keys else None)
    if images and image_key is None:
        raise _fail(f"{meta.root / INFO_PATH} lists no image/video feature; pass images=False or FeatureKeys(image=...)")
    for name, key in (("image", image_key if images else None), ("state", keys.state), ("action", keys.action)):
        if key is not None and key not in feats:
            raise _fail(f"{meta.root / INFO_PATH} has no `{key}` feature for the {name}; features: {sorted(feats)}")
    wanted = list(range(int(meta.info["total_episodes"]))) if episodes is None else [int(e) for e in episodes]
    rows = [meta.episode_row(e) for e in wanted]
    by_file: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for row in rows:
        by_file.setdefault((int(row["data/chunk_index"]), int(row["data/file_index"])), []).append(row)

    action_dim = int(feats[keys.action]["shape"][0])
    state_dim = int(feats[keys.state]["shape"][0]) if keys.state else 0
    # optional privileged labels, absent in most datasets: {EpisodeFrames field: column}
    labels = {f: k for f, k in (("keypoints", keys.keypoints), ("positions", keys.positions)) if k in feats}
    scene = _scene_label_keys(feats, keys, meta.root / INFO_PATH)
    driven = _driven_keys(feats, keys, meta.root / INFO_PATH)
    is_video = images and feats[image_key]["dtype"] == "video"
    columns = ["episode_index", "frame_index", "task_index", keys.action]
    columns += [keys.state] if keys.state else []
    columns += list(labels.values()) + list(scene.values()) + list(driven.values())
    columns += [image_key] if images and not is_video else []
    out: dict[int, EpisodeFrames] = {}
    for (chunk_index, file_index), file_rows in by_file.items():
        path = meta.root / meta.info["data_path"].format(chunk_index=chunk_index, file_index=file_index)
        if not path.is_file():
            raise _fail(f"missing data file {path}; the dataset is partial: regenerate it or copy the file back")
        schema = pq.read_schema(path)
        for col in columns:
            if col not in schema.names:
                raise _fail(f"{path} has no column `{col}` (columns: {schema.names}); regenerate the dataset")
        ids = [int(r["episode_index"]) for r in file_rows]
        table = _read_parquet(path, "data", columns=columns, filters=[("episode_index", "in", ids)])
        ep_col = table.column("episode_index").to_numpy()
        for row in file_rows:
            e, length = int(row["episode_index"]), int(row["length"])
            sel = np.flatnonzero(ep_col == e)
            if len(sel) != length:
                raise _fail(
                    f"{path}: episode {e} has {len(sel)} frames but meta/episodes says length={length}; "
                    "the dataset is inconsistent: regenerate it"
                )
            # an episode written in one piece is a zero-copy slice (a `take` per episode copies every column,
            # images included: most of the read time on thousands of episodes); frames are put in order if needed
            if sel[-1] - sel[0] + 1 == len(sel):
                part = table.slice(int(sel[0]), len(sel))
            else:
                part = table.take(pa.array(sel))
            frames = part.column("frame_index").to_numpy()
            if np.any(np.diff(frames) < 0):
                part = part.take(pa.array(np.argsort(frames, kind="stable")))
            imgs = None
            if images and is_video:
                vpath = meta.root / meta.info["video_path"].format(
                    video_key=image_key,
                    chunk_index=int(row[f"videos/{image_key}/chunk_index"]),
                    file_index=int(row[f"videos/{image_key}/file_index"]),
                )
                first = round(float(row[f"videos/{image_key}/from_timestamp"]) * meta.fps)
                imgs = _read_video_frames(vpath, first, length)
            elif images:
                imgs = np.stack(_decode_images(part, image_key, meta.root, path))
            states = (
                _column_to_numpy(part, keys.state, state_dim, path) if keys.state else np.zeros((length, 0), np.float32)
            )
            out[e] = EpisodeFrames(
                episode_index=e,
                images=imgs,
                states=states,
                actions=_column_to_numpy(part, keys.action, action_dim, path),
                task_index=part.column("task_index").to_numpy().astype(np.int64),
                **{f: _column_to_numpy(part, k, int(feats[k]["shape"][0]), path) for f, k in labels.items()},
                **_scene_labels(part, scene, feats, action_dim, path),
                **_driven_columns(part, driven, feats, action_dim, path),
            )
    return meta, [out[e] for e in wanted]


def _scene_label_keys(feats: Mapping[str, Any], keys: FeatureKeys, info_path: Path) -> dict[str, str]:
    """{"objects" | "counterfactual" | "counterfactual_mask" | "counterfactual_objects": column} of the scene
    labels the dataset has."""
    out = {}
    if keys.objects in feats:
        if int(feats[keys.objects]["shape"][0]) % len(OBJECT_FIELDS):
            raise _fail(f"{info_path}: `{keys.objects}` must hold {len(OBJECT_FIELDS)} values per object row")
        out["objects"] = keys.objects
    has = [k in feats for k in (keys.counterfactual, keys.counterfactual_mask)]
    if any(has) and not all(has):
        raise _fail(
            f"{info_path} has only one of `{keys.counterfactual}` and `{keys.counterfactual_mask}`; they come "
            "together: regenerate the dataset"
        )
    if all(has):
        assert keys.counterfactual is not None and keys.counterfactual_mask is not None
        out["counterfactual"], out["counterfactual_mask"] = keys.counterfactual, keys.counterfactual_mask
        if keys.counterfactual_objects is not None and keys.counterfactual_objects in feats:
            out["counterfactual_objects"] = keys.counterfactual_objects
    elif keys.counterfactual_objects is not None and keys.counterfactual_objects in feats:
        raise _fail(
            f"{info_path} has `{keys.counterfactual_objects}` but no counterfactual chunks (`{keys.counterfactual}`); "
            "they come together: regenerate the dataset"
        )
    return out


def _driven_keys(feats: Mapping[str, Any], keys: FeatureKeys, info_path: Path) -> dict[str, str]:
    """{"executed": column, "expert_chunk": column} when the dataset is driven (both or neither)."""
    has = [k is not None and k in feats for k in (keys.executed, keys.expert_chunk)]
    if any(has) and not all(has):
        raise _fail(
            f"{info_path} has only one of `{keys.executed}` and `{keys.expert_chunk}`; driven data carries both: "
            "regenerate the dataset"
        )
    if not all(has):
        return {}
    assert keys.executed is not None and keys.expert_chunk is not None
    return {"executed": keys.executed, "expert_chunk": keys.expert_chunk}


def _driven_columns(
    part: pa.Table, driven: Mapping[str, str], feats: Mapping[str, Any], action_dim: int, path: Path
) -> dict[str, np.ndarray]:
    if not driven:
        return {}
    key = driven["expert_chunk"]
    dim = int(feats[key]["shape"][0])
    if dim % action_dim:
        raise _fail(f"{path}: `{key}` holds {dim} values, not T·A with A = {action_dim}")
    return {
        "executed": _column_to_numpy(part, driven["executed"], action_dim, path),
        "expert_chunks": _column_to_numpy(part, key, dim, path).reshape(len(part), -1, action_dim),
    }


def _scene_labels(
    part: pa.Table, scene: Mapping[str, str], feats: Mapping[str, Any], action_dim: int, path: Path
) -> dict[str, np.ndarray]:
    """The scene-label columns of one episode, reshaped: objects (L, O+1, 6), counterfactuals (L, NC, T, A)."""
    length, out = len(part), {}
    if "objects" in scene:
        key = scene["objects"]
        out["objects"] = _column_to_numpy(part, key, int(feats[key]["shape"][0]), path).reshape(length, -1, 6)
    if "counterfactual" in scene:
        key, mask_key = scene["counterfactual"], scene["counterfactual_mask"]
        nc, dim = int(feats[mask_key]["shape"][0]), int(feats[key]["shape"][0])
        if dim % (nc * action_dim):
            raise _fail(f"{path}: `{key}` holds {dim} values, not NC·T·A with NC = {nc} and A = {action_dim}")
        out["counterfactuals"] = _column_to_numpy(part, key, dim, path).reshape(length, nc, -1, action_dim)
        out["counterfactual_mask"] = _column_to_numpy(part, mask_key, nc, path) > 0.5
        if "counterfactual_objects" in scene:
            key = scene["counterfactual_objects"]
            if int(feats[key]["shape"][0]) != 2 * nc:
                raise _fail(f"{path}: `{key}` must hold 2·NC = {2 * nc} values (target, receiver per counterfactual)")
            objs = _column_to_numpy(part, key, 2 * nc, path).reshape(length, nc, 2)
            out["counterfactual_objects"] = np.rint(objs).astype(np.int64)
    return out


def load_windows(
    root: str | Path,
    history: int = DEFAULT_HISTORY,
    chunk: int = DEFAULT_CHUNK,
    episodes: Sequence[int] | None = None,
    keys: FeatureKeys = FeatureKeys(),
) -> WindowDataset:
    """Verifier windows (paper §3.2: (o_t, h_t, l, a_t)) from a LeRobot v3.0 dataset, one per frame.

    Histories and chunks are cut per episode, so windows never cross an episode boundary: steps
    outside the episode are zero with mask False. Instructions come from meta/tasks.parquet. Privileged labels
    are read when the dataset has them; stored counterfactual chunks are fitted to `chunk`
    (`fit_counterfactuals`: cut, or zero-padded with the mask False where they would miss a real step).

    Driven episodes (`EXECUTED_KEY`, `EXPERT_CHUNK_KEY`) give windows whose history is what ran and whose
    chunk is the expert's own chunk from the frame's state (`driven_windows`).
    """
    meta, eps = read_episodes(root, episodes, keys)
    if not eps:
        raise ValueError("no episodes selected")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("hist", "hmask", "chunk", "cmask")}
    for ep in eps:
        if ep.executed is not None and ep.expert_chunks is not None:
            h, hm, c, cm = driven_windows(ep.executed, ep.expert_chunks, history, chunk)
        else:
            h, hm, c, cm = build_windows(ep.actions, history, chunk)
        parts["hist"].append(h)
        parts["hmask"].append(hm)
        parts["chunk"].append(c)
        parts["cmask"].append(cm)
        if ep.counterfactuals is not None and ep.counterfactual_mask is not None:
            ep.counterfactuals, ep.counterfactual_mask = fit_counterfactuals(ep.counterfactuals, ep.counterfactual_mask, cm)
    return WindowDataset(
        images=np.concatenate([ep.images for ep in eps]),
        states=np.concatenate([ep.states for ep in eps]).astype(np.float32),
        histories=np.concatenate(parts["hist"]),
        history_mask=np.concatenate(parts["hmask"]),
        chunks=np.concatenate(parts["chunk"]),
        chunk_mask=np.concatenate(parts["cmask"]),
        task_index=np.concatenate([ep.task_index for ep in eps]),
        episode=np.concatenate([np.full(len(ep.actions), ep.episode_index, np.int64) for ep in eps]),
        timestep=np.concatenate([np.arange(len(ep.actions), dtype=np.int64) for ep in eps]),
        tasks=list(meta.tasks),
        **{name: _optional_labels([getattr(ep, name) for ep in eps]) for name in OPTIONAL_ARRAYS},
    )


def _optional_labels(parts: list[np.ndarray | None]) -> np.ndarray | None:
    """Per-episode optional label arrays -> one array (float32; masks bool and indices int64 as they are), or None
    unless every episode has them."""
    if any(p is None for p in parts):
        return None
    out = np.concatenate(parts)
    return out if out.dtype in (np.bool_, np.int64) else out.astype(np.float32)
