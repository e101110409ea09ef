"""Tasks of the suite: the 7 SIMPLER Bridge evaluation tasks and a Bridge-like training distribution.

Evaluation (paper §4.3 and appendix "Evaluation Tasks"): four in-distribution tasks with the original Bridge
instructions, and three OOD tasks whose scenes hold several plausible targets, so the instruction and not the
image alone decides what is right ("red" in "redbull" pulls towards the red Coke can; zucchini and carrot are
both vegetables; tennis ball, ping-pong ball and orange are all balls).

Training: `sample_training_task` draws an (object, receiver) combination from `TRAIN_COMBINATIONS` plus 1-3
distractor objects and sometimes a second, wrong receiver, so reading the instruction matters in training too;
`confuser_share` makes one distractor share the target's category in that share of scenes. The three OOD
(target, receiver) pairs never occur in training.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cover.sim.objects import MOVABLE, OBJECTS, RECEPTACLES, Relation, get_object


@dataclass(frozen=True)
class TaskSpec:
    """One pick-and-place task: move `target` on/into/onto `receptacle`."""

    id: str  # e.g. "carrot_on_plate"; training tasks are "train/<target>-<relation>-<receptacle>"
    target: str  # the object to move (an `OBJECTS` name of kind "object")
    receptacle: str  # where it goes: a receptacle, or a block for "stack"
    relation: Relation  # "on", "in" or "stack"; must match the receiver's `relation`
    distractors: tuple[str, ...] = ()  # other objects (or receivers) in the scene
    instruction: str = ""  # Bridge-style template instruction; "" means the receiver's template
    ood: bool = False  # an out-of-distribution evaluation task

    def __post_init__(self) -> None:
        target, receiver = get_object(self.target), get_object(self.receptacle)
        for name in self.distractors:
            get_object(name)
        if target.kind != "object":
            raise ValueError(f"task {self.id!r}: target {self.target!r} is a {target.kind}, not a graspable object")
        if receiver.relation != self.relation:
            raise ValueError(
                f"task {self.id!r}: {self.receptacle!r} receives objects {receiver.relation!r}, not {self.relation!r}"
            )
        names = self.objects
        if len(set(names)) != len(names):
            raise ValueError(f"task {self.id!r}: an object appears twice in {names}")
        if not self.instruction:
            object.__setattr__(self, "instruction", instruction_for(self.target, self.receptacle))

    @property
    def objects(self) -> tuple[str, ...]:
        """Every object in the scene: target, receiver, then distractors."""
        return (self.target, self.receptacle, *self.distractors)


def instruction_for(target: str, receiver: str) -> str:
    """The Bridge-style template instruction, e.g. ("carrot", "plate") -> "put carrot on plate"."""
    return get_object(receiver).template.format(object=get_object(target).phrase)


# paper appendix: the original instructions of the SIMPLER tasks and the OOD distractors of Interleave-VLA
EVAL_TASKS: tuple[TaskSpec, ...] = (
    TaskSpec("carrot_on_plate", "carrot", "plate", "on"),
    TaskSpec("eggplant_in_basket", "eggplant", "yellow_basket", "in"),
    TaskSpec("spoon_on_towel", "spoon", "towel", "on"),
    TaskSpec("stack_green_on_yellow", "green_block", "yellow_block", "stack"),
    TaskSpec("redbull_on_plate", "redbull_can", "plate", "on", distractors=("coke_can",), ood=True),
    TaskSpec("zucchini_on_towel", "zucchini", "towel", "on", distractors=("carrot",), ood=True),
    TaskSpec("tennis_in_basket", "tennis_ball", "yellow_basket", "in", distractors=("pingpong_ball", "orange"), ood=True),
)
TASKS: dict[str, TaskSpec] = {t.id: t for t in EVAL_TASKS}
ID_TASK_IDS: tuple[str, ...] = tuple(t.id for t in EVAL_TASKS if not t.ood)
OOD_TASK_IDS: tuple[str, ...] = tuple(t.id for t in EVAL_TASKS if t.ood)
OOD_COMBINATIONS: frozenset[tuple[str, str]] = frozenset((t.target, t.receptacle) for t in EVAL_TASKS if t.ood)


def _fits(target: str, receiver: str) -> bool:
    """Whether `target` can physically be placed on/in `receiver` in this suite."""
    t, r = OBJECTS[target], OBJECTS[receiver]
    if r.relation == "stack":
        return t.category == "block" and target != receiver
    if r.relation == "in":
        return t.radius <= r.region[0] and t.height <= 2.5 * (r.rim_height - r.support_height)
    return t.radius <= 1.25 * max(r.region)  # "on": long objects may overhang a plate a little


# Every (target, receiver) pair the training distribution uses: all physically sensible pairs but the OOD ones.
TRAIN_COMBINATIONS: tuple[tuple[str, str], ...] = tuple(
    (t, r)
    for r in RECEPTACLES + tuple(n for n in MOVABLE if OBJECTS[n].relation == "stack")
    for t in MOVABLE
    if _fits(t, r) and (t, r) not in OOD_COMBINATIONS
)


def confusers(target: str, candidates: list[str]) -> list[str]:
    """The `candidates` of `target`'s category ("drink can", "vegetable", ...): the distractors that only the
    instruction's words tell apart from the target, as in the OOD tasks (the Coke can beside the Red Bull can)."""
    return [n for n in candidates if n != target and OBJECTS[n].category == OBJECTS[target].category]


