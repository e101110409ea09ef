"""Object catalogue, evaluation tasks and the training distribution of the tabletop suite."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cover.sim.objects import MOVABLE, OBJECTS, RECEPTACLES, get_object
from cover.sim.tasks import (
    EVAL_TASKS,
    OOD_COMBINATIONS,
    TRAIN_COMBINATIONS,
    TaskSpec,
    get_task,
    gym_id,
    sample_training_task,
)

PAPER_INSTRUCTIONS = {  # paper appendix, "Detailed description of language instructions": original instructions
    "carrot_on_plate": "put carrot on plate",
    "eggplant_in_basket": "put eggplant into yellow basket",
    "spoon_on_towel": "put the spoon on the towel",
    "stack_green_on_yellow": "stack the green block on the yellow block",
    "redbull_on_plate": "put redbull can on plate",
    "zucchini_on_towel": "put the zucchini on the towel",
    "tennis_in_basket": "put tennis ball into yellow basket",
}


def test_eval_tasks_are_the_paper_suite_in_order():
    assert [t.id for t in EVAL_TASKS] == list(PAPER_INSTRUCTIONS)
    assert [t.ood for t in EVAL_TASKS] == [False] * 4 + [True] * 3
    for t in EVAL_TASKS:
        assert t.instruction == PAPER_INSTRUCTIONS[t.id]


def test_ood_scenes_hold_the_appendix_distractors():
    assert "coke_can" in get_task("redbull_on_plate").distractors
    assert "carrot" in get_task("zucchini_on_towel").distractors
    assert {"pingpong_ball", "orange"} <= set(get_task("tennis_in_basket").distractors)
    for t in EVAL_TASKS:
        if not t.ood:
            assert t.distractors == ()


def test_catalogue_metadata_matches_what_is_drawn():
    required = [
        "carrot", "eggplant", "spoon", "green_block", "yellow_block", "redbull_can", "coke_can", "zucchini",
        "tennis_ball", "pingpong_ball", "orange", "plate", "towel", "yellow_basket",
    ]
    for name in required:
        assert name in OBJECTS
    assert len(MOVABLE) >= 20 and len(RECEPTACLES) >= 6
    rb, coke = OBJECTS["redbull_can"], OBJECTS["coke_can"]
    assert (rb.noun, rb.color, rb.shape, rb.category) == ("Red Bull can", "blue", "cylinder", "drink can")
    assert "energy drink" in rb.attributes and coke.color == "red"
    # the dominant colour word agrees with the largest primitive's rgba
    body = max(rb.parts, key=lambda p: p.size[0] * p.size[1])
    assert body.rgba[2] > body.rgba[0] + 0.3  # blue
    body = max(coke.parts, key=lambda p: p.size[0] * p.size[1])
    assert body.rgba[0] > body.rgba[2] + 0.3  # red
    assert OBJECTS["carrot"].parts[0].geom == "capsule" and OBJECTS["tennis_ball"].parts[0].geom == "sphere"
    assert OBJECTS["yellow_basket"].kind == "receptacle" and OBJECTS["yellow_basket"].relation == "in"
    assert "green handle" in OBJECTS["spoon"].attributes
    with pytest.raises(dataclasses.FrozenInstanceError):
        rb.color = "red"  # type: ignore[misc]
    with pytest.raises(KeyError, match="known objects"):
        get_object("unicorn")


def test_ood_combinations_never_appear_in_training():
    expected = {("redbull_can", "plate"), ("zucchini", "towel"), ("tennis_ball", "yellow_basket")}
    assert set(OOD_COMBINATIONS) == expected
    assert not OOD_COMBINATIONS & set(TRAIN_COMBINATIONS)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(3000):
        t = sample_training_task(rng)
        assert (t.target, t.receptacle) not in OOD_COMBINATIONS
        seen.add((t.target, t.receptacle))
    assert len(seen) > 0.8 * len(TRAIN_COMBINATIONS)  # the sampler covers the combinations


def test_training_distribution_is_bridge_like_and_needs_language():
    assert len(TRAIN_COMBINATIONS) >= 100
    for t in EVAL_TASKS:  # the ID combinations are part of training
        if not t.ood:
            assert (t.target, t.receptacle) in TRAIN_COMBINATIONS
    rng = np.random.default_rng(1)
    with_second_receiver = 0
    for _ in range(300):
        t = sample_training_task(rng)
        objects = [d for d in t.distractors if OBJECTS[d].kind == "object"]
        assert 1 <= len(objects) <= 3
        with_second_receiver += any(OBJECTS[d].kind == "receptacle" for d in t.distractors)
        assert t.instruction.startswith(("put ", "stack the ")) and OBJECTS[t.target].phrase in t.instruction
        assert t.relation == OBJECTS[t.receptacle].relation
    assert 0.3 < with_second_receiver / 300 < 0.7
    a = sample_training_task(np.random.default_rng(7))
    b = sample_training_task(np.random.default_rng(7))
    assert a == b


def test_task_spec_rejects_inconsistent_tasks():
    with pytest.raises(ValueError, match="receives objects"):
        TaskSpec("x", "carrot", "yellow_basket", "on")
    with pytest.raises(ValueError, match="not a graspable object"):
        TaskSpec("x", "plate", "towel", "on")
    with pytest.raises(KeyError, match="unknown object"):
        TaskSpec("x", "carrot", "plate", "on", distractors=("dragon",))
    with pytest.raises(KeyError, match="evaluation tasks"):
        get_task("carrot_in_space")


def test_gym_ids_are_registered_on_import():
    import gymnasium as gym

    import cover.sim

    assert gym_id("carrot_on_plate") == "cover/CarrotOnPlate-v0"
    assert gym_id("stack_green_on_yellow") == "cover/StackGreenOnYellow-v0"
    for t in EVAL_TASKS:
        assert cover.sim.ENV_IDS[t.id] in gym.envs.registry
    assert "cover/Tabletop-v0" in gym.envs.registry
    env = gym.make("cover/Tabletop-v0", task="tennis_in_basket", render_observations=False)
    try:
        _, info = env.reset(seed=0)
        assert info["task"] == "tennis_in_basket" and info["instruction"] == PAPER_INSTRUCTIONS["tennis_in_basket"]
        assert env.spec is not None and env.spec.max_episode_steps == 50
    finally:
        env.close()


def test_training_sampler_without_confusers_draws_what_it_always_drew():
    """Recorded from the sampler before `confuser_share` existed: the same tasks and the same generator state."""
    from cover.sim.tasks import sample_training_task

    rng = np.random.default_rng(123)
    got = [(t.target, t.receptacle, t.distractors) for t in (sample_training_task(rng) for _ in range(4))]
    assert got == [
        ("spoon", "plate", ("eggplant", "sponge", "blue_block", "red_plate")),
        ("potato", "red_plate", ("pingpong_ball", "lemon", "tennis_ball")),
        ("strawberry", "bowl", ("orange", "green_plate")),
        ("apple", "bowl", ("banana", "tennis_ball", "yellow_block")),
    ]
    assert int(rng.integers(1000)) == 739


def test_confuser_share_puts_a_same_category_distractor_in_that_share_of_scenes():
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import MOVABLE, confusers, sample_training_task

    def share(p: float) -> float:
        rng, hits, eligible = np.random.default_rng(7), 0, 0
        for _ in range(3000):
            t = sample_training_task(rng, confuser_share=p)
            if confusers(t.target, [n for n in MOVABLE if n not in (t.target, t.receptacle)]):
                eligible += 1
                hits += any(OBJECTS[d].category == OBJECTS[t.target].category for d in t.distractors if d != t.target)
        return hits / eligible

    plain, half, every = share(0.0), share(0.5), share(1.0)
    assert every == 1.0
    assert plain < 0.35, plain  # by chance only (1-3 distractors of 20 objects)
    # half the eligible scenes get one on purpose, and the others still by chance
    assert abs(half - (0.5 + 0.5 * plain)) < 0.04, (plain, half)
    with pytest.raises(ValueError, match="confuser_share"):
        sample_training_task(np.random.default_rng(0), confuser_share=1.5)
