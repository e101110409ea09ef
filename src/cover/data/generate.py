"""Expert demonstrations as a LeRobot v3.0 dataset: roll the scripted expert, keep the successes, write them.

The training split samples the training distribution (`cover.sim.tasks.sample_training_task`, through the
env's "train" task); the eval split cycles through the SIMPLER-mirroring evaluation tasks. Every frame's
task string is the template instruction, as Bridge V2 labels its data (paper §3.2).

Besides the camera, state and action, every frame carries privileged labels (training signals, never
observations): the target's and receiver's image and world positions, the scene label of every object
(`TabletopEnv.scene_objects`) and, with `scene_labels`, NC = 2 counterfactual chunks — what the expert would
do from the frame's state (before its action) for another task of the same scene (`counterfactual_tasks`),
imagined with `cover.sim.expert.imagine_chunk` — hard negatives showing what the right chunk is *not*.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from cover.data.lerobot import (
    ACTION_KEY,
    COUNTERFACTUAL_KEY,
    COUNTERFACTUAL_MASK_KEY,
    COUNTERFACTUAL_NAMES,
    COUNTERFACTUAL_OBJECTS_KEY,
    EXECUTED_KEY,
    EXPERT_CHUNK_KEY,
    IMAGE_KEY,
    KEYPOINTS_KEY,
    OBJECTS_KEY,
    POSITIONS_KEY,
    STATE_KEY,
    LeRobotWriter,
    default_features,
)
from cover.types import CONTROL_HZ, DEFAULT_CHUNK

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
    objects: np.ndarray | None = None  # (L, O + 1, 6) float32 `TabletopEnv.scene_objects` (with scene labels)
    counterfactuals: np.ndarray | None = None  # (L, NC, T, 7) float32 imagined chunks of `counterfactual_tasks`
    counterfactual_mask: np.ndarray | None = None  # (L, NC) bool, False where the scene offers no alternative
    counterfactual_objects: np.ndarray | None = None  # (L, NC, 2) int64 `counterfactual_objects` per frame
    executed: np.ndarray | None = None  # (L, 7) float32 driven episodes: the action that ran
    expert_chunks: np.ndarray | None = None  # (L, T, 7) float32 driven episodes: the expert's chunk from each frame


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
GRIP_FLIP_STEPS = 3  # executed steps a premature close lasts (`grip_perturbation` > 0)
# seed, image size, eval task id or None, noise, perturbation, scene labels (objects + counterfactuals),
# driver policy checkpoint or "" (none), share of chunks the driver executes, premature-close probability,
# share of training scenes with a same-category distractor, counterfactual pick rule
Job = tuple[int, int, str | None, float, float, bool, str, float, float, float, str]
_DRIVERS: dict[str, Any] = {}  # driver policy per checkpoint folder, one per process


def _driver(path: str) -> Any:
    if path not in _DRIVERS:
        from cover.policies.flow import FlowPolicy

        _DRIVERS[path] = FlowPolicy.from_pretrained(path)
    return _DRIVERS[path]


DRIVER_THREADS = 1  # torch threads of every driver call, whatever the process has (OMP_NUM_THREADS, workers)


def _one_thread_worker() -> None:
    """Data workers are one process per core: one torch thread each (ManiSkill's simulation and a driver policy
    run torch; with torch's default, one thread per core in every worker, the workers oversubscribe the cores)."""
    import torch

    torch.set_num_threads(1)


def _driver_chunk(policy: Any, obs: dict[str, Any], instruction: str, seed: int) -> np.ndarray:
    """One sampled chunk (T, 7) of the driver policy from the current observation (seeded noise), computed with
    `DRIVER_THREADS` torch threads: float rounding depends on the thread count, and a driven rollout amplifies
    it, so a fixed count is what makes the same seed give the same driven episodes on every run."""
    import torch

    from cover.threads import torch_threads

    gen = torch.Generator().manual_seed(seed)
    with torch_threads(DRIVER_THREADS):
        chunk = policy.sample_chunks(
            torch.from_numpy(np.ascontiguousarray(obs["image"]))[None],
            torch.from_numpy(np.asarray(obs["state"], dtype=np.float32))[None],
            [instruction],
            generator=gen,
        )
    return chunk[0].numpy().astype(np.float32)


CounterfactualPick = Literal["random", "category"]


def check_counterfactual_pick(rule: str) -> None:
    """Raise a ValueError naming the choices unless `rule` is a `CounterfactualPick`."""
    choices = get_args(CounterfactualPick)
    if rule not in choices:
        raise ValueError(f"counterfactual_pick must be {' or '.join(map(repr, choices))}, got {rule!r}")


def counterfactual_tasks(task: Any, rng: np.random.Generator, pick_rule: CounterfactualPick = "random") -> list[Any]:
    """The NC = 2 alternative tasks of a scene (TaskSpecs, None where the scene offers none):

    c = 0  another graspable object of the scene onto the same receiver (a seeded choice among the
           graspable distractors; with `pick_rule="category"` among those of the target's category when the
           scene holds one, `cover.sim.tasks.confusers`: the hardest pair for the words to decide);
    c = 1  the same target onto another receiver of the scene that it fits (`cover.sim.tasks._fits`), else
           another graspable distractor (not c = 0's) onto the same receiver.
    """
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import TaskSpec, _fits, confusers

    check_counterfactual_pick(pick_rule)

    def pick(names: list[str]) -> str | None:
        return names[int(rng.integers(len(names)))] if names else None

    graspable = [n for n in task.distractors if OBJECTS[n].kind == "object"]
    same = confusers(task.target, graspable) if pick_rule == "category" else []
    other_target = pick(same or graspable)
    other_receiver = pick(
        [n for n in task.distractors if OBJECTS[n].is_receiver and n != task.target and _fits(task.target, n)]
    )
    out = [None if other_target is None else TaskSpec(f"{task.id}/target={other_target}", other_target, task.receptacle, task.relation)]
    if other_receiver is not None:
        relation = OBJECTS[other_receiver].relation
        out.append(TaskSpec(f"{task.id}/receiver={other_receiver}", task.target, other_receiver, relation))
    else:
        second = pick([n for n in graspable if n != other_target])
        out.append(None if second is None else TaskSpec(f"{task.id}/target={second}", second, task.receptacle, task.relation))
    assert len(out) == len(COUNTERFACTUAL_NAMES)
    return out


def counterfactual_objects(alternatives: list[Any]) -> np.ndarray:
    """(NC, 2) int64: each alternative task's target and receiver as rows of the scene label (the object
    catalogue's order, `TabletopEnv.scene_objects`), -1 where the scene offers none. With them a counterfactual
    chunk has a known instruction (`cover.sim.tasks.instruction_for`): the pair the verifier must tell apart by
    the words alone (`cover.training.negatives.counterfactual_instructions`)."""
    from cover.sim.objects import OBJECTS

    rows = {name: i for i, name in enumerate(OBJECTS)}
    return np.array(
        [[-1, -1] if t is None else [rows[t.target], rows[t.receptacle]] for t in alternatives], np.int64
    ).reshape(len(alternatives), 2)


def scene_label_arrays(
    alternatives: list[Any], objects: list[np.ndarray], counterfactuals: list[list[np.ndarray]], rows: np.ndarray
) -> dict[str, np.ndarray]:
    """An episode's per-frame scene labels as `Rollout` fields: the scene label per frame, the NC counterfactual
    chunks per frame, their mask (False where the scene offers no alternative; one per episode) and the (NC, 2)
    catalogue `rows` of each alternative's target and receiver, repeated per frame."""
    steps = len(objects)
    mask = np.array([t is not None for t in alternatives])
    return {
        "objects": np.stack(objects),
        "counterfactuals": np.asarray(counterfactuals, np.float32),
        "counterfactual_mask": np.broadcast_to(mask, (steps, len(mask))).copy(),
        "counterfactual_objects": np.broadcast_to(rows, (steps, len(alternatives), 2)).copy(),
    }


def rollout(job: Job) -> Rollout | None:
    """Run the expert once: (episode seed, image size, eval task id or None, action noise, perturbation, scene
    labels, driver, driver share) -> Rollout, or None when the expert failed (the episode is then not written).

    `perturbation` > 0 is DART-style noise injection (Laskey et al., 2017): the executed Δxyz gets Gaussian
    noise of that std (m) on a random `PERTURBED_SHARE` of the moving steps, while the recorded action stays
    the expert's command at the recorded state. The data then shows states off the expert's own path — a gripper a few centimetres beside
    the object — labelled with the correction, which a cloned policy needs once its own errors take it there.

    `grip_perturbation` > 0 is the same idea for the gripper: on an approach step (the expert moving with the
    gripper open, nothing held) a premature close starts with that probability and is executed for
    `GRIP_FLIP_STEPS` steps, while each recorded action is the expert's from the state it was taken in
    (`ScriptedExpert.resume`: a gripper closed on nothing opens first, then approaches again). A base policy's
    commonest failure is exactly that state — closed early, next to the object, never reopened
    (docs/results.md, "Stuck closed") — which the expert's own demonstrations never show.

    A driver policy (DAgger-style relabelling, Ross et al., 2011) executes a seeded random `driver share` of
    the chunks instead of the expert, so the data visits the states that policy reaches — its own near misses;
    every frame is still labelled with the expert's action from that frame's state (`ScriptedExpert.resume`
    takes over where the driver left the scene). Driven episodes are kept whether or not they succeed: their
    labels are the expert's, not the driver's. They also record what ran at each frame and the expert's own
    T-step chunk from the frame's state (`imagine_chunk`), the verifier's window there (`driven_windows`).
    """
    from cover.sim.expert import ScriptedExpert, imagine_chunk

    (seed, image_size, task_id, noise, perturbation, scene_labels, driver_path, driver_share, grip_perturbation,
     confuser_share, pick_rule) = job
    grip_rng = np.random.default_rng([seed, 4])
    flip_left, resume_next = 0, False
    driver = _driver(driver_path) if driver_path else None
    driver_rng = np.random.default_rng([seed, 3])
    driven_chunk: np.ndarray | None = None
    perturb_rng = np.random.default_rng([seed, 1])
    env = _env(image_size)
    expert = ScriptedExpert(noise=noise, seed=seed)
    options = {"task": task_id} if task_id is not None else {"task": "train", "confusers": confuser_share}
    obs, info = env.reset(seed=seed, options=options)
    expert.reset()
    # its own stream, so the expert noise and the DART perturbation are the same with or without these labels
    alternatives = (counterfactual_tasks(env.unwrapped.task, np.random.default_rng([seed, 2]), pick_rule)  # type: ignore[arg-type]
                    if scene_labels else [])
    images, states, actions, keypoints, positions = [], [], [], [], []
    objects, counterfactuals = [], []
    ran, expert_chunks = [], []
    success = False
    step = 0
    while True:
        boundary = driver is not None and step % DEFAULT_CHUNK == 0
        if boundary:  # who executes the next chunk
            driven = driver_rng.random() < driver_share
            driven_chunk = _driver_chunk(driver, obs, env.unwrapped.task.instruction, seed * 997 + step) if driven else None
        if boundary or driven_chunk is not None or resume_next:
            # the driver (or a premature close) may have moved the scene on since the expert's last action:
            # label = the expert's action from this state
            expert.resume(env)
        resume_next = flip_left > 0
        action = np.asarray(expert.act(env), dtype=np.float32)
        images.append(obs["image"])
        states.append(np.asarray(obs["state"], dtype=np.float32))
        positions.append(env.unwrapped.object_positions())
        keypoints.append(env.unwrapped.image_keypoints(positions[-1]))
        actions.append(action)
        if scene_labels:  # from the frame's state, before its action (imagining leaves the env untouched)
            objects.append(env.unwrapped.scene_objects())
            counterfactuals.append(
                [np.zeros((DEFAULT_CHUNK, 7), np.float32) if t is None else imagine_chunk(env, t, DEFAULT_CHUNK) for t in alternatives]
            )
        if driver is not None:  # from the frame's state, before its action
            expert_chunks.append(imagine_chunk(env, env.unwrapped.task, DEFAULT_CHUNK))
        executed = action if driven_chunk is None else driven_chunk[step % DEFAULT_CHUNK]
        # gripper-only steps (close, open) stay exact; unperturbed steps let the expert reach its 4 mm tolerance
        if driven_chunk is None and perturbation > 0 and np.any(action[:3] != 0) and perturb_rng.random() < PERTURBED_SHARE:
            executed = action.copy()
            executed[:3] += perturb_rng.normal(0.0, perturbation, 3).astype(np.float32)
        if driven_chunk is None and grip_perturbation > 0:
            e = env.unwrapped
            approaching = action[6] >= 0.5 and np.any(action[:3] != 0) and e.grasped is None and e.opening >= 0.5
            if flip_left == 0 and approaching and grip_rng.random() < grip_perturbation:
                flip_left = GRIP_FLIP_STEPS
            if flip_left > 0:
                executed = executed.copy() if executed is action else executed
                executed[6] = 0.0
                flip_left -= 1
                resume_next = True
        obs, _, terminated, truncated, info = env.step(executed)
        if driver is not None:
            ran.append(np.asarray(executed, np.float32))
        step += 1
        success = bool(info.get("success", False))
        if terminated or truncated:
            break
    if not success and driver is None:
        return None
    task = env.unwrapped.task
    labels = scene_label_arrays(alternatives, objects, counterfactuals, counterfactual_objects(alternatives)) if scene_labels else {}
    if driver is not None:
        labels.update(executed=np.stack(ran), expert_chunks=np.stack(expert_chunks))
    return Rollout(
        np.stack(images),
        np.stack(states),
        np.stack(actions),
        np.stack(keypoints),
        np.stack(positions),
        task.instruction,
        task.id,
        **labels,
    )


def _jobs(
    seed: int, image_size: int, split: Split, noise: float, perturbation: float, scene_labels: bool,
    driver: str = "", driver_share: float = 0.0, grip_perturbation: float = 0.0, confuser_share: float = 0.0,
    pick_rule: CounterfactualPick = "random",
) -> Iterator[Job]:
    eval_ids = _eval_task_ids() if split == "eval" else None
    i = 0
    while True:
        task_id = eval_ids[i % len(eval_ids)] if eval_ids else None
        yield (seed * 1_000_003 + i, image_size, task_id, noise, perturbation, scene_labels, driver, driver_share,
               grip_perturbation, confuser_share, pick_rule)
        i += 1


def in_order(executor: Executor, fn: Callable[[Any], Any], jobs: Iterable[Any], window: int) -> Iterator[Any]:
    """`fn` over `jobs` on `executor`, results in job order (as `map`), with at most `window` jobs submitted and
    unfinished at a time: a consumer that stops early leaves only those to finish."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    pending: deque[Future[Any]] = deque()
    for job in jobs:
        pending.append(executor.submit(fn, job))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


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
    scene_labels: bool = True,
    suite: Literal["tabletop", "simpler"] = "tabletop",
    driver: str | Path | None = None,
    driver_share: float = 0.5,
    grip_perturbation: float = 0.0,
    confusers: float = 0.0,
    counterfactual_pick: CounterfactualPick = "random",
) -> GenerateSummary:
    """Write `episodes` successful expert episodes to a LeRobot v3.0 dataset at `out`.

    `scene_labels` adds `OBJECTS_KEY` and the counterfactual chunks (`COUNTERFACTUAL_KEY`, T = DEFAULT_CHUNK)
    with their mask; they cost two imagined chunks per frame.

    `workers` > 1 rolls episodes in spawned processes (rendering dominates); the order of episodes is the
    order of their seeds either way, so the dataset does not depend on `workers`. `progress` is called with
    the number of episodes written so far.

    `suite="simpler"` rolls SIMPLER scenes (`cover.sim.simpler.data`: training scenes or the SIMPLER tasks'
    episode configurations) instead of the embedded MuJoCo suite; no perturbation there. Its scene labels use
    SIMPLER's object catalogue (`cover.sim.simpler.tasks.MODELS`); each frame's look-ahead chunks in a shadow env
    halve the episodes/s there (0.50x on one worker, `benchmarks/dataset_generation.py --suite simpler`).

    `driver` (a FlowPolicy checkpoint folder) executes a `driver_share` of the chunks, every frame labelled by
    the expert (`rollout`); driven episodes are written whether or not they succeed.

    `confusers` is the share of training scenes given a distractor of the target's category where one exists
    (`cover.sim.tasks.sample_training_task`); `counterfactual_pick="category"` aims counterfactual c = 0 at such
    a distractor when the scene holds one (`counterfactual_tasks`). Both default to the plain recipe.
    """
    if suite == "simpler":
        if perturbation > 0 or grip_perturbation > 0:
            raise ValueError("perturbation / grip_perturbation are not supported for suite='simpler'; use expert_noise")
        if driver is not None:
            raise ValueError("a driver policy is not supported for suite='simpler'")
        if confusers > 0 or counterfactual_pick != "random":
            raise ValueError("confusers / counterfactual_pick are not supported for suite='simpler'")
    if driver is not None:
        if not Path(driver).is_dir():
            raise FileNotFoundError(f"driver policy {driver} does not exist; pass a FlowPolicy checkpoint folder")
        if not 0.0 < driver_share <= 1.0:
            raise ValueError(f"driver_share must be in (0, 1], got {driver_share}")
    if not 0.0 <= confusers <= 1.0:
        raise ValueError(f"confusers must be in [0, 1], got {confusers}")
    check_counterfactual_pick(counterfactual_pick)
    if not 0.0 <= grip_perturbation < 1.0:
        raise ValueError(f"grip_perturbation must be in [0, 1), got {grip_perturbation}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
    from cover.sim.env import STATE_DIM
    from cover.sim.objects import OBJECTS
    from cover.sim.simpler.tasks import MODELS

    t0 = time.perf_counter()
    features = default_features(
        image_size,
        STATE_DIM,
        7,
        video=video,
        fps=CONTROL_HZ,
        keypoints=True,
        object_names=[*(MODELS if suite == "simpler" else OBJECTS), "gripper"] if scene_labels else None,
        counterfactual_chunk=DEFAULT_CHUNK if scene_labels else 0,
        driven_chunk=DEFAULT_CHUNK if driver is not None else 0,
    )
    max_attempts = max_attempts_factor * episodes
    attempts = 0
    robot = "simpler_widowx250s" if suite == "simpler" else "cover_tabletop_widowx"
    writer = LeRobotWriter(out, CONTROL_HZ, features, robot_type=robot, split=split, overwrite=overwrite)
    # not multiprocessing.Pool: its terminate() kills workers that may be midway through sending an episode back,
    # and its result thread then waits forever for the rest of that message (the demo hung there)
    pool = (ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_one_thread_worker)
            if workers > 1 else None)
    try:
        if suite == "simpler":
            from cover.sim.simpler.data import simpler_jobs, simpler_rollout

            jobs, roll = simpler_jobs(seed, image_size, split, expert_noise, scene_labels), simpler_rollout
        else:
            jobs = _jobs(seed, image_size, split, expert_noise, perturbation, scene_labels,
                         str(driver) if driver is not None else "", driver_share if driver is not None else 0.0,
                         grip_perturbation, confusers, counterfactual_pick)
            roll = rollout
        bounded = (next(jobs) for _ in range(max_attempts))
        results = in_order(pool, roll, bounded, window=2 * workers) if pool else map(roll, bounded)
        for result in results:
            attempts += 1
            if result is None:
                continue
            for t in range(len(result.actions)):
                frame = {
                    IMAGE_KEY: result.images[t],
                    STATE_KEY: result.states[t],
                    ACTION_KEY: result.actions[t],
                    KEYPOINTS_KEY: result.keypoints[t],
                    POSITIONS_KEY: result.positions[t],
                }
                if (result.objects is not None and result.counterfactuals is not None
                        and result.counterfactual_objects is not None):
                    frame[OBJECTS_KEY] = result.objects[t].reshape(-1)
                    frame[COUNTERFACTUAL_KEY] = result.counterfactuals[t].reshape(-1)
                    frame[COUNTERFACTUAL_MASK_KEY] = result.counterfactual_mask[t]
                    frame[COUNTERFACTUAL_OBJECTS_KEY] = result.counterfactual_objects[t].reshape(-1)
                if result.executed is not None and result.expert_chunks is not None:
                    frame[EXECUTED_KEY] = result.executed[t]
                    frame[EXPERT_CHUNK_KEY] = result.expert_chunks[t].reshape(-1)
                writer.add_frame(frame, result.instruction)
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
        if pool is not None:  # jobs not yet started are dropped; the few in flight finish and are discarded
            pool.shutdown(wait=True, cancel_futures=True)
    seconds = time.perf_counter() - t0
    logger.info("generated %d episodes (%d frames) in %.1fs", episodes, frames, seconds)
    return GenerateSummary(str(root), episodes, frames, attempts, seconds, frames / seconds, episodes / seconds)
