"""A scripted pick-and-place expert that reads privileged state and emits 7-D Bridge actions.

Phases: approach (hover above the target's grasp point, turning the gripper across long objects), descend,
close, lift to a carry height that clears every object in the scene, carry over the receiver (aligning a
stacked block with the one below), lower to just above the support surface, open, retreat. Every action is
the clipped difference between the phase's goal pose and the current TCP pose, so the expert is closed-loop:
optional seeded Gaussian noise on the translation (data diversity; it fades within 10 cm of each goal) is
corrected on the following steps, and a grasp that misses sends it back to the approach. Typical episodes take 15-30 steps at 5 Hz.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Any

import numpy as np

from cover.sim.env import EnvConfig, EnvSnapshot, TabletopEnv, wrap_angle
from cover.sim.objects import OBJECTS
from cover.sim.success import rests_on, task_success
from cover.sim.tasks import TaskSpec

HOVER = 0.06  # height above the grasp point the approach aims at (m)
MIN_CARRY = 0.12  # lowest TCP height while carrying (m)
CLEARANCE = 0.02  # vertical gap kept above every object while carrying (m)
RELEASE_GAP = 0.012  # gap between the held object's base and the support surface at release (m)
REACHED = 0.004  # position error under which a goal counts as reached (m)
YAW_REACHED = 0.05  # yaw error under which the heading counts as reached (rad)


class Phase(IntEnum):
    APPROACH = 0
    DESCEND = 1
    CLOSE = 2
    LIFT = 3
    CARRY = 4
    LOWER = 5
    RELEASE = 6
    RETREAT = 7


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _nearest_equivalent(goal: float, current: float, period: float) -> float:
    """The yaw equal to `goal` modulo `period` that is closest to `current` (period 0: keep `current`)."""
    if period <= 0:
        return current
    return current + (wrap_angle(goal - current) + period / 2) % period - period / 2


class ScriptedExpert:
    """Privileged-state pick-and-place controller; `act(env)` returns one (7,) float32 Bridge action."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, task: TaskSpec | None = None) -> None:
        """`noise`: std (m) of Gaussian noise added to Δxyz; `seed` seeds it; `task`: pursue this task instead
        of the environment's (e.g. a distractor onto the receiver: scripted wrong behaviour, failure data)."""
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.noise = noise
        self.task = task
        self._rng = np.random.default_rng(seed)
        self.phase = Phase.APPROACH
        self._carry_z = MIN_CARRY
        self._retreat_z = 0.0

    def reset(self) -> None:
        self.phase = Phase.APPROACH

    def resume(self, env: Any) -> None:
        """Infer the phase from the env's current state, so a fresh expert takes over mid-episode.

        Holding the target: LOWER when already over the place point (aligned, at or below the carry height),
        else LIFT (carry height computed for this scene). Not holding: RETREAT when the target already rests on
        its receiver; DESCEND when the open gripper is aligned over the grasp point within the hover height;
        else APPROACH (which opens a closed gripper first). The phases the expert passes in one step (CLOSE,
        RELEASE) are never inferred.
        """
        e: TabletopEnv = env.unwrapped
        task, sc = self._task_in(e), e.scene
        pos, yaw = e.ee_pos, float(e.ee_rpy[2])
        self.phase = Phase.APPROACH
        if e.grasped == task.target:
            self._carry_z = self._carry_height(e, task)
            place = self._place_point(e, task)
            over = self._reached(np.array([*pos[:2], place[2]]), place, yaw, self._place_yaw(e, task, yaw))
            self.phase = Phase.LOWER if over and pos[2] <= self._carry_z + REACHED else Phase.LIFT
        elif e.grasped is None and e.opening >= 0.5:
            receiver, target = OBJECTS[task.receptacle], OBJECTS[task.target]
            rot = sc.object_rotation(task.receptacle)
            if rests_on(receiver, sc.object_pos(task.receptacle), rot, target, sc.object_com(task.target)):
                self.phase = Phase.RETREAT
                # the expert released about RELEASE_GAP above where the object's grasp point now rests
                self._retreat_z = min(float(sc.grasp_point(task.target)[2]) + RELEASE_GAP + 0.08, 0.28)
                return
            grasp = sc.grasp_point(task.target)
            goal_yaw = _nearest_equivalent(_yaw(sc.object_quat(task.target)), yaw, target.yaw_symmetry)
            aligned = self._reached(np.array([*pos[:2], grasp[2]]), grasp, yaw, goal_yaw)
            if aligned and pos[2] < grasp[2] + HOVER:  # at the hover height APPROACH starts the descent itself
                self.phase = Phase.DESCEND

    def act(self, env: Any) -> np.ndarray:
        e: TabletopEnv = env.unwrapped
        task, cfg = self._task_in(e), e.config
        if e.elapsed_steps == 0:  # a fresh episode: start from the top even if reset() was not called
            self.reset()
        sc = e.scene
        pos, yaw = e.ee_pos, float(e.ee_rpy[2])
        target = OBJECTS[task.target]
        goal, goal_yaw, gripper = pos.copy(), yaw, 1.0

        if self.phase in (Phase.APPROACH, Phase.DESCEND):
            if e.opening < 0.5:  # a missed grasp: open first, then start over
                self.phase = Phase.APPROACH
                return self._action(pos, pos, yaw, yaw, 1.0, cfg, noisy=False)
            grasp = sc.grasp_point(task.target)
            goal_yaw = _nearest_equivalent(_yaw(sc.object_quat(task.target)), yaw, target.yaw_symmetry)
            goal = grasp + np.array([0.0, 0.0, HOVER]) if self.phase == Phase.APPROACH else grasp
            if self.phase == Phase.APPROACH and self._reached(pos, goal, yaw, goal_yaw):
                self.phase = Phase.DESCEND
                goal = grasp
            elif self.phase == Phase.DESCEND and self._reached(pos, goal, yaw, goal_yaw):
                self.phase = Phase.CLOSE
        if self.phase == Phase.CLOSE:
            self.phase = Phase.LIFT
            self._carry_z = self._carry_height(e, task)
            return self._action(pos, pos, yaw, yaw, 0.0, cfg, noisy=False)
        if self.phase in (Phase.LIFT, Phase.CARRY, Phase.LOWER):
            gripper = 0.0
            if e.grasped != task.target:  # the grasp missed or the object slipped: try again
                self.phase = Phase.APPROACH
                return self._action(pos, pos, yaw, yaw, 1.0, cfg, noisy=False)
            place = self._place_point(e, task)
            if self.phase == Phase.LIFT:
                goal = np.array([pos[0], pos[1], self._carry_z])
                if self._reached(pos, goal, yaw, yaw):
                    self.phase = Phase.CARRY
            if self.phase == Phase.CARRY:
                goal = np.array([place[0], place[1], self._carry_z])
                goal_yaw = self._place_yaw(e, task, yaw)
                if self._reached(pos, goal, yaw, goal_yaw):
                    self.phase = Phase.LOWER
            if self.phase == Phase.LOWER:
                goal, goal_yaw = place, yaw
                if self._reached(pos, goal, yaw, goal_yaw):
                    self.phase = Phase.RELEASE
        if self.phase == Phase.RELEASE:
            self.phase = Phase.RETREAT
            self._retreat_z = min(pos[2] + 0.08, 0.28)
            return self._action(pos, pos, yaw, yaw, 1.0, cfg, noisy=False)
        if self.phase == Phase.RETREAT:
            goal, gripper = np.array([pos[0], pos[1], self._retreat_z]), 1.0
            if self._reached(pos, goal, yaw, yaw) and not task_success(task, sc, e.grasped):  # it did not stay: retry
                self.phase = Phase.APPROACH
        return self._action(pos, goal, yaw, goal_yaw, gripper, cfg, noisy=True)

    def _task_in(self, e: TabletopEnv) -> TaskSpec:
        """The task pursued, checked against the scene."""
        task = self.task or e.task
        missing = [n for n in (task.target, task.receptacle) if n not in e.task.objects]
        if missing:
            raise ValueError(f"the expert's task needs {missing}, which are not in the scene {e.task.objects}")
        return task

    # ---- goals ----
    @staticmethod
    def _reached(pos: np.ndarray, goal: np.ndarray, yaw: float, goal_yaw: float) -> bool:
        return bool(np.max(np.abs(goal - pos)) < REACHED and abs(wrap_angle(goal_yaw - yaw)) < YAW_REACHED)

    @staticmethod
    def _hang(e: TabletopEnv, task: TaskSpec) -> float:
        """How far the held object's base hangs below the TCP (m)."""
        return float(e.ee_pos[2] - e.scene.object_pos(task.target)[2])

    def _carry_height(self, e: TabletopEnv, task: TaskSpec) -> float:
        hang = OBJECTS[task.target].grasp_height
        tallest = max(OBJECTS[n].height for n in e.task.objects if n != task.target)
        return float(min(max(MIN_CARRY, tallest + hang + CLEARANCE), 0.28))

    def _place_point(self, e: TabletopEnv, task: TaskSpec) -> np.ndarray:
        receiver = OBJECTS[task.receptacle]
        base = e.scene.object_pos(task.receptacle)
        support_z = base[2] + receiver.support_height
        return np.array([base[0], base[1], support_z + self._hang(e, task) + RELEASE_GAP])

    @staticmethod
    def _place_yaw(e: TabletopEnv, task: TaskSpec, yaw: float) -> float:
        if task.relation != "stack":
            return yaw
        held = _yaw(e.scene.object_quat(task.target))
        below = _yaw(e.scene.object_quat(task.receptacle))
        return yaw + _nearest_equivalent(below, held, math.pi / 2) - held

    def _action(
        self, pos: np.ndarray, goal: np.ndarray, yaw: float, goal_yaw: float, gripper: float, cfg: EnvConfig, noisy: bool
    ) -> np.ndarray:
        a = np.zeros(7)
        a[0:3] = np.clip(goal - pos, -cfg.max_delta_pos, cfg.max_delta_pos)
        a[5] = float(np.clip(wrap_angle(goal_yaw - yaw), -cfg.max_delta_rot, cfg.max_delta_rot))
        if noisy and self.noise > 0:
            # noise fades near the goal so that it varies the path without stalling the final approach
            scale = min(1.0, float(np.linalg.norm(goal - pos)) / (2 * cfg.max_delta_pos))
            a[0:3] = np.clip(a[0:3] + self._rng.normal(0.0, self.noise * scale, 3), -cfg.max_delta_pos, cfg.max_delta_pos)
        a[6] = gripper
        return a.astype(np.float32)


