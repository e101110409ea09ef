"""Success detection from physics state, on hand-placed scenes and on scripted wrong behaviour."""

from __future__ import annotations

import numpy as np
import pytest

from cover.sim.env import EnvConfig, TabletopEnv
from cover.sim.expert import Phase, ScriptedExpert
from cover.sim.objects import OBJECTS
from cover.sim.success import rests_on
from cover.sim.tasks import TaskSpec

HOLD_OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)
BLIND = EnvConfig(render_observations=False, terminate_on_success=False)


def _env(task) -> TabletopEnv:
    e = TabletopEnv(task, config=BLIND)
    e.reset(seed=0)
    return e


def _put_on(e: TabletopEnv, obj: str, receiver: str, dx: float = 0.0) -> None:
    base = e.scene.object_pos(receiver)
    e.set_object_pose(obj, base + np.array([dx, 0.0, OBJECTS[receiver].support_height + 0.002]), (1, 0, 0, 0))


def _settle(e: TabletopEnv, steps: int = 3) -> bool:
    info = {}
    for _ in range(steps):
        *_, info = e.step(HOLD_OPEN)
    return bool(info["success"])


def _free_spot(e: TabletopEnv) -> np.ndarray:
    """A table point at least 12 cm from every object of the scene."""
    for x in np.linspace(-0.22, 0.22, 12):
        for y in np.linspace(-0.16, 0.16, 10):
            p = np.array([x, y, 0.0])
            if all(np.linalg.norm(e.scene.object_pos(n)[:2] - p[:2]) > 0.12 for n in e.task.objects):
                return p
    raise AssertionError("no free spot")


def test_target_placed_on_its_receiver_succeeds():
    for task in ("carrot_on_plate", "spoon_on_towel", "eggplant_in_basket", "tennis_in_basket"):
        e = _env(task)
        assert not e.success
        _put_on(e, e.task.target, e.task.receptacle)
        assert _settle(e), task


def test_target_on_the_wrong_receptacle_fails():
    e = _env(TaskSpec("carrot_on_plate_with_towel", "carrot", "plate", "on", distractors=("towel",)))
    _put_on(e, "carrot", "towel")
    assert not _settle(e)
    _put_on(e, "carrot", "plate")
    assert _settle(e)


def test_target_dropped_on_the_table_fails():
    e = _env("carrot_on_plate")
    spot = _free_spot(e)
    e.set_object_pose("carrot", spot + np.array([0, 0, 0.05]))  # dropped from 5 cm
    assert not _settle(e, 5)
    assert e.scene.object_pos("carrot")[2] < 0.01  # it really lies on the table
    _put_on(e, "carrot", "plate", dx=0.11)  # just beyond the plate's rim: on the table, not the plate
    assert not _settle(e)


def test_distractor_on_the_receptacle_fails():
    e = _env("redbull_on_plate")
    _put_on(e, "coke_can", "plate")  # the "red" can: the classic SIMPLER mistake
    assert not _settle(e)
    e.set_object_pose("coke_can", _free_spot(e))
    _put_on(e, "redbull_can", "plate")
    assert _settle(e)


def test_stacking_needs_green_on_top_of_yellow():
    e = _env("stack_green_on_yellow")
    yellow = e.scene.object_pos("yellow_block")
    e.set_object_pose("green_block", yellow + np.array([0.0, 0.0, 0.041]))
    assert _settle(e)
    e.set_object_pose("green_block", yellow + np.array([0.06, 0.0, 0.0]))  # beside it
    assert not _settle(e)
    green = e.scene.object_pos("green_block")
    e.set_object_pose("yellow_block", green + np.array([0.0, 0.0, 0.041]))  # inverted stack
    assert not _settle(e)


def test_rests_on_geometry():
    plate, carrot = OBJECTS["plate"], OBJECTS["carrot"]
    eye, origin = np.eye(3), np.zeros(3)
    assert rests_on(plate, origin, eye, carrot, np.array([0.05, 0.0, 0.027]))
    assert not rests_on(plate, origin, eye, carrot, np.array([0.08, 0.0, 0.027]))  # outside the disc
    assert not rests_on(plate, origin, eye, carrot, np.array([0.0, 0.0, 0.12]))  # held above it
    basket = OBJECTS["yellow_basket"]
    assert rests_on(basket, origin, eye, OBJECTS["eggplant"], np.array([0.06, -0.06, 0.035]))  # square region corner


def _run_until(e: TabletopEnv, expert: ScriptedExpert, phase: Phase, limit: int = 40) -> dict:
    info = {}
    for _ in range(limit):
        *_, info = e.step(expert.act(e))
        if expert.phase == phase:
            return info
    raise AssertionError(f"expert never reached {phase}")


def test_scripted_wrong_target_is_not_a_success():
    e = _env("redbull_on_plate")
    expert = ScriptedExpert(task=TaskSpec("coke_on_plate", "coke_can", "plate", "on"))
    successes = []
    for _ in range(40):
        *_, info = e.step(expert.act(e))
        successes.append(info["success"])
    coke = OBJECTS["coke_can"]
    on_plate = rests_on(OBJECTS["plate"], e.scene.object_pos("plate"), np.eye(3), coke, e.scene.object_com("coke_can"))
    assert on_plate  # the wrong behaviour really happened ...
    assert not any(successes)  # ... and was never counted as success


def test_scripted_drop_and_held_object_are_not_successes():
    e = _env("carrot_on_plate")
    expert = ScriptedExpert()
    _run_until(e, expert, Phase.LOWER)
    info = {}
    for _ in range(10):  # lowered onto the plate, stopping where the expert would open
        a = expert.act(e)
        if a[6] == 1.0:
            break
        *_, info = e.step(a)
    assert info["grasped"] == "carrot" and not info["success"]
    carrot = OBJECTS["carrot"]
    assert rests_on(OBJECTS["plate"], e.scene.object_pos("plate"), np.eye(3), carrot, e.scene.object_com("carrot"))
    e.reset(seed=0)
    expert.reset()
    _run_until(e, expert, Phase.CARRY)
    for _ in range(2):
        _, _, _, _, info = e.step(expert.act(e))
    assert info["grasped"] == "carrot"
    assert not _settle(e, 5)  # opened mid-carry: the carrot falls on the table
    assert info["grasped"] is not None and e.grasped is None


@pytest.mark.parametrize("task", ["zucchini_on_towel", "tennis_in_basket"])
def test_distractor_of_the_same_kind_is_not_a_success(task):
    e = _env(task)
    distractor = e.task.distractors[0]  # carrot (vegetable) / ping-pong ball (ball)
    _put_on(e, distractor, e.task.receptacle)
    assert not _settle(e)
