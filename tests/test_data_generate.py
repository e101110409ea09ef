"""Expert demonstrations written as LeRobot v3.0 and read back as verifier windows."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # as the Makefile exports; must precede the mujoco import

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("mujoco")

from cover.data.generate import generate_dataset  # noqa: E402
from cover.data.lerobot import load_windows, read_meta  # noqa: E402


def test_generate_train_split_round_trips(tmp_path):
    summary = generate_dataset(tmp_path / "ds", episodes=2, seed=3, image_size=32)
    assert summary.episodes == 2 and summary.frames > 10 and summary.frames_per_s > 0
    meta = read_meta(summary.root)
    assert meta.info["total_episodes"] == 2 and meta.info["robot_type"] == "cover_tabletop_widowx"
    w = load_windows(summary.root, history=6, chunk=4)
    assert len(w) == summary.frames and w.images.shape[1:] == (32, 32, 3)
    assert all(t.startswith(("put", "stack")) for t in w.tasks)
    assert w.images.std() > 5  # rendered scenes, not blank frames
    assert np.abs(w.chunks[w.chunk_mask]).max() > 0
    # privileged target / receiver image positions ride along as LeRobot feature `observation.keypoints`
    assert meta.features["observation.keypoints"]["names"] == ["target_x", "target_y", "receiver_x", "receiver_y"]
    assert w.keypoints is not None and w.keypoints.shape == (len(w), 4) and np.abs(w.keypoints).max() < 1
    assert np.ptp(w.keypoints[:, :2], axis=0).max() > 0.05  # the target moves in the image as it is carried
    assert w.positions is not None and w.positions.shape == (len(w), 6)
    assert np.all(w.positions[:, [2, 5]] > -0.01) and np.all(np.abs(w.positions[:, :2]) < 0.4)  # on the table


def test_generate_eval_split_cycles_tasks_and_is_seeded(tmp_path):
    a = generate_dataset(tmp_path / "a", episodes=2, seed=1, image_size=32, split="eval")
    b = generate_dataset(tmp_path / "b", episodes=2, seed=1, image_size=32, split="eval")
    info = json.loads((tmp_path / "a/meta/info.json").read_text())
    assert info["splits"] == {"eval": "0:2"}
    wa, wb = load_windows(a.root), load_windows(b.root)
    assert wa.tasks == wb.tasks and len(wa.tasks) == 2  # the first two evaluation tasks in turn
    np.testing.assert_array_equal(wa.chunks, wb.chunks)
    np.testing.assert_array_equal(wa.images, wb.images)


def test_perturbed_rollouts_record_the_expert_command_not_the_executed_action():
    """DART-style data: the executed Δxyz is perturbed, so replaying the recorded actions drifts from the
    recorded states, while an unperturbed rollout replays exactly; both succeed."""
    from cover.data.generate import rollout
    from cover.sim.env import TabletopEnv

    env = TabletopEnv("train", image_size=32)
    drift = {}
    for perturbation in (0.0, 0.02):
        episode = rollout((11, 32, None, 0.0, perturbation))
        assert episode is not None  # the expert still succeeds under perturbation
        env.reset(seed=11, options={"task": "train"})
        replayed = [env.step(a)[0]["state"] for a in episode.actions[:-1]]
        drift[perturbation] = float(np.abs(np.stack(replayed) - episode.states[1:]).max())
    env.close()
    assert drift[0.0] < 1e-6, drift
    assert drift[0.02] > 0.01, drift  # centimetres off the recorded path
