"""Expert rollouts on SIMPLER scenes for `cover.data.generate` (`suite="simpler"`).

The training split rolls the training scenes of `cover.sim.simpler.tasks.training_scene` (a training pair plus one
extra object at seeded random layouts, never SIMPLER's evaluation grid), `EPISODES_PER_SCENE` consecutive episodes
per scene so a worker builds each scene once; the eval split cycles through the ID and OOD tasks' own episode
configurations. Frames carry the same features as the embedded suite's (image, state, action, keypoints,
positions) and, with scene labels, its privileged labels too: the scene label of every object of the SIMPLER
catalogue (`SimplerEnv.scene_objects`) and NC = 2 counterfactual chunks, what the expert would do from the frame's
state toward another object or receiver of the scene (`counterfactual_simpler_tasks`, imagined in a shadow env by
`imagine_simpler_chunk`, so the rollout itself is untouched).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

EPISODES_PER_SCENE = 8
# seed, image size, task key ("train:<scene index>" or a simpler/... id), expert noise, scene labels
SimplerJob = tuple[int, int, str, float, bool]

_ENV: dict[tuple[str, int], Any] = {}  # the current scene's env in this process


def simpler_jobs(seed: int, image_size: int, split: str, noise: float, scene_labels: bool = False) -> Iterator[SimplerJob]:
    from cover.sim.simpler.tasks import TASKS

    i = 0
    while True:
        if split == "train":
            yield (seed * 1_000_003 + i, image_size, f"train:{(seed * 7919 + i // EPISODES_PER_SCENE)}", noise,
                   scene_labels)
        else:
            ids = list(TASKS)
            yield (i // len(ids), image_size, ids[i % len(ids)], noise, scene_labels)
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


def counterfactual_simpler_tasks(task: Any, rng: np.random.Generator) -> list[Any]:
    """The NC = 2 alternative tasks of a SIMPLER scene (SimplerTasks of the same objects, None where the scene
    offers none), as `cover.data.generate.counterfactual_tasks` gives them for the embedded suite:

    c = 0  another object of the scene a gripper could take (`SimplerEnv.movable`'s categories) onto the same
           receiver (a seeded choice);
    c = 1  the same source onto another receiver of the scene (category "receiver"), else another movable object
           (not c = 0's) onto the same receiver.
    """
    from dataclasses import replace

    from cover.sim.simpler.env import FIXED_CATEGORIES
    from cover.sim.simpler.tasks import MODELS, instruction_for

    def pick(names: list[str]) -> str | None:
        return names[int(rng.integers(len(names)))] if names else None

    def make(source: str, target: str, tag: str) -> Any:
        others = tuple(m for m in task.objects if m not in (source, target))
        return replace(task, id=f"{task.id}/{tag}", instruction=instruction_for(source, target), source=source,
                       target=target, distractors=others, stack=MODELS[target][1] == "block")

    movable = [m for m in task.distractors if MODELS[m][1] not in FIXED_CATEGORIES]
    other_source = pick(movable)
    other_receiver = pick([m for m in task.distractors if MODELS[m][1] == "receiver"])
    out = [None if other_source is None else make(other_source, task.target, f"source={other_source}")]
    if other_receiver is not None:
        out.append(make(task.source, other_receiver, f"receiver={other_receiver}"))
    else:
        second = pick([m for m in movable if m != other_source])
        out.append(None if second is None else make(second, task.target, f"source={second}"))
    return out


def counterfactual_simpler_objects(alternatives: list[Any]) -> np.ndarray:
    """(NC, 2) int64: each alternative's source and receiver as rows of the SIMPLER scene label (the order of
    `cover.sim.simpler.tasks.MODELS`), -1 where the scene offers none."""
    from cover.sim.simpler.tasks import MODELS

    rows = {m: i for i, m in enumerate(MODELS)}
    return np.array([[-1, -1] if t is None else [rows[t.source], rows[t.target]] for t in alternatives],
                    np.int64).reshape(len(alternatives), 2)


def simpler_rollout(job: SimplerJob) -> Any:
    """One SimplerExpert episode -> `cover.data.generate.Rollout`, or None when it failed."""
    from cover.data.generate import Rollout, scene_label_arrays
    from cover.sim.simpler.expert import SimplerExpert, imagine_simpler_chunk
    from cover.types import DEFAULT_CHUNK

    seed, image_size, key, noise, scene_labels = job
    env = _env(key, image_size)
    expert = SimplerExpert(noise=noise, seed=seed)
    obs, info = env.reset(seed=seed)
    # their own stream, so the expert's noise is the same with or without these labels
    alternatives = counterfactual_simpler_tasks(env.task, np.random.default_rng([seed, 2])) if scene_labels else []
    images, states, actions, keypoints, positions = [], [], [], [], []
    objects, counterfactuals = [], []
    success = False
    while True:
        if scene_labels:  # from the frame's state, before its action (imagining leaves the env untouched)
            objects.append(env.scene_objects())
            snap = env.snapshot() if any(t is not None for t in alternatives) else None
            counterfactuals.append([
                np.zeros((DEFAULT_CHUNK, 7), np.float32) if t is None
                else imagine_simpler_chunk(env, DEFAULT_CHUNK, task=t, snapshot=snap) for t in alternatives
            ])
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
    labels = (scene_label_arrays(alternatives, objects, counterfactuals, counterfactual_simpler_objects(alternatives))
              if scene_labels else {})
    return Rollout(
        np.stack(images), np.stack(states).astype(np.float32), np.stack(actions).astype(np.float32),
        np.stack(keypoints), np.stack(positions), env.task.instruction, env.task.id, **labels,
    )
