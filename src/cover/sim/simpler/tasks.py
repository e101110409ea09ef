"""SIMPLER's four Bridge (WidowX) tasks, OOD variants of them, and the training scenes, by `simpler/...` id.

In-distribution (paper §4.3, appendix "Evaluation Tasks"): SIMPLER's own ManiSkill 3 environments, unchanged,
with their episode configurations (object positions on a grid × orientations, chosen by `episode_id`).

OOD (in the spirit of the paper's: the scene holds a distractor that shares a word or a category with the target,
so the instruction and not the image decides what is right), built from the object models in SIMPLER's asset copy
with the carrot task's stage, camera, overlay and grid (`cover.sim.simpler.scenes.CoverBridgeScene`):

- `simpler/yellow_block_on_plate`: the yellow block onto the plate, the green block beside it (same category and
  noun: "block").
- `simpler/eggplant_on_plate`: the eggplant onto the plate, a carrot beside it (both vegetables, as the paper's
  zucchini and carrot); the eggplant's visual is the collision-mesh stand-in (`assets`).
- `simpler/spoon_on_plate_towel_distractor`: the spoon onto the plate, the towel (the ID task's receiver) beside it.
(An orange target was tried and dropped: at 7 cm it does not fit between the WidowX's fingers, 7.4 cm open.)

Training scenes (`training_scene`) hold a training pair (the ID pairs and others, never an OOD pair) plus one extra
object, at seeded random layouts off SIMPLER's grid: never an evaluation configuration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Setting = Literal["flat_table", "sink"]

BRIDGE_JSON = "info_bridge_custom_v0.json"
BAKED_JSON = "info_bridge_custom_baked_tex_v0.json"

# model id -> (noun phrase used in instructions, category) for every object a scene here may hold
MODELS: dict[str, tuple[str, str]] = {
    "bridge_carrot_generated_modified": ("carrot", "vegetable"),
    "bridge_spoon_generated_modified": ("spoon", "utensil"),
    "eggplant": ("eggplant", "vegetable"),
    "baked_green_cube_3cm": ("green block", "block"),
    "baked_yellow_cube_3cm": ("yellow block", "block"),
    "bridge_plate_objaverse_larger": ("plate", "receiver"),
    "table_cloth_generated_shorter": ("towel", "receiver"),
    "dummy_sink_target_plane": ("yellow basket", "receiver"),
    "sink": ("sink", "fixture"),
}
# models outside the Bridge info JSON: their boxes come from `assets.EXTRA_MODEL_JSON`
EXTRA_MODELS: tuple[str, ...] = ()


@dataclass(frozen=True)
class SimplerTask:
    """One SIMPLER Bridge task: move `source` on/into `target` (ManiSkill model ids)."""

    id: str  # "simpler/<name>"
    env_id: str  # ManiSkill 3 environment id
    instruction: str  # SIMPLER's instruction (ID) or the Bridge-style one (OOD)
    source: str  # model id of the object to move
    target: str  # model id of the receiver
    setting: Setting = "flat_table"  # stage and camera: the flat table or the sink
    distractors: tuple[str, ...] = ()  # other model ids in the scene
    ood: bool = False
    max_episode_steps: int = 60  # SIMPLER's horizon (the sink task: 120)
    stack: bool = False  # the receiver is a block (release just above its top)
    layouts: int = 0  # CoverBridgeScene layouts: 0 = SIMPLER's grid; n > 0 = n seeded random ones (training)
    layout_seed: int = 0  # seed of the random layouts

    @property
    def name(self) -> str:
        """The id without the `simpler/` prefix, e.g. "carrot_on_plate"."""
        return self.id.split("/", 1)[1]

    @property
    def objects(self) -> tuple[str, ...]:
        return (self.source, self.target, *self.distractors)


SCENE_ENV = "CoverBridgeScene-v1"  # registered by cover.sim.simpler.scenes

TASKS: dict[str, SimplerTask] = {
    t.id: t
    for t in (
        SimplerTask(
            "simpler/carrot_on_plate", "PutCarrotOnPlateInScene-v1", "put carrot on plate",
            "bridge_carrot_generated_modified", "bridge_plate_objaverse_larger",
        ),
        SimplerTask(
            "simpler/eggplant_in_basket", "PutEggplantInBasketScene-v1", "put eggplant into yellow basket",
            "eggplant", "dummy_sink_target_plane", setting="sink", max_episode_steps=120,
        ),
        SimplerTask(
            "simpler/spoon_on_towel", "PutSpoonOnTableClothInScene-v1", "put the spoon on the towel",
            "bridge_spoon_generated_modified", "table_cloth_generated_shorter",
        ),
        SimplerTask(
            "simpler/stack_green_on_yellow", "StackGreenCubeOnYellowCubeBakedTexInScene-v1",
            "stack the green block on the yellow block", "baked_green_cube_3cm", "baked_yellow_cube_3cm", stack=True,
        ),
        SimplerTask(
            "simpler/yellow_block_on_plate", SCENE_ENV, "put the yellow block on the plate",
            "baked_yellow_cube_3cm", "bridge_plate_objaverse_larger", distractors=("baked_green_cube_3cm",), ood=True,
        ),
        SimplerTask(
            "simpler/eggplant_on_plate", SCENE_ENV, "put the eggplant on the plate",
            "eggplant", "bridge_plate_objaverse_larger", distractors=("bridge_carrot_generated_modified",), ood=True,
        ),
        SimplerTask(
            "simpler/spoon_on_plate_towel_distractor", SCENE_ENV, "put the spoon on the plate",
            "bridge_spoon_generated_modified", "bridge_plate_objaverse_larger",
            distractors=("table_cloth_generated_shorter",), ood=True,
        ),
    )
}
ID_TASK_IDS: tuple[str, ...] = tuple(t.id for t in TASKS.values() if not t.ood)
OOD_TASK_IDS: tuple[str, ...] = tuple(t.id for t in TASKS.values() if t.ood)

# (source, receiver) pairs of the training scenes: the flat-table ID pairs and others, never an OOD pair
TRAIN_PAIRS: tuple[tuple[str, str], ...] = (
    ("bridge_carrot_generated_modified", "bridge_plate_objaverse_larger"),
    ("bridge_spoon_generated_modified", "table_cloth_generated_shorter"),
    ("baked_green_cube_3cm", "baked_yellow_cube_3cm"),
    ("bridge_carrot_generated_modified", "table_cloth_generated_shorter"),
    ("baked_green_cube_3cm", "bridge_plate_objaverse_larger"),
    ("baked_green_cube_3cm", "table_cloth_generated_shorter"),
    ("baked_yellow_cube_3cm", "table_cloth_generated_shorter"),
    ("baked_yellow_cube_3cm", "baked_green_cube_3cm"),
)
TRAIN_LAYOUTS = 64  # random layouts per training scene (x 64 start headings of the source)
TRAIN_DISTRACTORS: tuple[str, ...] = (
    "bridge_carrot_generated_modified",
    "bridge_spoon_generated_modified",
    "baked_green_cube_3cm",
    "baked_yellow_cube_3cm",
)


def is_simpler(task: str) -> bool:
    return isinstance(task, str) and task.startswith("simpler/")


def get_simpler_task(task: str | SimplerTask) -> SimplerTask:
    """A task by id (or passed through), with an error listing the ids."""
    if isinstance(task, SimplerTask):
        return task
    try:
        return TASKS[task]
    except KeyError:
        raise KeyError(f"unknown SIMPLER task {task!r}; tasks: {', '.join(TASKS)}") from None


def instruction_for(source: str, target: str) -> str:
    """The Bridge-style instruction of a pair, e.g. "put the carrot on the towel"."""
    noun, receiver = MODELS[source][0], MODELS[target][0]
    if target in ("baked_green_cube_3cm", "baked_yellow_cube_3cm"):
        return f"stack the {noun} on the {receiver}"
    return f"put the {noun} on the {receiver}"


def training_scene(index: int) -> SimplerTask:
    """Training scene `index`: a training pair (cycling) with one distractor from the other training objects."""
    source, target = TRAIN_PAIRS[index % len(TRAIN_PAIRS)]
    others = [d for d in TRAIN_DISTRACTORS if d not in (source, target)]
    distractor = others[(index // len(TRAIN_PAIRS)) % len(others)]
    stack = target in ("baked_green_cube_3cm", "baked_yellow_cube_3cm")
    name = f"train/{MODELS[source][0]}-{MODELS[target][0]}-{MODELS[distractor][0]}".replace(" ", "_")
    return SimplerTask(f"simpler/{name}", SCENE_ENV, instruction_for(source, target), source, target,
                       distractors=(distractor,), stack=stack, layouts=TRAIN_LAYOUTS, layout_seed=index)


def model_json(models: tuple[str, ...]) -> tuple[str, ...]:
    """The info JSON files (custom/...) that describe `models`."""
    files = []
    if any(m.startswith("baked_") for m in models):
        files.append(BAKED_JSON)
    if any(not m.startswith("baked_") and m not in EXTRA_MODELS for m in models):
        files.append(BRIDGE_JSON)
    if any(m in EXTRA_MODELS for m in models):
        from cover.sim.simpler.assets import EXTRA_MODEL_JSON

        files.append(EXTRA_MODEL_JSON)
    return tuple(files)


def models_needed() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(every model id a task or training scene here uses, the ones outside the Bridge info JSON)."""
    return tuple(MODELS), EXTRA_MODELS


def required_files(task: SimplerTask) -> tuple[str, ...]:
    """Asset files (relative to the asset root) that `task` reads; `assets.check_assets` names the missing ones."""
    from cover.sim.simpler.assets import BRIDGE_DIR, ROBOT_DIR, STAGES

    models = task.objects + (("sink",) if task.setting == "sink" else ())
    files = [ROBOT_DIR / "wx250s.urdf", ROBOT_DIR / "wx250s.srdf", BRIDGE_DIR / "stages" / STAGES[task.setting]]
    files.append(BRIDGE_DIR / "real_inpainting" / ("bridge_sink.png" if task.setting == "sink" else "bridge_real_eval_1.png"))
    files += [BRIDGE_DIR / "custom" / f for f in model_json(models)]
    for m in models:
        d = BRIDGE_DIR / "custom" / "models" / m
        files += [d / "collision.obj", d / "textured.*"]
    return tuple(str(f) for f in files)


def _check_training_pairs() -> None:
    ood = {(t.source, t.target) for t in TASKS.values() if t.ood}
    overlap = ood.intersection(TRAIN_PAIRS)
    if overlap:
        raise AssertionError(f"OOD pairs {sorted(overlap)} must not occur in training")


_check_training_pairs()