def sample_training_task(rng: np.random.Generator, max_distractors: int = 3, confuser_share: float = 0.0) -> TaskSpec:
    """A training task: a combination from `TRAIN_COMBINATIONS`, 1..max_distractors distractors, maybe a wrong receiver.

    With `confuser_share` > 0, that share of the scenes whose target has another object of its category
    (`confusers`) holds one of them as the first distractor; the other distractors are drawn as usual. At 0
    the draws are exactly those of the plain sampler (no extra random numbers are taken).
    """
    if not 0.0 <= confuser_share <= 1.0:
        raise ValueError(f"confuser_share must be in [0, 1], got {confuser_share}")
    target, receiver = TRAIN_COMBINATIONS[int(rng.integers(len(TRAIN_COMBINATIONS)))]
    relation = OBJECTS[receiver].relation
    assert relation is not None
    others = [n for n in MOVABLE if n not in (target, receiver)]
    n_distractors = int(rng.integers(1, max_distractors + 1))
    same = confusers(target, others) if confuser_share > 0 else []
    if same and rng.random() < confuser_share:
        first = same[int(rng.integers(len(same)))]
        rest = [n for n in others if n != first]
        distractors = [first, *(rest[i] for i in rng.choice(len(rest), size=n_distractors - 1, replace=False))]
    else:
        distractors = [others[i] for i in rng.choice(len(others), size=n_distractors, replace=False)]
    if rng.random() < 0.5:  # a second receiver makes the receiver word matter as well
        wrong = [n for n in RECEPTACLES if n != receiver]
        distractors.append(wrong[int(rng.integers(len(wrong)))])
    return TaskSpec(f"train/{target}-{relation}-{receiver}", target, receiver, relation, tuple(distractors))


def get_task(task: str | TaskSpec) -> TaskSpec:
    """An evaluation task by id (or a TaskSpec passed through), with an error listing the ids."""
    if isinstance(task, TaskSpec):
        return task
    try:
        return TASKS[task]
    except KeyError:
        raise KeyError(f"unknown task {task!r}; evaluation tasks: {', '.join(TASKS)} (or 'train' for the training mix)") from None


def gym_id(task: str) -> str:
    """The registered gymnasium id of an evaluation task, e.g. "carrot_on_plate" -> "cover/CarrotOnPlate-v0"."""
    get_task(task)
    return "cover/" + "".join(w.capitalize() for w in task.split("_")) + "-v0"


def is_training_combination(target: str, receiver: str) -> bool:
    return (target, receiver) in set(TRAIN_COMBINATIONS)


__all__ = [
    "EVAL_TASKS",
    "ID_TASK_IDS",
    "OOD_COMBINATIONS",
    "OOD_TASK_IDS",
    "TASKS",
    "TRAIN_COMBINATIONS",
    "TaskSpec",
    "get_task",
    "gym_id",
    "instruction_for",
    "sample_training_task",
]
