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
        episode = rollout((11, 32, None, 0.0, perturbation, False, "", 0.0, 0.0, 0.0, "random"))
        assert episode is not None  # the expert still succeeds under perturbation
        env.reset(seed=11, options={"task": "train"})
        replayed = [env.step(a)[0]["state"] for a in episode.actions[:-1]]
        drift[perturbation] = float(np.abs(np.stack(replayed) - episode.states[1:]).max())
    env.close()
    assert drift[0.0] < 1e-6, drift
    assert drift[0.02] > 0.01, drift  # centimetres off the recorded path


def test_premature_closes_are_executed_and_the_expert_label_reopens():
    """Gripper perturbation: the executed gripper closes early on the way to the object, so the recorded states
    close more than once; the label at the first closed frame of each early close opens again (the expert
    resumed from that state), and the episode still succeeds. Unperturbed, the gripper closes once (the grasp)."""
    from cover.data.generate import GRIP_FLIP_STEPS, rollout

    closes = {}
    for grip in (0.0, 0.15):
        episode = rollout((11, 32, None, 0.0, 0.0, False, "", 0.0, grip, 0.0, "random"))
        assert episode is not None  # recovers and succeeds
        closed = episode.states[:, 6] < 0.5
        starts = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1  # frames where the recorded gripper is newly closed
        closes[grip] = len(starts)
        if grip:
            early = starts[:-1]  # every close before the grasp
            assert len(early) >= 1
            # the expert's label at an early-closed frame opens; the frame before it was labelled open too
            # (the close was executed, never recorded)
            assert (episode.actions[early, 6] >= 0.5).all() and (episode.actions[early - 1, 6] >= 0.5).all()
            # each early close lasts the executed flip (its later steps too are labelled open)
            assert all(closed[s : s + GRIP_FLIP_STEPS - 1].all() for s in early)
    assert closes[0.0] == 1, closes


def test_counterfactual_tasks_pick_another_target_and_another_receiver():
    from cover.data.generate import counterfactual_tasks
    from cover.sim.tasks import TaskSpec, get_task

    rng = np.random.default_rng(0)
    assert counterfactual_tasks(get_task("carrot_on_plate"), rng) == [None, None]  # nothing else in the scene
    other, none = counterfactual_tasks(get_task("redbull_on_plate"), rng)
    assert (other.target, other.receptacle, other.relation) == ("coke_can", "plate", "on") and none is None
    # a fitting second receiver: c = 1 puts the same target there; the block distractor is not a receiver of it
    task = TaskSpec("t", "carrot", "plate", "on", distractors=("green_block", "towel"))
    first, second = counterfactual_tasks(task, rng)
    assert (first.target, first.receptacle) == ("green_block", "plate")
    assert (second.target, second.receptacle, second.relation) == ("carrot", "towel", "on")
    # stacking: another block and the basket both receive the target (seeded choice); the basket is not graspable
    task = TaskSpec("s", "green_block", "yellow_block", "stack", distractors=("red_block", "yellow_basket"))
    pairs = {tuple(counterfactual_tasks(task, np.random.default_rng(s))) for s in range(8)}
    assert {(a.target, a.receptacle, a.relation) for a, _ in pairs} == {("red_block", "yellow_block", "stack")}
    assert {(b.target, b.receptacle, b.relation) for _, b in pairs} == {
        ("green_block", "red_block", "stack"), ("green_block", "yellow_basket", "in")
    }
    # no second receiver: c = 1 falls back to the graspable distractor c = 0 did not take
    task = TaskSpec("u", "tennis_ball", "yellow_basket", "in", distractors=("pingpong_ball", "orange"))
    picks = {tuple(t.target for t in counterfactual_tasks(task, np.random.default_rng(s))) for s in range(8)}
    assert picks == {("pingpong_ball", "orange"), ("orange", "pingpong_ball")}


