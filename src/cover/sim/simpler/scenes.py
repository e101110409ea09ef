"""`CoverBridgeScene-v1`: a SIMPLER Bridge scene with any objects, layouts and instruction (OOD and training scenes).

It is SIMPLER's `BaseBridgeEnv` (ManiSkill 3: stage, WidowX, camera, lighting, real background overlay, success from
bounding boxes and contact) with the object list, the episode configurations and the instruction passed in, and the
model info read from several JSON files (the Bridge one, the baked-texture one, ours for extra models).
"""

from __future__ import annotations

from typing import Any

import numpy as np

SCENE_ENV = "CoverBridgeScene-v1"
GRID_CENTER = np.array([-0.16, 0.00])  # SIMPLER's flat-table grid: centre and half edge (m, world frame)
GRID_HALF_EDGE = 0.075
OBJECT_DROP = 0.005  # objects start this far above the table, then settle (m)


def grid_configs(heights: list[float]) -> np.ndarray:
    """(N, n, 3) positions: every ordered choice of n distinct corners of SIMPLER's 15 cm grid (n <= 4)."""
    from itertools import permutations

    corners = (np.array([[0, 0], [0, 1], [1, 0], [1, 1]]) * 2 - 1) * GRID_HALF_EDGE + GRID_CENTER
    n = len(heights)
    return np.array([[np.append(corners[i], z) for i, z in zip(perm, heights)] for perm in permutations(range(4), n)])


def random_configs(heights: list[float], count: int, seed: int, min_gap: float = 0.10) -> np.ndarray:
    """(count, n, 3) seeded random positions on the table in front of the robot, centres >= min_gap apart."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        xy = rng.uniform([-0.27, -0.13], [-0.05, 0.13], size=(len(heights), 2))
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(heights))
        if d.min() >= min_gap:
            out.append(np.concatenate([xy, np.asarray(heights)[:, None]], axis=1))
    return np.stack(out)


def yaw_quats(yaws: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz quaternions of rotations about z."""
    yaws = np.asarray(yaws, dtype=np.float64)
    return np.stack([np.cos(yaws / 2), np.zeros_like(yaws), np.zeros_like(yaws), np.sin(yaws / 2)], axis=-1)


def register() -> None:
    """Register `CoverBridgeScene-v1` with ManiSkill (once per process; imports mani_skill)."""
    import mani_skill.envs  # noqa: F401  (registers SIMPLER's envs)
    from mani_skill.envs.tasks.digital_twins.bridge_dataset_eval.base_env import (
        BRIDGE_DATASET_ASSET_PATH,
        BaseBridgeEnv,
    )
    from mani_skill.utils import io_utils
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    if SCENE_ENV in REGISTERED_ENVS:
        return

    class CoverBridgeScene(BaseBridgeEnv):
        """SIMPLER's flat-table Bridge scene holding `objects` (source, target, distractors...)."""

        scene_setting = "flat_table"

        def __init__(
            self,
            objects: tuple[str, ...],
            xyz_configs: np.ndarray,
            quat_configs: np.ndarray,
            instruction: str,
            model_json: tuple[str, ...],
            completely_on_target: bool = True,
            **kwargs: Any,
        ) -> None:
            import torch

            self.objects_excluded_from_greenscreening = list(objects)
            self._instruction = instruction
            self._model_json = tuple(model_json)
            self._completely_on_target = completely_on_target
            super().__init__(
                obj_names=list(objects),
                xyz_configs=torch.as_tensor(np.asarray(xyz_configs), dtype=torch.float32),
                quat_configs=torch.as_tensor(np.asarray(quat_configs), dtype=torch.float32),
                **kwargs,
            )

        def _load_scene(self, options: dict) -> None:
            db: dict[str, dict] = {}
            for name in self._model_json:
                db.update(io_utils.load_json(BRIDGE_DATASET_ASSET_PATH / "custom" / name))
            self.model_db = db
            super()._load_scene(options)

        def evaluate(self) -> dict:
            return super()._evaluate(success_require_src_completely_on_target=self._completely_on_target)

        def get_language_instruction(self, **kwargs: Any) -> list[str]:
            return [self._instruction] * self.num_envs

    register_env(SCENE_ENV, max_episode_steps=60)(CoverBridgeScene)
