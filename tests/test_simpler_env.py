"""One SIMPLER task built from assets laid out of the SIMPLER copy: build, reset, render, expert, action convention.

The assets come from `../shared/simpler/ManiSkill2_real2sim` next to the clone (or $COVER_SIMPLER_SOURCE); when that
folder is absent the tests fail with its name, never skip.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

SOURCE = Path(os.environ.get("COVER_SIMPLER_SOURCE", Path(__file__).resolve().parents[1] / ".." / "shared" / "simpler" / "ManiSkill2_real2sim"))


@pytest.fixture(scope="module")
def asset_root(tmp_path_factory, one_torch_thread_per_module):
    if not (SOURCE / "data" / "custom").is_dir():
        pytest.fail(f"the SIMPLER asset copy {SOURCE.resolve()} is missing (set COVER_SIMPLER_SOURCE to a SIMPLER checkout)")
    from cover.sim.simpler.assets import layout_assets

    root = tmp_path_factory.mktemp("simpler_assets")
    layout_assets(SOURCE, root)
    return root


@pytest.fixture(scope="module")
def env(asset_root):
    from cover.sim.simpler.env import SimplerEnv

    e = SimplerEnv("simpler/carrot_on_plate", assets=str(asset_root), image_size=64, camera_width=160, camera_height=120)
    yield e
    e.close()


def test_builds_resets_and_renders_the_real_background(env):
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (7,) and np.isfinite(obs["state"]).all()
    assert info["instruction"] == "put carrot on plate" and info["success"] is False and info["episode_id"] == 3
    assert env.num_configs == 24  # SIMPLER's 12 position pairs x 2 orientations
    # the green-screened background is the real Bridge photo: compare the top-left corner (wall, no robot there)
    from PIL import Image

    photo = Image.open(next(iter(env.base.rgb_overlay_paths.values()))).convert("RGB")
    photo = np.asarray(photo.resize((64, 64), Image.BILINEAR), dtype=np.float64)
    corner = (slice(0, 10), slice(0, 10))
    assert np.abs(obs["image"][corner].astype(np.float64) - photo[corner]).mean() < 12.0
    # the objects are drawn over it: the carrot's projected pixel is orange-ish (red > blue), not the wall
    x, y = ((env.image_keypoints()[:2] + 1) / 2 * 64).astype(int)
    r, g, b = obs["image"][y, x].astype(int)
    assert r > b + 40


def test_delta_xyz_moves_the_end_effector_by_that_amount(env):
    env.reset(seed=0)
    for _ in range(2):  # let the arm settle on its start target
        env.step([0, 0, 0, 0, 0, 0, 1])
    start = env.ee_pose()[0]
    delta = np.array([0.02, -0.01, 0.015])
    for _ in range(4):
        env.step([*delta, 0, 0, 0, 1])
    for _ in range(3):
        env.step([0, 0, 0, 0, 0, 0, 1])
    moved = env.ee_pose()[0] - start
    np.testing.assert_allclose(moved, 4 * delta, atol=0.006)
    # the state's xyz is the same base-frame position
    np.testing.assert_allclose(env._observation(env.ms.unwrapped.get_obs())["state"][:3], env.ee_pose()[0], atol=1e-6)


def test_scripted_expert_succeeds_on_a_fixed_episode(env):
    from cover.sim.simpler.expert import SimplerExpert, run_simpler_episode

    success, steps = run_simpler_episode(env, SimplerExpert(), episode_id=5)
    assert success and steps < env.max_episode_steps
    assert env.success


def test_steps_with_the_camera_off_give_the_same_states_success_and_next_frame(env):
    """`observe_images = False` (the closed loop's steps inside a chunk) skips ManiSkill's camera pass: the image is
    blank, while the states, the success, the step count and the first frame rendered afterwards are those of the
    same episode stepped with the camera on."""
    from cover.sim.simpler.expert import SimplerExpert

    runs = []
    for camera_inside in (True, False):
        env.reset(seed=5)
        expert, states, successes, frames = SimplerExpert(), [], [], []
        try:
            for t in range(24):
                env.observe_images = camera_inside or t % 4 == 3
                obs, _, _, _, info = env.step(expert.act(env))
                states.append(obs["state"])
                successes.append(info["success"])
                if t % 4 == 3:
                    frames.append(obs["image"])
                elif not camera_inside:
                    assert not obs["image"].any()
        finally:
            env.observe_images = True
        runs.append((np.stack(states), successes, np.stack(frames), env.elapsed_steps))
    (s_on, ok_on, f_on, n_on), (s_off, ok_off, f_off, n_off) = runs
    np.testing.assert_array_equal(s_on, s_off)
    assert ok_on == ok_off and n_on == n_off == 24
    np.testing.assert_array_equal(f_on, f_off)
    assert f_on.std() > 10


def test_expert_closes_the_gripper_before_lifting_a_spoon_on_the_table(asset_root):
    """Spoon config 13: the descent stops with the fingertips on the table while the controller's target runs on
    below it; pressing there jammed the fingers open through the close, and the lift then pinched only the spoon's
    top, which slipped. The expert must bring the target back to the hand and lift only once the fingers have shut."""
    from cover.sim.expert import Phase
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.expert import SimplerExpert

    e = SimplerEnv("simpler/spoon_on_towel", assets=str(asset_root), render_observations=False)
    try:
        e.reset(seed=13, options={"episode_id": 13})
        expert, openings_at_lift, success = SimplerExpert(), [], False
        for _ in range(e.max_episode_steps):
            before = expert.phase
            action = expert.act(e)
            if before == Phase.CLOSE and expert.phase == Phase.LIFT:
                openings_at_lift.append(e.gripper_opening())
            _, _, terminated, truncated, info = e.step(action)
            success = success or bool(info["success"])
            if terminated or truncated:
                break
    finally:
        e.close()
    assert openings_at_lift, "the expert never got to lifting the spoon"
    assert openings_at_lift[0] < 0.8, f"the first lift began with the gripper {openings_at_lift[0]:.2f} open (jammed)"
    assert len(openings_at_lift) == 1 and success  # one grasp held all the way to the towel


def _expert_states(env, seed: int, steps: int, imagine: int = 0) -> np.ndarray:
    from cover.sim.simpler.expert import SimplerExpert, imagine_simpler_chunk

    env.reset(seed=seed)
    expert, states = SimplerExpert(), []
    for _ in range(steps):
        if imagine:
            imagine_simpler_chunk(env, imagine)
        obs, *_ = env.step(expert.act(env))
        states.append(obs["state"])
    return np.stack(states)


def test_an_episode_depends_on_its_seed_not_on_the_episodes_before(asset_root):
    """SIMPLER settles a new episode's objects with the robot where the last episode left it and PhysX keeps
    contact state across resets: spoon config 4 played after config 3 departed from the same config played first
    (by up to 0.03 in the state vector, or by two steps to success, in separate runs). With a fresh scene per
    episode the two are identical."""
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.expert import SimplerExpert

    def play(env, config: int) -> np.ndarray:
        env.reset(seed=config, options={"episode_id": config})
        expert, states = SimplerExpert(), []
        for _ in range(env.max_episode_steps):
            obs, _, terminated, truncated, _ = env.step(expert.act(env))
            states.append(obs["state"])
            if terminated or truncated:
                break
        return np.stack(states)

    first, later = (SimplerEnv("simpler/spoon_on_towel", assets=str(asset_root), render_observations=False) for _ in range(2))
    try:
        alone = play(first, 4)
        play(later, 3)
        after = play(later, 4)
    finally:
        first.close()
        later.close()
    assert alone.shape == after.shape and np.array_equal(alone, after), (
        f"config 4 alone vs after config 3: {len(alone)} / {len(after)} steps, "
        f"max state difference {np.abs(alone[: len(after)] - after[: len(alone)]).max():.2e}"
    )


def test_imagined_expert_chunk_leaves_the_rollout_untouched_and_heads_for_the_receiver(env):
    """The oracle row's reference: looked ahead in a shadow env, so the rollout is bit for bit the same; taken
    over mid-carry, the fresh expert's chunk keeps the grip closed and moves the hand toward the plate."""
    from cover.sim.expert import Phase
    from cover.sim.simpler.expert import SimplerExpert, imagine_simpler_chunk

    plain = _expert_states(env, seed=2, steps=25)
    assert np.array_equal(plain, _expert_states(env, seed=2, steps=25, imagine=4))

    env.reset(seed=2)
    expert = SimplerExpert()
    while expert.phase != Phase.CARRY:
        assert env.elapsed_steps < env.max_episode_steps, "the expert never carried the carrot"
        env.step(expert.act(env))
    env.step(expert.act(env))  # one step into the carry, the hand at the carry height
    resumed = SimplerExpert()
    resumed.resume(env)
    assert resumed.phase == Phase.CARRY
    chunk = imagine_simpler_chunk(env, 4)
    hand = env.ee_pose()[0]
    plate = env.to_base(env.object_pose(env.task.target)[0][None])[0]
    to_plate = (plate - hand)[:2] / np.linalg.norm((plate - hand)[:2])
    moves = chunk[:, :2].sum(0)
    assert np.all(chunk[:, 6] == 0.0), "the imagined carry opened the gripper"
    assert moves @ to_plate / np.linalg.norm(moves) > 0.9, f"the chunk moves along {moves}, the plate is along {to_plate}"

    # the grasp is contact-derived: a restored env has no contacts until it steps, so the snapshot carries it
    from cover.sim.simpler.expert import _shadow

    shadow = _shadow(env)
    shadow.reset(seed=5)
    assert not shadow.is_grasped(env.task.source)
    shadow.restore(env.snapshot())
    assert shadow.is_grasped(env.task.source), "a restored env forgot the grasp it was given"
    shadow.step_unobserved(chunk[0])
    assert shadow.is_grasped(env.task.source), "the held carrot fell out of the restored grip after one step"


def test_info_says_how_an_episode_ends_the_expert_succeeds_a_close_over_the_distractor_is_the_wrong_object(asset_root):
    """The keys `episode_ending` reads, on the OOD scene whose distractor shares the target's noun: the expert's
    first close is at the yellow block and its first grasp is it; a hand moved open above the green block and
    closed there closes nearest the green block (the wrong object), and only the step that closes says so."""
    from cover.eval.closed_loop import Rollout
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.expert import SimplerExpert

    yellow, green = "baked_yellow_cube_3cm", "baked_green_cube_3cm"
    env = SimplerEnv("simpler/yellow_block_on_plate", assets=str(asset_root), image_size=64, camera_width=160,
                     camera_height=120)
    try:
        assert env.movable == (yellow, green)  # the plate is a receiver
        _, info = env.reset(seed=1)
        assert (info["target"], info["grasped"], info["closed_near"]) == (yellow, None, None)
        run, expert = Rollout(), SimplerExpert()
        while not env.success and env.elapsed_steps < env.max_episode_steps:
            *_, info = env.step(expert.act(env))
            run.observe(info)
        run.success = env.success
        assert run.success and run.closes[:1] == [yellow] and run.grasps[:1] == [yellow]
        assert run.ending == "success"

        _, info = env.reset(seed=1)
        run = Rollout()
        run.observe(info)
        above = env.to_base(env.object_pose(green)[0][None])[0] + np.array([0.0, 0.0, 0.08])
        for _ in range(40):
            step = np.clip(above - env.ee_target(), -0.05, 0.05)
            if np.abs(step).max() < 1e-3:
                break
            *_, info = env.step([*step, 0, 0, 0, 1])
            run.observe(info)
            assert info["closed_near"] is None, "an open command reported a close"
        hand = env.ee_pose()[0]
        gaps = {m: np.linalg.norm(env.to_base(env.object_pose(m)[0][None])[0][:2] - hand[:2]) for m in (yellow, green)}
        assert gaps[green] < 0.03 < gaps[yellow], f"the hand did not reach the green block: {gaps}"
        *_, info = env.step([0, 0, 0, 0, 0, 0, 0])
        run.observe(info)
        assert info["closed_near"] == green and info["grasped"] is None  # closed 8 cm above it: nothing held
        *_, info = env.step([0, 0, 0, 0, 0, 0, 0])
        run.observe(info)
        assert info["closed_near"] is None, "a gripper that stays closed reported a second close"
        assert run.closes == [green] and run.grasps == [] and run.ending == "closed_near_other"
    finally:
        env.close()


@pytest.fixture(scope="module")
def ood_env(asset_root):
    """The OOD scene whose distractor a gripper could take: the eggplant onto the plate, beside the carrot."""
    from cover.sim.simpler.env import SimplerEnv

    e = SimplerEnv("simpler/eggplant_on_plate", assets=str(asset_root), image_size=64, camera_width=160, camera_height=120)
    yield e
    e.close()


def test_scene_label_names_every_object_where_it_is_drawn(ood_env):
    """One row per catalogue model, in order, then the end effector: the scene's three objects and the gripper are
    present, every other row is zero; the source and receiver rows are `object_positions` / `image_keypoints`; the
    projected pixels of the carrot and the eggplant show their colours (orange, purple), not the table."""
    from cover.sim.simpler.tasks import MODELS

    env = ood_env
    obs, _ = env.reset(seed=1)
    label = env.scene_objects()
    names = list(MODELS)
    assert label.shape == (len(names) + 1, 6) and label.dtype == np.float32
    present = {names[i] for i in np.flatnonzero(label[:-1, 0] > 0.5)}
    assert present == {"eggplant", "bridge_plate_objaverse_larger", "bridge_carrot_generated_modified"}
    assert label[-1, 0] == 1.0
    absent = [i for i, n in enumerate(names) if n not in present]
    assert not label[absent].any()
    src, plate = names.index("eggplant"), names.index("bridge_plate_objaverse_larger")
    np.testing.assert_allclose(label[src, 3:6], env.object_positions()[:3], atol=1e-5)
    np.testing.assert_allclose(label[plate, 3:6], env.object_positions()[3:], atol=1e-5)
    np.testing.assert_allclose(label[[src, plate], 1:3].reshape(-1), env.image_keypoints(), atol=1e-5)
    np.testing.assert_allclose(label[-1, 3:6], env.ee_pose()[0], atol=1e-5)

    def colour(row: int) -> np.ndarray:
        x, y = ((label[row, 1:3] + 1) / 2 * 64).astype(int)
        return obs["image"][y, x].astype(int)

    r, g, b = colour(names.index("bridge_carrot_generated_modified"))
    assert r > b + 40, f"the carrot's labelled pixel is rgb({r}, {g}, {b})"
    r, g, b = colour(src)
    assert b > g + 40, f"the eggplant's labelled pixel is rgb({r}, {g}, {b})"


def test_counterfactual_chunk_heads_for_the_other_object_and_leaves_the_rollout_alone(ood_env):
    """c = 0 of the eggplant scene is the carrot onto the plate (its only other movable object; no c = 1): imagined
    from the start state its chunk differs from the true one, and executed it brings the hand nearer the carrot
    while the true chunk brings it nearer the eggplant. Imagining it changes neither the env nor the shadow's task."""
    from cover.sim.simpler.data import counterfactual_simpler_objects, counterfactual_simpler_tasks
    from cover.sim.simpler.expert import _shadow, imagine_simpler_chunk
    from cover.sim.simpler.tasks import MODELS

    env = ood_env
    carrot, eggplant = "bridge_carrot_generated_modified", "eggplant"
    alternatives = counterfactual_simpler_tasks(env.task, np.random.default_rng(0))
    assert alternatives[1] is None and alternatives[0].source == carrot and alternatives[0].target == env.task.target
    assert alternatives[0].instruction == "put the carrot on the plate"
    rows = list(MODELS)
    assert counterfactual_simpler_objects(alternatives).tolist() == [
        [rows.index(carrot), rows.index(env.task.target)], [-1, -1]]

    def gap(model: str) -> float:
        centre = env.to_base(env.object_pose(model)[0][None])[0]
        return float(np.linalg.norm(centre[:2] - env.ee_pose()[0][:2]))

    def run(chunk: np.ndarray) -> dict[str, float]:
        env.reset(seed=1)
        before = {m: gap(m) for m in (carrot, eggplant)}
        for a in chunk:
            env.step(a)
        return {m: before[m] - gap(m) for m in (carrot, eggplant)}  # how much nearer each object the hand came

    env.reset(seed=1)
    state = env.ms.unwrapped.get_state_dict()
    true = imagine_simpler_chunk(env, 4)
    other = imagine_simpler_chunk(env, 4, task=alternatives[0])
    after = env.ms.unwrapped.get_state_dict()
    assert all(np.array_equal(np.asarray(state["actors"][k]), np.asarray(after["actors"][k])) for k in state["actors"])
    assert _shadow(env).task == env.task, "the shadow env kept the counterfactual task"
    assert np.abs(true - other).max() > 0.01, "the counterfactual chunk is the true chunk"
    toward_true, toward_other = run(true), run(other)
    assert toward_other[carrot] > 0.02 and toward_other[carrot] > toward_true[carrot] + 0.02, (toward_true, toward_other)
    assert toward_true[eggplant] > toward_other[eggplant], (toward_true, toward_other)

    with pytest.raises(ValueError, match="the scene's own objects"):
        from dataclasses import replace

        imagine_simpler_chunk(env, 4, task=replace(env.task, source="bridge_spoon_generated_modified"))


def test_simpler_data_with_scene_labels_names_the_counterfactual_tasks(ood_env, tmp_path):
    """A labelled SIMPLER dataset (one training scene: carrot onto plate beside the spoon) loads with SIMPLER's
    catalogue: the scene label's rows, counterfactual chunks for c = 0 only, and their instruction is the
    template naming the spoon."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows
    from cover.sim.simpler.tasks import MODELS, training_scene
    from cover.training.negatives import counterfactual_instructions
    from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

    assert training_scene(0).distractors == ("bridge_spoon_generated_modified",)
    generate_dataset(tmp_path / "d", 1, seed=0, split="train", image_size=32, suite="simpler", scene_labels=True)
    w = load_windows(tmp_path / "d", DEFAULT_HISTORY, DEFAULT_CHUNK)
    assert w.tasks == [training_scene(0).instruction]
    assert w.objects.shape == (len(w), len(MODELS) + 1, 6) and w.counterfactuals.shape == (len(w), 2, DEFAULT_CHUNK, 7)
    # the window's last steps run past the episode: masked, zero-padded; c = 1 never exists here
    assert w.counterfactual_mask[:, 1].sum() == 0 and w.counterfactual_mask[:, 0].mean() > 0.7
    said = counterfactual_instructions(w)
    assert {row[0] for row, m in zip(said, w.counterfactual_mask[:, 0]) if m} == {"put the spoon on the plate"}
    assert np.abs(w.counterfactuals[w.counterfactual_mask[:, 0], 0] - w.chunks[w.counterfactual_mask[:, 0]]).max() > 0.01