def test_counterfactual_pick_category_aims_at_the_distractor_of_the_targets_category():
    from cover.data.generate import counterfactual_tasks
    from cover.sim.tasks import TaskSpec

    task = TaskSpec("t", "redbull_can", "plate", "on", distractors=("carrot", "coke_can", "orange", "towel"))
    picks = {s: counterfactual_tasks(task, np.random.default_rng(s), "category")[0].target for s in range(12)}
    assert set(picks.values()) == {"coke_can"}, picks  # the one drink can among the graspable distractors
    plain = {counterfactual_tasks(task, np.random.default_rng(s))[0].target for s in range(12)}
    assert plain == {"carrot", "coke_can", "orange"}  # the plain rule: any graspable distractor
    # no distractor of the target's category: the plain seeded choice, draw for draw
    task = TaskSpec("u", "spoon", "plate", "on", distractors=("carrot", "orange"))
    for s in range(6):
        assert (counterfactual_tasks(task, np.random.default_rng(s), "category")
                == counterfactual_tasks(task, np.random.default_rng(s)))
    with pytest.raises(ValueError, match="'random' or 'category'"):
        counterfactual_tasks(task, np.random.default_rng(0), "nearest")
    from cover.eval.demo_config import DemoConfig

    with pytest.raises(ValueError, match="'random' or 'category', got 'nearest'"):
        DemoConfig(counterfactual_pick="nearest")
    with pytest.raises(ValueError, match="need data_source 'sim'"):
        DemoConfig(data_source="synthetic", verifier_extra_confusers=0.5)


def test_confuser_episodes_hold_a_distractor_of_the_targets_category():
    """`confusers` reaches the env's training sampler through a rollout; the scene labels name the confuser."""
    from cover.data.generate import rollout
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import MOVABLE

    names, checked = list(OBJECTS), 0
    for seed in range(6):
        episode = rollout((seed, 32, None, 0.0, 0.0, True, "", 0.0, 0.0, 1.0, "category"))
        assert episode is not None
        target = episode.task_id.removeprefix("train/").split("-")[0]
        if not any(OBJECTS[n].category == OBJECTS[target].category for n in MOVABLE if n != target):
            continue  # a category of one (spoon, cup, sponge): no confuser exists
        c0 = names[int(episode.counterfactual_objects[0, 0, 0])]
        assert c0 != target and OBJECTS[c0].category == OBJECTS[target].category, (seed, target, c0)
        checked += 1
    assert checked >= 3, checked


def test_scene_labels_leave_the_rollout_unchanged_and_hold_imagined_chunks():
    """With labels on, the recorded episode (DART-perturbed here) is bit-identical to one without; every
    frame's counterfactual is what a fresh expert for the other task does from that frame's state."""
    from cover.data.generate import counterfactual_tasks, rollout
    from cover.sim.env import TabletopEnv
    from cover.sim.expert import expert_chunk, imagine_chunk
    from cover.sim.objects import OBJECTS

    job = (5, 32, "redbull_on_plate", 0.0, 0.02)
    plain, labelled = rollout((*job, False, "", 0.0, 0.0, 0.0, "random")), rollout((*job, True, "", 0.0, 0.0, 0.0, "random"))
    assert plain is not None and labelled is not None and plain.objects is None
    for name in ("images", "states", "actions", "keypoints", "positions"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(labelled, name), err_msg=name)
    length = len(labelled.actions)
    assert labelled.objects.shape == (length, len(OBJECTS) + 1, 6)
    assert labelled.counterfactuals.shape == (length, 2, 4, 7)
    assert labelled.counterfactual_mask.tolist() == [[True, False]] * length  # coke can: yes; other receiver: none
    assert np.all(labelled.counterfactuals[:, 1] == 0)
    names = list(OBJECTS)  # c = 0 is for the coke can onto the plate; c = 1 does not exist
    assert labelled.counterfactual_objects.tolist() == [[[names.index("coke_can"), names.index("plate")], [-1, -1]]] * length
    # replay the executed actions (recorded states are the ground truth) and imagine independently per frame
    env = TabletopEnv("redbull_on_plate", render_observations=False)
    env.reset(seed=5)
    other = counterfactual_tasks(env.task, np.random.default_rng([5, 2]))[0]
    assert other.target == "coke_can"
    for t in range(3):
        np.testing.assert_array_equal(env.scene_objects(), labelled.objects[t])
        np.testing.assert_array_equal(imagine_chunk(env, other, 4), labelled.counterfactuals[t, 0])
        assert not np.allclose(expert_chunk(env, 4), labelled.counterfactuals[t, 0])
        np.testing.assert_array_equal(env.step(labelled.actions[t])[0]["state"], labelled.states[t + 1])
    env.close()


