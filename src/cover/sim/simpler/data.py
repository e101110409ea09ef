"""Expert rollouts on SIMPLER scenes for `cover.data.generate` (`suite="simpler"`).

The training split rolls the training scenes of `cover.sim.simpler.tasks.training_scene` (a training pair plus one
extra object at seeded random layouts, never SIMPLER's evaluation grid), `EPISODES_PER_SCENE` consecutive episodes
per scene so a worker builds each scene once; the eval split cycles through the ID and OOD tasks' own episode
configurations. Frames carry the same features as the embedded suite's (image, state, action, keypoints,
positions); the scene labels (objects, counterfactual chunks) need env snapshots and are not produced here.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

EPISODES_PER_SCENE = 8
# seed, image size, task key ("train:<scene index>" or a simpler/... id), expert noise
SimplerJob = tuple[int, int, str, float]

_ENV: dict[tuple[str, int], Any] = {}  # the current scene's env in this process


def simpler_jobs(seed: int, image_size: int, split: str, noise: float) -> Iterator[SimplerJob]:
    from cover.sim.simpler.tasks import TASKS

    i = 0
    while True:
        if split == "train":
            yield (seed * 1_000_003 + i, image_size, f"train:{(seed * 7919 + i // EPISODES_PER_SCENE)}", noise)
        else:
            ids = list(TASKS)
            yield (i // len(ids), image_size, ids[i % len(ids)], noise)
        i += 1


def _env(key: str, image_size: int) -> Any:
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.tasks import get_simpler_task, training_scene

    if (key, image_size) not in _ENV:
        for old in _ENV.values():
            old.close()
        _ENV.clear()
        task = training_scene(int(key.split(":", 1)[1])) if key.startswith("train:") else get_simpler_task(key)
        _ENV[(key, image_size)] = SimplerEnv(task, image_size=image_size)
    return _ENV[(key, image_size)]


def simpler_rollout(job: SimplerJob) -> Any:
    """One SimplerExpert episode -> `cover.data.generate.Rollout`, or None when it failed."""
    from cover.data.generate import Rollout
    from cover.sim.simpler.expert import SimplerExpert

    seed, image_size, key, noise = job
    env = _env(key, image_size)
    expert = SimplerExpert(noise=noise, seed=seed)
    obs, info = env.reset(seed=seed)
    images, states, actions, keypoints, positions = [], [], [], [], []
    success = False
    while True:
        action = expert.act(env)
        images.append(obs["image"])
        states.append(obs["state"])
        positions.append(env.object_positions())
        keypoints.append(env.image_keypoints())
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        success = bool(info["success"])
        if terminated or truncated:
            break
    if not success:
        return None
    return Rollout(
        np.stack(images), np.stack(states).astype(np.float32), np.stack(actions).astype(np.float32),
        np.stack(keypoints), np.stack(positions), env.task.instruction, env.task.id,
    )
