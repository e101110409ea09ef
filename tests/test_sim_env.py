"""The Bridge-convention tabletop environment: observations, determinism, action handling, physics at rest."""

from __future__ import annotations

import numpy as np
import pytest

from cover.sim.env import STATE_DIM, EnvConfig, TabletopEnv, validate_action
from cover.sim.objects import MOVABLE, OBJECTS
from cover.sim.tasks import TaskSpec

HOLD_OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv("redbull_on_plate")
    yield e
    e.close()


def test_observation_and_info_contract(env):
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (128, 128, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (STATE_DIM,) and obs["state"].dtype == np.float32
    assert obs["image"].std() > 10  # a real rendered scene, not a blank frame
    assert env.observation_space.contains(obs)
    assert set(info) >= {"success", "task", "instruction", "objects"}
    assert info["success"] is False and info["objects"] == ("redbull_can", "plate", "coke_can")
    np.testing.assert_allclose(obs["state"][:3], env.ee_pos, atol=1e-6)
    assert obs["state"][6] == 1.0  # the gripper starts open (Bridge: 1 = open)


def test_same_seed_gives_bitwise_identical_episodes(env):
    other = TabletopEnv("redbull_on_plate")
    try:
        rng = np.random.default_rng(0)
        actions = rng.uniform(env.action_space.low, env.action_space.high, size=(6, 7)).astype(np.float32)
        runs = []
        for e in (env, other, env):
            obs, _ = e.reset(seed=11)
            frames, states = [obs["image"]], [obs["state"]]
            for a in actions:
                obs, *_ = e.step(a)
                frames.append(obs["image"])
                states.append(obs["state"])
            runs.append((np.stack(frames), np.stack(states)))
        for frames, states in runs[1:]:
            assert np.array_equal(frames, runs[0][0]) and np.array_equal(states, runs[0][1])
        obs_a, _ = env.reset(seed=11)
        obs_b, _ = env.reset(seed=12)
        assert not np.array_equal(obs_a["image"], obs_b["image"])  # another seed, another layout
    finally:
        other.close()


def test_actions_follow_the_bridge_convention_and_are_clipped(env):
    obs, _ = env.reset(seed=0)
    p0 = obs["state"][:3].copy()
    obs, *_ = env.step(np.array([0.02, -0.01, -0.03, 0, 0, 0.1, 1.0]))
    np.testing.assert_allclose(obs["state"][:3] - p0, [0.02, -0.01, -0.03], atol=1e-6)
    np.testing.assert_allclose(obs["state"][5], 0.1, atol=1e-6)
    p1 = obs["state"][:3].copy()
    obs, *_ = env.step(np.array([1.0, -1.0, 0.0, 0, 0, 3.0, 7.0]))  # out of range: clipped, not rejected
    np.testing.assert_allclose(obs["state"][:3] - p1, [0.05, -0.05, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs["state"][5], 0.35, atol=1e-6)
    assert obs["state"][6] == 1.0
    for _ in range(20):  # the workspace box holds the TCP above the table
        obs, *_ = env.step(np.array([0, 0, -0.05, 0, 0, 0, 1.0]))
    assert obs["state"][2] >= 0.0


@pytest.mark.parametrize(
    "bad, match",
    [(np.zeros(6), r"shape \(7,\)"), (np.zeros((1, 7)), r"shape \(7,\)"), ([0, 0, np.nan, 0, 0, 0, 1], "non-finite"),
     ([0, 0, 0, 0, np.inf, 0, 1], r"indices \[4\]")],
)
def test_invalid_actions_raise_clear_errors(env, bad, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    with pytest.raises(ValueError, match=match):
        validate_action(bad)


def test_closing_away_from_objects_grasps_nothing(env):
    env.reset(seed=0)
    obs, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.0]))
    assert info["grasped"] is None and obs["state"][6] == 0.0