def test_generated_scene_labels_round_trip_through_lerobot(tmp_path):
    from cover.data.lerobot import COUNTERFACTUAL_KEY, COUNTERFACTUAL_MASK_KEY, OBJECTS_KEY
    from cover.sim.objects import OBJECTS

    summary = generate_dataset(tmp_path / "ds", episodes=2, seed=2, image_size=32, split="eval")
    feats = read_meta(summary.root).features
    assert feats[OBJECTS_KEY]["shape"] == [(len(OBJECTS) + 1) * 6] and feats[OBJECTS_KEY]["names"][-1] == "gripper_z"
    assert feats[COUNTERFACTUAL_KEY]["shape"] == [2 * 4 * 7] and feats[COUNTERFACTUAL_MASK_KEY]["dtype"] == "bool"
    w = load_windows(summary.root, history=6, chunk=4)
    assert w.objects.shape == (len(w), len(OBJECTS) + 1, 6) and w.counterfactuals.shape == (len(w), 2, 4, 7)
    # the eval split starts with carrot_on_plate (no alternatives) and eggplant_in_basket (none either)
    assert not w.counterfactual_mask.any() and not w.counterfactuals.any()
    np.testing.assert_array_equal(w.objects[:, -1, 3:6], w.states[:, :3])  # the gripper row is the TCP
    names = list(OBJECTS)
    np.testing.assert_allclose(w.objects[w.episode == 0, names.index("carrot"), 1:3], w.keypoints[w.episode == 0, :2], atol=1e-6)
    assert w.counterfactual_objects.shape == (len(w), 2, 2) and (w.counterfactual_objects == -1).all()
    # the training mix: each counterfactual's task is recorded, its target is in the scene, and c = 0 keeps the
    # receiver the window's own template names
    from cover.data.lerobot import COUNTERFACTUAL_OBJECTS_KEY
    from cover.rephrase.bank import SceneRephraser
    from cover.sim.tasks import instruction_for
    from cover.training.negatives import counterfactual_instructions

    mix = generate_dataset(tmp_path / "mix", episodes=3, seed=7000, image_size=32)
    assert read_meta(mix.root).features[COUNTERFACTUAL_OBJECTS_KEY]["dtype"] == "int64"
    m = load_windows(mix.root, history=6, chunk=4)
    cf = m.counterfactual_objects
    assert cf.dtype == np.int64 and (cf[:, 0, 0] >= 0).any()
    for i in np.flatnonzero(cf[:, 0, 0] >= 0):
        assert m.objects[i, cf[i, 0, 0], 0] == 1.0 and m.objects[i, cf[i, 0, 1], 0] == 1.0  # present in the scene
        target, receiver = SceneRephraser().parse(m.instruction(i))
        assert names[cf[i, 0, 1]] == receiver and names[cf[i, 0, 0]] != target
    named = counterfactual_instructions(m)
    i = int(np.flatnonzero(m.counterfactual_mask[:, 0])[0])
    assert named[i][0] == instruction_for(names[cf[i, 0, 0]], names[cf[i, 0, 1]]) != m.instruction(i)
    without = generate_dataset(tmp_path / "plain", episodes=1, seed=2, image_size=32, split="eval", scene_labels=False)
    assert OBJECTS_KEY not in read_meta(without.root).features
    plain = load_windows(without.root)
    assert plain.objects is None and plain.counterfactuals is None and plain.counterfactual_mask is None


