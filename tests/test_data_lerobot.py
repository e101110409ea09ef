"""LeRobot v3.0 writer/reader: round trip, layout, atomicity and clear errors on broken folders."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cover.data.lerobot import (
    ACTION_KEY,
    IMAGE_KEY,
    STATE_KEY,
    DatasetFormatError,
    FeatureKeys,
    LeRobotWriter,
    default_features,
    load_windows,
    read_meta,
    write_dataset,
)


def _naive_windows(actions: np.ndarray, history: int, chunk: int):
    """Window t by hand: slot i of the history holds step t - C + i, slot i of the chunk step t + i, if in the episode."""
    length, dim = actions.shape
    h, hm = np.zeros((length, history, dim), np.float32), np.zeros((length, history), bool)
    c, cm = np.zeros((length, chunk, dim), np.float32), np.zeros((length, chunk), bool)
    for t in range(length):
        for i in range(history):
            if t - history + i >= 0:
                h[t, i], hm[t, i] = actions[t - history + i], True
        for i in range(chunk):
            if t + i < length:
                c[t, i], cm[t, i] = actions[t + i], True
    return h, hm, c, cm


def _episodes(n=3, size=16, seed=0, smooth=False):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        length = 4 + 3 * i
        if smooth:  # gradients compress well, so lossy video stays close
            base = np.linspace(0, 255, size, dtype=np.float32)
            img = np.stack([np.broadcast_to(base[None, :, None] * (0.5 + 0.1 * t), (size, size, 3)) for t in range(length)])
            images = np.clip(img, 0, 255).astype(np.uint8)
        else:
            images = rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8)
        eps.append(
            {
                IMAGE_KEY: images,
                STATE_KEY: rng.normal(size=(length, 5)).astype(np.float32),
                ACTION_KEY: rng.normal(size=(length, 7)).astype(np.float32),
                "task": f"put object {i % 2} on the plate",
            }
        )
    return eps


@pytest.fixture()
def dataset(tmp_path):
    eps = _episodes()
    root = write_dataset(tmp_path / "ds", eps, fps=5, features=default_features(16, 5), robot_type="widowx")
    return root, eps


def test_round_trip_gives_identical_windows(dataset):
    root, eps = dataset
    w = load_windows(root, history=6, chunk=4)
    assert len(w) == sum(len(e[ACTION_KEY]) for e in eps)
    assert w.tasks == ["put object 0 on the plate", "put object 1 on the plate"]
    start = 0
    for i, ep in enumerate(eps):
        n = len(ep[ACTION_KEY])
        sl = slice(start, start + n)
        np.testing.assert_array_equal(w.images[sl], ep[IMAGE_KEY])  # PNG is lossless
        np.testing.assert_array_equal(w.states[sl], ep[STATE_KEY])
        h, hm, c, cm = _naive_windows(ep[ACTION_KEY], 6, 4)
        np.testing.assert_array_equal(w.histories[sl], h)
        np.testing.assert_array_equal(w.history_mask[sl], hm)
        np.testing.assert_array_equal(w.chunks[sl], c)
        np.testing.assert_array_equal(w.chunk_mask[sl], cm)
        assert (w.episode[sl] == i).all() and (w.timestep[sl] == np.arange(n)).all()
        assert {w.instruction(j) for j in range(start, start + n)} == {ep["task"]}
        start += n
    # the first window of an episode has no history; the last has one real future step
    assert not w.history_mask[0].any() and w.chunk_mask[len(eps[0][ACTION_KEY]) - 1].sum() == 1


def test_episode_subset_and_layout(dataset):
    root, eps = dataset
    w = load_windows(root, history=2, chunk=3, episodes=[2])
    np.testing.assert_array_equal(w.images, eps[2][IMAGE_KEY])
    assert (w.episode == 2).all()
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 4 + 7 + 10
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.array(stats[IMAGE_KEY]["mean"]).shape == (3, 1, 1)
    assert stats[ACTION_KEY]["count"] == [21]
    all_actions = np.concatenate([e[ACTION_KEY] for e in eps])
    np.testing.assert_allclose(stats[ACTION_KEY]["mean"], all_actions.mean(0), atol=1e-5)
    np.testing.assert_allclose(stats[ACTION_KEY]["std"], all_actions.std(0), atol=1e-5)
    ep_table = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert ep_table.column("dataset_to_index").to_pylist() == [4, 11, 21]
    assert "stats/action/mean" in ep_table.column_names
    frames = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert frames.column("index").to_pylist() == list(range(21))
    assert frames.schema.field(IMAGE_KEY).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def test_files_roll_over_at_the_size_limit(tmp_path):
    eps = _episodes(n=4)
    root = write_dataset(tmp_path / "ds", eps, 5, default_features(16, 5), data_files_size_in_mb=0)
    files = sorted((root / "data/chunk-000").glob("*.parquet"))
    assert len(files) == 4  # every episode starts a new file once the (zero) budget is used
    w = load_windows(root)
    np.testing.assert_array_equal(w.images[-13:], eps[3][IMAGE_KEY])


def test_video_feature_round_trip(tmp_path):
    eps = _episodes(n=2, size=32, smooth=True)
    root = write_dataset(tmp_path / "ds", eps, 5, default_features(32, 5, video=True))
    assert (root / f"videos/{IMAGE_KEY}/chunk-000/file-000.mp4").is_file()
    w = load_windows(root)
    ref = np.concatenate([e[IMAGE_KEY] for e in eps]).astype(np.float32)
    assert np.abs(w.images.astype(np.float32) - ref).mean() < 3.0  # lossy h264, near-lossless settings
    np.testing.assert_array_equal(w.chunks[:, 0][w.chunk_mask[:, 0]], np.concatenate([e[ACTION_KEY] for e in eps]))


def test_writer_is_atomic(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="boom"), LeRobotWriter(root, 5, default_features(16, 5)) as writer:
        ep = _episodes(1)[0]
        writer.add_frame({k: ep[k][0] for k in (IMAGE_KEY, STATE_KEY, ACTION_KEY)}, "task")
        writer.save_episode()
        raise RuntimeError("boom")
    assert not root.exists() and list(tmp_path.iterdir()) == []
    write_dataset(root, _episodes(1), 5, default_features(16, 5))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        LeRobotWriter(root, 5, default_features(16, 5))


def test_writer_rejects_bad_frames(tmp_path):
    writer = LeRobotWriter(tmp_path / "ds", 5, default_features(16, 5))
    with pytest.raises(KeyError, match="missing features"):
        writer.add_frame({IMAGE_KEY: np.zeros((16, 16, 3), np.uint8)}, "t")
    with pytest.raises(ValueError, match="uint8"):
        writer.add_frame({IMAGE_KEY: np.zeros((16, 16, 3)), STATE_KEY: np.zeros(5), ACTION_KEY: np.zeros(7)}, "t")
    with pytest.raises(ValueError, match="no episodes"):
        writer.finalize()
    with pytest.raises(ValueError, match="contain no '/'"):
        LeRobotWriter(tmp_path / "x", 5, {"a/b": {"dtype": "float32", "shape": [2]}})


def _broken(dataset, tmp_path):
    root, _ = dataset
    copy = tmp_path / "broken"
    shutil.copytree(root, copy)
    return copy


def test_missing_info_json(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    (root / "meta/info.json").unlink()
    with pytest.raises(DatasetFormatError, match="info.json"):
        load_windows(root)


def test_wrong_codebase_version(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match="v2.1.*convert"):
        load_windows(root)


def test_rows_in_any_order_give_the_same_windows(dataset, tmp_path):
    """Episodes whose rows are interleaved and out of frame order (another writer's file) read back as written."""
    root = _broken(dataset, tmp_path)
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    order = np.random.default_rng(3).permutation(len(table))
    assert not np.array_equal(order, np.sort(order))
    pq.write_table(table.take(pa.array(order)), path)
    again, first = load_windows(root, history=6, chunk=4), load_windows(dataset[0], history=6, chunk=4)
    for name in ("images", "states", "histories", "history_mask", "chunks", "chunk_mask", "episode", "timestep"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)
    np.testing.assert_array_equal(first.images[:4], dataset[1][0][IMAGE_KEY])  # and those are what was written


def test_missing_data_file(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    (root / "data/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetFormatError, match="missing data file .*file-000.parquet"):
        load_windows(root)


def test_missing_tasks_file(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(DatasetFormatError, match="tasks"):
        load_windows(root)


def test_missing_feature_column(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns([ACTION_KEY]), path)
    with pytest.raises(DatasetFormatError, match="no column `action`"):
        load_windows(root)
    with pytest.raises(DatasetFormatError, match="no `joint_action` feature"):
        load_windows(dataset[0], keys=FeatureKeys(action="joint_action"))


def test_length_mismatch(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, len(table) - 1), path)  # drop the last frame of the last episode
    with pytest.raises(DatasetFormatError, match="episode 2 has 9 frames but meta/episodes says length=10"):
        load_windows(root)


def test_total_episodes_mismatch(dataset, tmp_path):
    root = _broken(dataset, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_episodes"] = 5
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError, match="total_episodes=5"):
        read_meta(root)


def test_not_a_folder(tmp_path):
    with pytest.raises(DatasetFormatError, match="not a folder"):
        load_windows(tmp_path / "nope")
    assert isinstance(Path(tmp_path), Path)


def _labelled_episodes(stored_t=3):
    """Episodes with the scene labels: objects (2 objects + gripper) and NC = 2 counterfactuals of `stored_t`."""
    from cover.data.lerobot import (
        COUNTERFACTUAL_KEY,
        COUNTERFACTUAL_MASK_KEY,
        COUNTERFACTUAL_OBJECTS_KEY,
        OBJECTS_KEY,
    )

    rng = np.random.default_rng(1)
    eps = _episodes(n=2)
    for i, ep in enumerate(eps):
        length = len(ep[ACTION_KEY])
        ep[OBJECTS_KEY] = rng.normal(size=(length, 3 * 6)).astype(np.float32)
        cf = rng.normal(size=(length, 2, stored_t, 7)).astype(np.float32)
        mask = np.array([True, i == 1])
        cf[:, ~mask] = 0.0
        ep[COUNTERFACTUAL_KEY] = cf.reshape(length, -1)
        ep[COUNTERFACTUAL_MASK_KEY] = np.broadcast_to(mask, (length, 2)).copy()
        # c = 0: the plate onto the carrot (rows 1, 0); c = 1 (episode 1 only): the carrot onto the plate
        objs = np.array([1, 0, 0, 1] if i == 1 else [1, 0, -1, -1], np.int64)
        ep[COUNTERFACTUAL_OBJECTS_KEY] = np.broadcast_to(objs, (length, 4)).copy()
    features = default_features(16, 5, object_names=["carrot", "plate", "gripper"], counterfactual_chunk=stored_t)
    return eps, features


@pytest.mark.parametrize("chunk", [3, 2, 5])
def test_scene_labels_round_trip_and_counterfactuals_fit_the_chunk(tmp_path, chunk):
    """Stored T = 3 read as windows of T = 3 (as stored), 2 (cut) and 5 (zero-padded: a counterfactual that
    would miss a real step of the window's chunk is masked out); steps past the episode end are zero."""
    from cover.data.lerobot import COUNTERFACTUAL_KEY, OBJECTS_KEY

    eps, features = _labelled_episodes(stored_t=3)
    root = write_dataset(tmp_path / "ds", eps, fps=5, features=features)
    w = load_windows(root, history=2, chunk=chunk)
    assert w.objects.shape == (len(w), 3, 6) and w.counterfactuals.shape == (len(w), 2, chunk, 7)
    assert w.counterfactual_mask.dtype == np.bool_
    start = 0
    for i, ep in enumerate(eps):
        length = len(ep[ACTION_KEY])
        sl = slice(start, start + length)
        np.testing.assert_array_equal(w.objects[sl], ep[OBJECTS_KEY].reshape(length, 3, 6))
        stored = ep[COUNTERFACTUAL_KEY].reshape(length, 2, 3, 7)
        for t in range(length):
            real = min(chunk, length - t)  # real steps of this window's chunk
            for c, exists in enumerate([True, i == 1]):
                valid = exists and real <= 3  # a stored chunk of 3 covers the window's real steps
                assert w.counterfactual_mask[start + t, c] == valid, (i, t, c)
                expected = np.zeros((chunk, 7), np.float32)
                if valid:
                    expected[:real] = stored[t, c, :real]
                np.testing.assert_array_equal(w.counterfactuals[start + t, c], expected, err_msg=f"{i} {t} {c}")
        start += length


def test_window_dataset_keeps_scene_labels_through_subset_and_save(tmp_path):
    from cover.data.windows import WindowDataset

    eps, features = _labelled_episodes()
    w = load_windows(write_dataset(tmp_path / "ds", eps, fps=5, features=features), history=2, chunk=3)
    idx = np.array([5, 0, 7])
    sub = w.subset(idx)
    for name in ("objects", "counterfactuals", "counterfactual_mask"):
        np.testing.assert_array_equal(getattr(sub, name), getattr(w, name)[idx])
    sub.save(tmp_path / "w.npz")
    back = WindowDataset.load(tmp_path / "w.npz")
    for name in ("objects", "counterfactuals", "counterfactual_mask", "counterfactual_objects", "chunks"):
        np.testing.assert_array_equal(getattr(back, name), getattr(sub, name))
    assert back.counterfactual_objects.dtype == np.int64

    assert back.counterfactual_mask.dtype == np.bool_
    # bad shapes are named
    with pytest.raises(ValueError, match="objects must be"):
        WindowDataset(**{**sub._arrays(), "objects": sub.objects[:, :, :5]}, tasks=sub.tasks)
    with pytest.raises(ValueError, match="like chunks"):
        WindowDataset(**{**sub._arrays(), "counterfactuals": sub.counterfactuals[:, :, :2]}, tasks=sub.tasks)
    with pytest.raises(ValueError, match="come together"):
        WindowDataset(**{**sub._arrays(), "counterfactual_mask": None}, tasks=sub.tasks)
    with pytest.raises(ValueError, match="bool"):
        WindowDataset(**{**sub._arrays(), "counterfactual_mask": sub.counterfactual_mask.astype(np.float32)}, tasks=sub.tasks)


def test_counterfactual_objects_read_back_and_older_data_without_them(tmp_path):
    """Which task each counterfactual is for reads back as (N, NC, 2) int64 rows of the scene label; a dataset
    written before that feature existed still loads (the field is None); a row outside the scene label is an error."""
    from cover.data.lerobot import COUNTERFACTUAL_OBJECTS_KEY
    from cover.data.windows import WindowDataset

    eps, features = _labelled_episodes()
    w = load_windows(write_dataset(tmp_path / "ds", eps, fps=5, features=features), history=2, chunk=3)
    first = w.episode == w.episode.min()
    assert w.counterfactual_objects.shape == (len(w), 2, 2) and w.counterfactual_objects.dtype == np.int64
    assert (w.counterfactual_objects[first] == [[1, 0], [-1, -1]]).all()
    assert (w.counterfactual_objects[~first] == [[1, 0], [0, 1]]).all()
    older = {k: v for k, v in features.items() if k != COUNTERFACTUAL_OBJECTS_KEY}
    for ep in eps:
        del ep[COUNTERFACTUAL_OBJECTS_KEY]
    old = load_windows(write_dataset(tmp_path / "old", eps, fps=5, features=older), history=2, chunk=3)
    assert old.counterfactuals is not None and old.counterfactual_objects is None
    bad = w.subset(np.arange(len(w)))
    bad.counterfactual_objects = np.full_like(w.counterfactual_objects, 2)  # the scene label has rows 0 and 1
    with pytest.raises(ValueError, match="object row"):
        WindowDataset(**bad._arrays(), tasks=bad.tasks)


def test_a_dataset_with_half_the_counterfactual_features_is_refused(tmp_path):
    from cover.data.lerobot import COUNTERFACTUAL_MASK_KEY

    eps, features = _labelled_episodes()
    del features[COUNTERFACTUAL_MASK_KEY]
    for ep in eps:
        del ep[COUNTERFACTUAL_MASK_KEY]
    root = write_dataset(tmp_path / "ds", eps, fps=5, features=features)
    with pytest.raises(DatasetFormatError, match="come together"):
        load_windows(root)
