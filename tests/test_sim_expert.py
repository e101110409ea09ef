"""The scripted expert solves the suite; the CLI verbs and the video writer work end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cover.sim.env import EnvConfig, TabletopEnv
from cover.sim.expert import ScriptedExpert, evaluate_expert, run_expert_episode
from cover.sim.tasks import EVAL_TASKS


@pytest.mark.parametrize("task", [t.id for t in EVAL_TASKS])
def test_expert_solves_every_eval_task(task):
    stats = evaluate_expert(task, episodes=4, seed=100)
    assert stats.success_rate == 1.0, f"{task}: failed seeds {stats.failed_seeds}"
    assert 10 <= stats.mean_steps <= 30  # short horizon: the closed loop runs hundreds of episodes


def test_expert_solves_the_training_distribution_with_noise():
    stats = evaluate_expert("train", episodes=16, seed=0, noise=0.01)
    assert stats.success_rate >= 15 / 16, f"failed seeds {stats.failed_seeds}"
    assert stats.mean_steps <= 35


def test_expert_actions_are_bridge_actions_and_noise_is_seeded():
    env = TabletopEnv("carrot_on_plate", config=EnvConfig(render_observations=False))
    try:
        eps = [run_expert_episode(env, ScriptedExpert(noise=0.01, seed=s), 5) for s in (1, 1, 2)]
        a = eps[0].actions
        assert a.dtype == np.float32 and a.shape[1] == 7 and eps[0].success
        assert np.all(np.abs(a[:, :3]) <= 0.05 + 1e-6) and set(np.unique(a[:, 6])) <= {0.0, 1.0}
        assert np.array_equal(eps[0].actions, eps[1].actions)  # same noise seed -> same demo
        assert not np.array_equal(eps[0].actions, eps[2].actions)
        assert eps[0].states.shape == (len(a) + 1, 7)
    finally:
        env.close()


def test_expert_refuses_a_task_whose_objects_are_absent():
    from cover.sim.expert import imagine_chunk
    from cover.sim.tasks import TaskSpec

    env = TabletopEnv("carrot_on_plate", config=EnvConfig(render_observations=False))
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="not in the scene"):
            ScriptedExpert(task=TaskSpec("x", "coke_can", "plate", "on")).act(env)
        with pytest.raises(ValueError, match="not in the scene"):
            imagine_chunk(env, TaskSpec("x", "coke_can", "plate", "on"), 4)
        with pytest.raises(ValueError, match="steps must be >= 1"):
            imagine_chunk(env, env.task, 0)
    finally:
        env.close()


def test_record_video_and_grid(tmp_path):
    import imageio.v2 as imageio

    from cover.sim.video import image_grid, record_video, save_png

    frames = np.random.default_rng(0).integers(0, 255, size=(6, 33, 40, 3), dtype=np.uint8)  # odd height: padded
    path = record_video(frames, tmp_path / "sub" / "clip.mp4", fps=5)
    reader = imageio.get_reader(str(path))
    try:
        got = [f for f in reader]
    finally:
        reader.close()
    assert len(got) == 6 and got[0].shape == (34, 40, 3)
    assert not list(tmp_path.glob("sub/.clip*"))  # no temp file left behind
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        record_video(np.zeros((4, 8, 3), np.uint8), tmp_path / "bad.mp4")
    with pytest.raises(ValueError, match="uint8"):
        record_video(np.zeros((2, 8, 8, 3), np.float32), tmp_path / "bad.mp4")
    grid = image_grid([frames[0]] * 5, ["a", "b\nc", "d", "e", "f"], columns=3)
    assert grid.shape == (2 * (33 + 4 + 2 * 13), 3 * 40, 3)
    assert save_png(grid, tmp_path / "g.png").stat().st_size > 0


def test_cli_expert_prints_json(capsys):
    from cover.cli import main

    main(["sim", "expert", "--task", "spoon_on_towel", "--episodes", "2", "--seed", "3", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["task"] == "spoon_on_towel" and out["episodes"] == 2 and out["success_rate"] == 1.0


@pytest.mark.slow
def test_cli_render_writes_videos_and_grid(tmp_path):
    from cover.cli import main

    main(["sim", "render", "--out", str(tmp_path), "--image-size", "96"])
    assert len(list(tmp_path.glob("*.mp4"))) == len(EVAL_TASKS)
    assert (tmp_path / "task_suite.png").stat().st_size > 1000


def test_expert_retries_when_the_placed_object_is_moved_away():
    from cover.sim.expert import Phase

    env = TabletopEnv("carrot_on_plate", config=EnvConfig(render_observations=False, terminate_on_success=False))
    try:
        env.reset(seed=2)
        expert = ScriptedExpert()
        for _ in range(40):
            env.step(expert.act(env))
            if expert.phase == Phase.RETREAT:
                break
        assert expert.phase == Phase.RETREAT
        plate = env.scene.object_pos("plate")
        env.set_object_pose("carrot", plate + np.array([0.0, 0.15 if plate[1] < 0 else -0.15, 0.0]))  # knocked off
        assert not env.success
        for _ in range(40):
            env.step(expert.act(env))
            if env.success:
                break
        assert env.success and expert.phase == Phase.RETREAT
    finally:
        env.close()


@pytest.mark.parametrize("task", ["carrot_on_plate", "stack_green_on_yellow", "tennis_in_basket"])
def test_imagined_chunks_equal_what_the_expert_then_does(task):
    """From every state of a noise-free expert episode, a fresh imagined expert (phase inferred from the state:
    approach, descent, lift, lowering, retreat) emits exactly the next T actions the episode's expert took; and
    imagining leaves no trace, since the episode rolled with imagining in between matches one rolled without."""
    from cover.sim.expert import expert_chunk

    chunk = 4
    plain = TabletopEnv(task, config=EnvConfig(render_observations=False))
    env = TabletopEnv(task)
    try:
        episode = run_expert_episode(plain, ScriptedExpert(), seed=3)
        assert episode.success
        env.reset(seed=3)
        expert, states = ScriptedExpert(), []
        for t in range(episode.steps):
            imagined = expert_chunk(env, chunk)
            assert imagined.shape == (chunk, 7) and imagined.dtype == np.float32
            n = min(chunk, episode.steps - t)
            np.testing.assert_array_equal(imagined[:n], episode.actions[t : t + n], err_msg=f"from step {t}")
            obs, *_ = env.step(expert.act(env))
            states.append(obs["state"])
        np.testing.assert_array_equal(np.stack(states), episode.states[1:])
    finally:
        plain.close()
        env.close()


def test_imagining_another_target_heads_for_that_object():
    """A counterfactual chunk (the distractor onto the same receiver) differs from the expert's and, executed,
    brings the gripper closer to the distractor than it brings it to the true target."""
    from cover.sim.expert import expert_chunk, imagine_chunk
    from cover.sim.tasks import TaskSpec

    env = TabletopEnv("redbull_on_plate", config=EnvConfig(render_observations=False))
    other = TaskSpec("coke_on_plate", "coke_can", "plate", "on")
    try:
        for seed in range(4):
            env.reset(seed=seed)
            for _ in range(seed % 3):  # from a state a few expert steps in, too
                env.step(expert_chunk(env, 1)[0])
            true, counterfactual = expert_chunk(env, 4), imagine_chunk(env, other, 4)
            assert not np.allclose(true, counterfactual)

            def distances():
                return [np.linalg.norm(env.scene.grasp_point(n) - env.ee_pos) for n in ("coke_can", "redbull_can")]

            before = distances()
            for a in counterfactual:
                env.step(a)
            after = distances()
            assert before[0] - after[0] > before[1] - after[1] + 0.01, f"seed {seed}: {before} -> {after}"
    finally:
        env.close()