def test_driven_rollouts_execute_the_driver_and_record_the_expert_from_each_state(tmp_path):
    """DAgger-style data: with driver share 1 every chunk is the driver policy's (replaying them reproduces the
    recorded states), every frame's action is what a fresh expert resumed at that state commands, and the
    episode is kept although the untrained driver fails."""
    import torch

    from cover.data.generate import _driver_chunk, generate_dataset, rollout
    from cover.data.windows import ActionStats
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.sim.env import STATE_DIM, TabletopEnv
    from cover.sim.expert import ScriptedExpert, imagine_chunk

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=STATE_DIM)
    policy = FlowPolicy(cfg, ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32)),
                        ActionStats(np.zeros(STATE_DIM, np.float32), np.ones(STATE_DIM, np.float32)))
    policy.save_pretrained(tmp_path / "driver")
    episode = rollout((11, 32, None, 0.0, 0.0, False, str(tmp_path / "driver"), 1.0, 0.0, 0.0, "random"))
    assert episode is not None  # kept: an untrained driver does not finish the task
    env = TabletopEnv("train", image_size=32)
    obs, _ = env.reset(seed=11, options={"task": "train"})
    driver = FlowPolicy.from_pretrained(tmp_path / "driver")
    label_replay_differs = False
    for t in range(len(episode.actions)):
        np.testing.assert_array_equal(obs["state"], episode.states[t])
        expert = ScriptedExpert()
        expert.resume(env)
        np.testing.assert_allclose(episode.actions[t], expert.act(env), atol=1e-6)
        # the expert's own chunk from this state, imagined independently on the replayed env
        np.testing.assert_allclose(episode.expert_chunks[t], imagine_chunk(env, env.task, 4), atol=1e-6)
        if t % 4 == 0:
            chunk = _driver_chunk(driver, obs, env.task.instruction, 11 * 997 + t)
        label_replay_differs |= not np.allclose(chunk[t % 4], episode.actions[t], atol=1e-4)
        np.testing.assert_allclose(episode.executed[t], chunk[t % 4], atol=1e-6)  # what ran is recorded
        obs, *_ = env.step(chunk[t % 4])
    env.close()
    assert label_replay_differs  # the recorded labels are not what was executed
    assert episode.executed.shape == episode.actions.shape and episode.expert_chunks.shape == (len(episode.actions), 4, 7)
    # undriven episodes record neither
    plain = rollout((11, 32, None, 0.0, 0.0, False, "", 0.0, 0.0, 0.0, "random"))
    assert plain is not None and plain.executed is None and plain.expert_chunks is None
    with pytest.raises(ValueError, match="driver_share"):
        generate_dataset(tmp_path / "d", 1, driver=tmp_path / "driver", driver_share=0.0)


def test_the_driver_samples_with_a_fixed_thread_count_whatever_the_caller_has():
    """Driven episodes diverge from float rounding, which depends on torch's thread count: every driver call runs
    with `DRIVER_THREADS` (the data workers inherit OMP_NUM_THREADS or the core count) and gives the caller's
    count back, also when sampling fails."""
    import torch

    from cover.data.generate import DRIVER_THREADS, _driver_chunk

    seen = []

    class Spy:
        def __init__(self, fail: bool = False) -> None:
            self.fail = fail

        def sample_chunks(self, images, states, instructions, generator=None):
            seen.append(torch.get_num_threads())
            if self.fail:
                raise RuntimeError("sampling failed")
            return torch.zeros(1, 4, 7)

    obs = {"image": np.zeros((8, 8, 3), np.uint8), "state": np.zeros(7, np.float32)}
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert _driver_chunk(Spy(), obs, "put the carrot on the plate", 3).shape == (4, 7)
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError, match="sampling failed"):
            _driver_chunk(Spy(fail=True), obs, "put the carrot on the plate", 3)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen == [DRIVER_THREADS, DRIVER_THREADS] and DRIVER_THREADS == 1