# one reusable snapshot per env: allocating MjData costs more than an imagined step
_SCRATCH: weakref.WeakKeyDictionary[TabletopEnv, EnvSnapshot] = weakref.WeakKeyDictionary()


def imagine_chunk(env: Any, task: TaskSpec, steps: int) -> np.ndarray:
    """(steps, 7) float32: what a fresh noise-free expert pursuing `task` would do from the env's current state.

    The expert takes over mid-episode (`ScriptedExpert.resume` infers its phase); its first `steps` - 1 actions
    are simulated without rendering (the last one is only decided), then the env is restored exactly
    (`TabletopEnv.snapshot`), so the call leaves no trace. Privileged: counterfactual labels, diagnostic oracles.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    e: TabletopEnv = env.unwrapped
    expert = ScriptedExpert(task=task)
    expert.resume(e)
    snap = _SCRATCH[e] = e.snapshot(reuse=_SCRATCH.get(e))
    config = e.config
    e.config = replace(config, render_observations=False)
    actions = np.zeros((steps, 7), np.float32)
    try:
        for t in range(steps):
            actions[t] = expert.act(e)
            if t < steps - 1:  # the last action needs no physics after it
                e.step(actions[t])
    finally:
        e.config = config
        e.restore(snap)
    return actions


def expert_chunk(env: Any, steps: int) -> np.ndarray:
    """(steps, 7) float32: `imagine_chunk` for the env's own task (the privileged reference of the oracle row)."""
    return imagine_chunk(env, env.unwrapped.task, steps)