def test_episode_truncates_at_the_horizon():
    e = TabletopEnv("carrot_on_plate", config=EnvConfig(max_episode_steps=3, render_observations=False))
    e.reset(seed=0)
    flags = [e.step(HOLD_OPEN)[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_every_object_rests_still_on_the_table():
    """Layouts start at rest: no object tips, rolls or sinks by itself (mass distribution, contacts)."""
    e = TabletopEnv("carrot_on_plate", render_observations=False)
    try:
        for name in MOVABLE:
            e.reset(seed=0, options={"task": TaskSpec("probe", name, "plate", "on")})
            start = e.scene.object_pos(name)
            for _ in range(8):
                e.step(HOLD_OPEN)
            drift = np.linalg.norm(e.scene.object_pos(name) - start)
            assert drift < 0.003, f"{name} drifted {drift:.4f} m while left alone"
    finally:
        e.close()


def test_training_env_samples_tasks_per_episode():
    e = TabletopEnv("train", render_observations=False)
    try:
        tasks = {e.reset(seed=s)[1]["task"] for s in range(6)}
        assert len(tasks) >= 4 and all(t.startswith("train/") for t in tasks)
        _, info = e.reset(seed=0, options={"task": "carrot_on_plate"})
        assert info["task"] == "carrot_on_plate"
        assert all(n in OBJECTS for n in info["objects"])
    finally:
        e.close()


def test_layout_poses_are_current_after_every_reset(env):
    """Static receptacles must be where the layout put them on every reset, not where the last one did."""
    from cover.sim.layout import sample_layout

    for seed in (1, 2, 3):
        env.reset(seed=seed)
        layout = sample_layout(env.task, np.random.default_rng(seed))  # gymnasium seeds np_random like default_rng
        for name, (x, y, _) in layout.items():
            np.testing.assert_allclose(env.scene.object_pos(name)[:2], (x, y), atol=2e-3, err_msg=name)


def test_training_resets_always_find_a_layout_and_impossible_scenes_fail_clearly():
    from cover.sim.layout import LayoutError, sample_layout
    from cover.sim.objects import RECEPTACLES

    e = TabletopEnv("train", render_observations=False)
    try:
        for seed in range(150):
            _, info = e.reset(seed=seed)
            assert 3 <= len(info["objects"]) <= 6
    finally:
        e.close()
    crowded = TaskSpec("crowded", "carrot", "plate", "on", distractors=tuple(r for r in RECEPTACLES if r != "plate"))
    with pytest.raises(LayoutError, match="without overlap"):
        sample_layout(crowded, np.random.default_rng(0), tries=5)


def test_image_keypoints_land_on_the_named_target_and_receiver():
    """The recorded keypoints (training labels for where the named objects are) hit those objects' pixels."""
    import mujoco

    from cover.sim.tasks import EVAL_TASKS

    size = 128
    env = TabletopEnv("carrot_on_plate", image_size=size)
    seg = mujoco.Renderer(env.scene.model, size, size)
    seg.enable_segmentation_rendering()
    try:
        for seed, task in enumerate(EVAL_TASKS):
            env.reset(seed=seed, options={"task": task.id})
            kp = env.image_keypoints()
            assert kp.shape == (4,) and kp.dtype == np.float32 and np.all(np.abs(kp) < 1)
            seg.update_scene(env.scene.data, camera="front", scene_option=env.scene.render_options())
            geom_ids = seg.render()[..., 0]
            for (x, y), name in zip(kp.reshape(2, 2), (task.target, task.receptacle)):
                col, row = int((x + 1) / 2 * size), int((y + 1) / 2 * size)
                hit = geom_ids[row, col]
                assert hit in env.scene.geoms[name], f"{task.id}: keypoint of {name} at ({row}, {col}) hits geom {hit}"
    finally:
        seg.close()
        env.close()


def _trace(env, actions):
    """Everything a step exposes, plus the raw MuJoCo state and derived body poses, for bitwise comparison."""
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        d = env.scene.data
        out.append(
            (obs["image"], obs["state"], reward, terminated, truncated, info["grasped"], info["success"],
             d.qpos.copy(), d.qvel.copy(), d.xpos.copy(), d.xquat.copy(), env.object_positions())
        )
    return out


def _assert_same_trace(a, b):
    assert len(a) == len(b)
    for step, (x, y) in enumerate(zip(a, b)):
        for i, (u, v) in enumerate(zip(x, y)):
            assert np.array_equal(np.asarray(u), np.asarray(v)), f"step {step}, item {i} differs after restore"


def test_restore_continues_bit_identically_across_grasp_release_and_reset():
    """A snapshot restored after a detour (a grasp, a release, even another episode) steps exactly as if the env
    had never left it: same images, states, events and MuJoCo state, bit for bit."""
    import copy

    from cover.sim.expert import Phase, ScriptedExpert

    detour, reference = TabletopEnv("carrot_on_plate"), TabletopEnv("carrot_on_plate")
    try:
        for e in (detour, reference):
            e.reset(seed=5)
        expert = ScriptedExpert()
        while detour.grasped is None:  # the expert until it holds the carrot, both envs in step
            if expert.phase == Phase.DESCEND:  # the last of these snapshots is the step before the gripper closes
                before_grasp, expert_before = detour.snapshot(), copy.deepcopy(expert)
                reference_before = reference.snapshot()
            a = expert.act(detour)
            detour.step(a)
            reference.step(a)
        assert detour.grasped == "carrot"
        holding, expert_holding = detour.snapshot(), copy.deepcopy(expert)

        # detour 1: open (the weld goes), wander, then come back to the held state
        rng = np.random.default_rng(0)
        _trace(detour, rng.uniform(detour.action_space.low, detour.action_space.high, size=(4, 7)))
        assert detour.grasped is None
        detour.restore(holding)
        assert detour.grasped == "carrot" and detour.scene.data.eq_active[detour.scene.weld_id["carrot"]] == 1
        moves = [copy.deepcopy(expert_holding).act(detour)] + [np.array([0.01, 0, 0.02, 0, 0, 0.05, 0.0])] * 3
        _assert_same_trace(_trace(detour, moves), _trace(reference, moves))

        # detour 2: another episode altogether, then back to before the grasp (restore twice from one snapshot)
        detour.reset(seed=99)
        for _ in range(2):
            detour.restore(before_grasp)
            reference.restore(reference_before)
            e1, e2 = copy.deepcopy(expert_before), copy.deepcopy(expert_before)
            a, b = [], []
            for _ in range(6):
                a += _trace(detour, [e1.act(detour)])
                b += _trace(reference, [e2.act(reference)])
            _assert_same_trace(a, b)
            assert detour.grasped == "carrot"
    finally:
        detour.close()
        reference.close()


def test_restore_rejects_what_is_not_a_snapshot(env):
    env.reset(seed=0)
    with pytest.raises(TypeError, match="EnvSnapshot"):
        env.restore({"qpos": 0})


def test_scene_objects_rows_match_the_keypoint_labels_and_the_rendered_objects():
    """Rows follow the OBJECTS order; the target and receiver rows equal the (separately tested) keypoint and
    position labels; every present object's image point lands on that object's pixels (segmentation)."""
    import mujoco

    from cover.sim.tasks import EVAL_TASKS

    size = 128
    env = TabletopEnv("carrot_on_plate", image_size=size)
    seg = mujoco.Renderer(env.scene.model, size, size)
    seg.enable_segmentation_rendering()
    names = list(OBJECTS)
    try:
        for seed, task in enumerate(EVAL_TASKS):
            env.reset(seed=seed, options={"task": task.id})
            rows = env.scene_objects()
            assert rows.shape == (len(OBJECTS) + 1, 6) and rows.dtype == np.float32
            present = {names[i] for i in np.flatnonzero(rows[:-1, 0] == 1)}
            assert present == set(task.objects)
            assert np.all(rows[[i for i, n in enumerate(names) if n not in present]] == 0)
            kp, pos = env.image_keypoints().reshape(2, 2), env.object_positions().reshape(2, 3)
            t = names.index(task.target)
            np.testing.assert_allclose(rows[t, 1:3], kp[0], atol=1e-6)
            np.testing.assert_allclose(rows[t, 3:6], pos[0], atol=1e-6)
            if task.relation != "stack":  # a block receiver is labelled by its grasp point here, its top there
                r = names.index(task.receptacle)
                np.testing.assert_allclose(rows[r, 1:3], kp[1], atol=1e-6)
                np.testing.assert_allclose(rows[r, 3:6], pos[1], atol=1e-6)
            np.testing.assert_allclose(rows[-1, [0, 3, 4, 5]], [1.0, *env.ee_pos], atol=1e-6)
            seg.update_scene(env.scene.data, camera="front", scene_option=env.scene.render_options())
            geom_ids = seg.render()[..., 0]
            gripper_geoms = np.flatnonzero(env.scene.model.geom_bodyid == env.scene.ee_body)
            for row, name, geoms in [(names.index(n), n, env.scene.geoms[n]) for n in task.objects] + [
                (-1, "the gripper", gripper_geoms)
            ]:
                x, y = rows[row, 1:3]
                hit = geom_ids[int((y + 1) / 2 * size), int((x + 1) / 2 * size)]
                assert hit in geoms, f"{task.id}: the image point of {name} hits geom {hit}"
    finally:
        seg.close()
        env.close()


def test_closed_near_names_the_object_under_the_gripper_on_the_step_that_closes(env):
    """Moved over the distractor and closed too high to grasp: that step's info names the distractor (not the
    target); steps that do not close, and a close command to a gripper already closed, name nothing."""
    env.reset(seed=1)
    assert env.task.target == "redbull_can"
    goal = env.scene.grasp_point("coke_can")
    for _ in range(12):  # over the can at the TCP's own height (well above the 3 cm vertical grasp reach)
        delta = np.clip(goal[:2] - env.ee_pos[:2], -0.05, 0.05)
        _, _, _, _, info = env.step(np.array([*delta, 0, 0, 0, 0, 1.0], np.float32))
        assert info["closed_near"] is None and info["target"] == "redbull_can"
    assert np.hypot(*(goal[:2] - env.ee_pos[:2])) < 0.01 and env.ee_pos[2] - goal[2] > 0.05
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.0], np.float32))
    assert info["closed_near"] == "coke_can" and info["grasped"] is None
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 0.0], np.float32))
    assert info["closed_near"] is None