def test_data_workers_run_one_torch_thread_each(tmp_path, monkeypatch):
    """With workers > 1 every worker process starts with one torch thread (the initializer), whatever torch's
    default; two workers with one thread per core each oversubscribe two cores."""
    import torch

    import cover.data.generate as generate

    made = {}

    class Pool:
        def __init__(self, workers, **kwargs):
            made.update(kwargs, workers=workers)
            raise RuntimeError("stop before rolling")

    monkeypatch.setattr(generate, "ProcessPoolExecutor", Pool)
    with pytest.raises(RuntimeError, match="stop before rolling"):
        generate.generate_dataset(tmp_path / "d", 2, workers=2, image_size=32)
    assert made["workers"] == 2 and made["initializer"] is generate._one_thread_worker
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        made["initializer"]()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_driven_windows_take_the_history_from_what_ran_and_the_chunk_from_the_expert(tmp_path):
    """A driven LeRobot dataset round trip: windows' histories are the executed actions (right-aligned, masked
    before the start), their chunks the recorded expert chunk of the frame; a hand-made case for the cutting."""
    import torch

    from cover.data.lerobot import EXECUTED_KEY, EXPERT_CHUNK_KEY, read_episodes
    from cover.data.windows import ActionStats, driven_windows
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.sim.env import STATE_DIM

    executed = np.arange(5 * 2, dtype=np.float32).reshape(5, 2)
    expert = 100 + np.arange(5 * 3 * 2, dtype=np.float32).reshape(5, 3, 2)
    h, hm, c, cm = driven_windows(executed, expert, history=2, chunk=4)
    np.testing.assert_array_equal(h[3], executed[1:3])
    assert hm[0].tolist() == [False, False] and hm[3].all()
    assert hm[1].tolist() == [False, True] and np.array_equal(h[1, 1], executed[0])
    np.testing.assert_array_equal(c[2, :3], expert[2])
    assert cm[2].tolist() == [True, True, True, False] and not c[2, 3].any()
    with pytest.raises(ValueError, match="expert_chunks must be"):
        driven_windows(executed, expert[:4], 2, 4)

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=STATE_DIM)
    FlowPolicy(cfg, ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32)),
               ActionStats(np.zeros(STATE_DIM, np.float32), np.ones(STATE_DIM, np.float32))).save_pretrained(tmp_path / "p")
    summary = generate_dataset(tmp_path / "driven", 1, image_size=32, seed=3, driver=tmp_path / "p", driver_share=1.0)
    meta, (ep,) = read_episodes(summary.root)
    assert EXECUTED_KEY in meta.features and EXPERT_CHUNK_KEY in meta.features
    windows = load_windows(summary.root, history=6, chunk=4)
    np.testing.assert_allclose(windows.histories[7], ep.executed[1:7])
    np.testing.assert_allclose(windows.chunks[7], ep.expert_chunks[7])
    assert not np.allclose(windows.histories[7], ep.actions[1:7])  # not the per-step labels
    plain = generate_dataset(tmp_path / "plain", 1, image_size=32, seed=3)
    assert EXECUTED_KEY not in read_meta(plain.root).features
    with pytest.raises(FileNotFoundError, match="driver policy"):
        generate_dataset(tmp_path / "d", 1, driver=tmp_path / "missing")


def test_in_order_keeps_job_order_and_bounds_what_is_in_flight():
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    from cover.data.generate import in_order

    submitted, lock = [], threading.Lock()

    def job(k: int) -> int:
        time.sleep(0.02 * (k % 3 == 0))  # later jobs often finish first
        return k * k

    def jobs():
        for k in range(100):
            with lock:
                submitted.append(k)
            yield k

    with ThreadPoolExecutor(4) as ex:
        got = []
        for r in in_order(ex, job, jobs(), window=3):
            got.append(r)
            if len(got) == 10:
                break
    assert got == [k * k for k in range(10)]
    assert len(submitted) <= 10 + 3, f"{len(submitted)} jobs submitted for 10 results with a window of 3"
    with pytest.raises(ValueError, match="window must be >= 1"):
        next(in_order(ex, job, jobs(), window=0))


def test_two_workers_write_the_single_worker_dataset_and_return(tmp_path):
    """Worker processes that are still rolling when enough episodes are in must not hang the writer (a pool
    terminated them midway through sending an episode), and the dataset does not depend on `workers`."""
    one = generate_dataset(tmp_path / "one", episodes=3, seed=4, image_size=32)
    two = generate_dataset(tmp_path / "two", episodes=3, seed=4, image_size=32, workers=2)
    a, b = (load_windows(s.root, history=6, chunk=4) for s in (one, two))
    assert (two.episodes, two.frames) == (one.episodes, one.frames)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.chunks, b.chunks)