@dataclass
class ExpertEpisode:
    """One scripted rollout."""

    task: str
    instruction: str
    seed: int
    success: bool
    steps: int
    actions: np.ndarray  # (T, 7) float32
    states: np.ndarray  # (T + 1, 7) float32, including the final state
    images: np.ndarray | None = None  # (T + 1, H, W, 3) uint8 when frames were kept


def run_expert_episode(env: Any, expert: ScriptedExpert, seed: int, keep_frames: bool = False) -> ExpertEpisode:
    """Roll `expert` in `env` from `reset(seed=seed)` until success, termination or truncation."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    actions, states, images = [], [obs["state"]], [obs["image"]] if keep_frames else []
    success, done = bool(info["success"]), False
    while not done:
        a = expert.act(env)
        obs, _, terminated, truncated, info = env.step(a)
        actions.append(a)
        states.append(obs["state"])
        if keep_frames:
            images.append(obs["image"])
        success = success or bool(info["success"])
        done = terminated or truncated
    return ExpertEpisode(
        task=info["task"],
        instruction=info["instruction"],
        seed=seed,
        success=success,
        steps=len(actions),
        actions=np.asarray(actions, np.float32).reshape(-1, 7),
        states=np.asarray(states, np.float32),
        images=np.asarray(images, np.uint8) if keep_frames else None,
    )


@dataclass
class ExpertStats:
    """Success of the scripted expert over a batch of episodes."""

    task: str
    episodes: int
    successes: int
    mean_steps: float
    seeds: list[int] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / max(1, self.episodes)


def evaluate_expert(
    task: str = "carrot_on_plate",
    episodes: int = 20,
    seed: int = 0,
    noise: float = 0.0,
    config: EnvConfig | None = None,
    on_episode: Callable[[ExpertEpisode], None] | None = None,
) -> ExpertStats:
    """Expert success on `task` (an evaluation id or "train") over seeds seed .. seed + episodes - 1."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = TabletopEnv(task=task, config=config or EnvConfig(render_observations=False))
    expert = ScriptedExpert(noise=noise, seed=seed)
    seeds, failed, steps = [], [], []
    try:
        for s in range(seed, seed + episodes):
            ep = run_expert_episode(env, expert, s)
            seeds.append(s)
            steps.append(ep.steps)
            if not ep.success:
                failed.append(s)
            if on_episode is not None:
                on_episode(ep)
    finally:
        env.close()
    return ExpertStats(task, episodes, episodes - len(failed), float(np.mean(steps)), seeds, failed)
