"""Expert demonstrations as a LeRobot v3.0 dataset: roll the scripted expert, keep the successes, write them.

The training split samples the training distribution (`cover.sim.tasks.sample_training_task`, through the
env's "train" task); the eval split cycles through the SIMPLER-mirroring evaluation tasks. Every frame's
task string is the template instruction, as Bridge V2 labels its data (paper §3.2).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cover.data.lerobot import (
    ACTION_KEY,
    IMAGE_KEY,
    KEYPOINTS_KEY,
    POSITIONS_KEY,
    STATE_KEY,
    LeRobotWriter,
    default_features,
)
from cover.types import CONTROL_HZ

logger = logging.getLogger(__name__)

Split = Literal["train", "eval"]


@dataclass(frozen=True)
class Rollout:
    """One successful expert episode."""

    images: np.ndarray  # (L, H, W, 3) uint8, the observation before each action
    states: np.ndarray  # (L, S) float32
    actions: np.ndarray  # (L, 7) float32
    keypoints: np.ndarray  # (L, 4) float32 target and receiver image positions (`TabletopEnv.image_keypoints`)
    positions: np.ndarray  # (L, 6) float32 the same points in the world frame (`TabletopEnv.object_positions`)
    instruction: str  # the template instruction
    task_id: str


@dataclass(frozen=True)
class GenerateSummary:
    """What `generate_dataset` wrote and how fast."""

    root: str  # dataset folder
    episodes: int  # successful episodes written
    frames: int  # frames written
    attempts: int  # expert rollouts tried (failures are dropped)
    seconds: float  # wall time, rendering and writing included
    frames_per_s: float
    episodes_per_s: float


def _eval_task_ids() -> list[str]:
    from cover.sim.tasks import EVAL_TASKS

    return [t.id for t in EVAL_TASKS]


# One env per process, built on first use (workers are spawned, so each builds its own renderer).
_ENV: dict[int, Any] = {}


def _env(image_size: int) -> Any:
    if image_size not in _ENV:
        from cover.sim.env import TRAIN, TabletopEnv

        _ENV[image_size] = TabletopEnv(TRAIN, image_size=image_size, render_mode="rgb_array")
    return _ENV[image_size]


PERTURBED_SHARE = 1 / 3  # share of moving steps whose executed Δxyz is perturbed (`perturbation` > 0)
Job = tuple[int, int, str | None, float, float]  # seed, image size, eval task id or None, noise, perturbation


def rollout(job: Job) -> Rollout | None:
    """Run the expert once: (episode seed, image size, eval task id or None, action noise, perturbation) ->
    Rollout, or None when the expert failed (the episode is then not written).

    `perturbation` > 0 is DART-style noise injection (Laskey et al., 2017): the executed Δxyz gets Gaussian
    noise of that std (m) on a random `PERTURBED_SHARE` of the moving steps, while the recorded action stays
    the expert's command at the recorded state. The data then shows states off the expert's own path — a gripper a few centimetres beside
    the object — labelled with the correction, which a cloned policy needs once its own errors take it there.
    """
    from cover.sim.expert import ScriptedExpert

    seed, image_size, task_id, noise, perturbation = job
    perturb_rng = np.random.default_rng([seed, 1])
    env = _env(image_size)
    expert = ScriptedExpert(noise=noise, seed=seed)
    options = {"task": task_id} if task_id is not None else {"task": "train"}
    obs, info = env.reset(seed=seed, options=options)
    expert.reset()
    images, states, actions, keypoints, positions = [], [], [], [], []
    success = False
    while True:
        action = np.asarray(expert.act(env), dtype=np.float32)
        images.append(obs["image"])
        states.append(np.asarray(obs["state"], dtype=np.float32))
        positions.append(env.unwrapped.object_positions())
        keypoints.append(env.unwrapped.image_keypoints(positions[-1]))
        actions.append(action)
        executed = action
        # gripper-only steps (close, open) stay exact; unperturbed steps let the expert reach its 4 mm tolerance
        if perturbation > 0 and np.any(action[:3] != 0) and perturb_rng.random() < PERTURBED_SHARE:
            executed = action.copy()
            executed[:3] += perturb_rng.normal(0.0, perturbation, 3).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(executed)
        success = bool(info.get("success", False))
        if terminated or truncated:
            break
    if not success:
        return None
    task = env.unwrapped.task
    return Rollout(
        np.stack(images),
        np.stack(states),
        np.stack(actions),
        np.stack(keypoints),
        np.stack(positions),
        task.instruction,
        task.id,
    )


def _jobs(seed: int, image_size: int, split: Split, noise: float, perturbation: float) -> Iterator[Job]:
    eval_ids = _eval_task_ids() if split == "eval" else None
    i = 0
    while True:
        task_id = eval_ids[i % len(eval_ids)] if eval_ids else None
        yield (seed * 1_000_003 + i, image_size, task_id, noise, perturbation)
        i += 1


def generate_dataset(
    out: str | Path,
    episodes: int,
    seed: int = 0,
    image_size: int = 128,
    split: Split = "train",
    workers: int = 1,
    expert_noise: float = 0.0,
    perturbation: float = 0.0,
    video: bool = False,
    overwrite: bool = False,
    max_attempts_factor: int = 10,
    progress: Callable[[int], None] | None = None,
) -> GenerateSummary:
    """Write `episodes` successful expert episodes to a LeRobot v3.0 dataset at `out`.

    `workers` > 1 rolls episodes in spawned processes (rendering dominates); the order of episodes is the
    order of their seeds either way, so the dataset does not depend on `workers`. `progress` is called with
    the number of episodes written so far.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
    from cover.sim.env import STATE_DIM

    t0 = time.perf_counter()
    features = default_features(image_size, STATE_DIM, 7, video=video, fps=CONTROL_HZ, keypoints=True)
    max_attempts = max_attempts_factor * episodes
    attempts = 0
    writer = LeRobotWriter(out, CONTROL_HZ, features, robot_type="cover_tabletop_widowx", split=split, overwrite=overwrite)
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 else None
    try:
        jobs = _jobs(seed, image_size, split, expert_noise, perturbation)
        bounded = (next(jobs) for _ in range(max_attempts))
        results = pool.imap(rollout, bounded, chunksize=1) if pool else map(rollout, bounded)
        for result in results:
            attempts += 1
            if result is None:
                continue
            for t in range(len(result.actions)):
                writer.add_frame(
                    {
                        IMAGE_KEY: result.images[t],
                        STATE_KEY: result.states[t],
                        ACTION_KEY: result.actions[t],
                        KEYPOINTS_KEY: result.keypoints[t],
                        POSITIONS_KEY: result.positions[t],
                    },
                    result.instruction,
                )
            writer.save_episode()
            if progress is not None:
                progress(writer.num_episodes)
            if writer.num_episodes >= episodes:
                break
        if writer.num_episodes < episodes:
            raise RuntimeError(
                f"the expert succeeded in only {writer.num_episodes} of {attempts} rollouts; "
                f"raise max_attempts_factor or lower expert_noise / perturbation"
            )
        frames = writer.num_frames
        root = writer.finalize()
    except BaseException:
        writer.abort()
        raise
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    seconds = time.perf_counter() - t0
    logger.info("generated %d episodes (%d frames) in %.1fs", episodes, frames, seconds)
    return GenerateSummary(str(root), episodes, frames, attempts, seconds, frames / seconds, episodes / seconds)
