"""A scripted expert for the SIMPLER tasks: privileged object poses in, 7-D Bridge actions through the env's controller.

Phases as in `cover.sim.expert`: approach (hover above the source, turning the fingers across its long axis),
descend, close, lift above every object in the scene, carry over the receiver, lower until the object's base is just
above the receiver's top, open, retreat. Each Δxyz is the clipped difference between the phase goal and the arm
controller's *target* (SIMPLER's controller accumulates Δ actions on its target, so steering the target, not the lagging
hand, neither overshoots nor winds up); a phase ends when the hand itself is there. A descent onto a flat object (the
spoon) can stop with the fingertips on the table while the target runs on below: the close then brings the target back
to the hand and, while the fingers stay jammed open, raises the hand a few millimetres per step, so the lift starts
only once they have shut. A grasp that does not hold (SIMPLER's contact-based `is_grasping` false after lifting) sends
it back to the approach.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cover.sim.env import wrap_angle
from cover.sim.expert import Phase  # the embedded expert's phases: the same pick-and-place script
from cover.sim.simpler.env import SimplerConfig, SimplerEnv
from cover.sim.simpler.tasks import SimplerTask

HOVER = 0.06  # height of the approach above the source's top (m)
CLEARANCE = 0.04  # gap kept between the held object's base and every object top while carrying (m)
RELEASE_GAP = 0.015  # gap between the held object's base and the receiver's top at release (m)
GRASP_DEPTH = 0.55  # the fingertips close this share of the source's height below its top
MIN_GRASP_Z = 0.008  # lowest hand height above the table (m): the fingertips stay off it
REACHED = 0.01  # hand position error under which a goal counts as reached (m)
YAW_REACHED = 0.08  # finger heading error under which the heading counts as reached (rad)
NEAR = 0.03  # within this distance of a goal (m) the hand, not the controller's target, is steered
CLOSE_STEPS = 3  # steps the gripper is given to close (or open) before moving on
JAMMED = 0.95  # a gripper still this open one step after the close command is jammed (fingertips on the table)
FREE_RISE = 0.004  # a jammed gripper's hand rises by this much per step (m) ...
FREE_STEPS = 6  # ... for at most this many steps past CLOSE_STEPS before the lift goes ahead anyway
LONG = {"bridge_carrot_generated_modified", "bridge_spoon_generated_modified", "eggplant"}  # grasp across x
SQUARE = {"baked_green_cube_3cm", "baked_yellow_cube_3cm"}  # any of four headings




def heading_error(goal: float, current: float, period: float) -> float:
    """The signed turn (rad) from `current` to the nearest heading equal to `goal` modulo `period`."""
    return (wrap_angle(goal - current) + period / 2) % period - period / 2


class SimplerExpert:
    """Privileged pick-and-place controller for `SimplerEnv`; `act(env)` returns one (7,) float32 Bridge action."""

    def __init__(self, noise: float = 0.0, seed: int | None = None) -> None:
        """`noise`: std (m) of Gaussian noise on Δxyz (data diversity; it fades near each goal), seeded by `seed`."""
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.noise = noise
        self._rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.APPROACH
        self._count = 0
        self._carry_z = 0.0

    def resume(self, env: Any) -> None:
        """Infer the phase from the env's current state, so a fresh expert takes over mid-episode.

        Holding the source: LOWER when the hand is over the receiver at or below the carry height, CARRY when it
        is up at the carry height, else LIFT (carry height computed for this scene and grip). Not holding it:
        RETREAT once SIMPLER counts the task done; DESCEND when the open gripper is over the source, turned to its
        grasp heading and within the hover height; else APPROACH (which opens a closed gripper). The phases the
        expert passes in a few steps (CLOSE, RELEASE) are never inferred.
        """
        e: SimplerEnv = env.unwrapped if not isinstance(env, SimplerEnv) else env
        task = e.task
        self.reset()
        hand = e.ee_pose()[0]
        src = e.to_base(e.object_pose(task.source)[0][None])[0]
        src_bottom, src_top = (z - e.base_height for z in e.object_z_range(task.source))
        if e.is_grasped(task.source):
            tgt = e.to_base(e.object_pose(task.target)[0][None])[0]
            tgt_top = e.object_top(task.target) - e.base_height
            # as computed at the grasp, when the source still stood on the table (z = 0 in the base frame)
            resting_top = max(e.obstacle_top(exclude=task.source), src_top - src_bottom)
            self._carry_z = max(resting_top, tgt_top) + CLEARANCE + (hand[2] - src_bottom)
            if _near(hand[:2], tgt[:2], REACHED) and hand[2] <= self._carry_z + REACHED:
                self.phase = Phase.LOWER
            elif hand[2] >= self._carry_z - 2 * REACHED:
                self.phase = Phase.CARRY
            else:
                self.phase = Phase.LIFT
        elif e.success:
            self.phase = Phase.RETREAT
        elif e.gripper_opening() >= 0.5 and _near(hand[:2], src[:2], 2 * REACHED) and hand[2] < src_top + HOVER:
            goal_yaw, period = self._finger_goal(e, task)
            if abs(heading_error(goal_yaw, e.finger_axis_yaw(), period)) < YAW_REACHED:
                self.phase = Phase.DESCEND

    def act(self, env: Any) -> np.ndarray:
        e: SimplerEnv = env.unwrapped if not isinstance(env, SimplerEnv) else env
        task = e.task
        src = e.to_base(e.object_pose(task.source)[0][None])[0]
        src_bottom, src_top = (z - e.base_height for z in e.object_z_range(task.source))
        tgt = e.to_base(e.object_pose(task.target)[0][None])[0]
        tgt_top = e.object_top(task.target) - e.base_height
        hand = e.ee_pose()[0]
        target = e.ee_target()
        fingers = e.finger_axis_yaw()
        if self.phase <= Phase.DESCEND:
            goal_yaw, period = self._finger_goal(e, task)
            yaw_err = heading_error(goal_yaw, fingers, period)  # the hand's error decides when a phase is done
            turn = heading_error(goal_yaw, fingers + e.target_yaw_lead(), period)  # the target's is commanded
        else:
            yaw_err = turn = 0.0
        gripper, hold = 1.0, False
        grasp_z = max(src_top - GRASP_DEPTH * (src_top - src_bottom), MIN_GRASP_Z)

        if self.phase == Phase.APPROACH:
            goal = np.array([src[0], src[1], src_top + HOVER])
            if _near(hand, goal, 2 * REACHED) and abs(yaw_err) < YAW_REACHED:
                self.phase = Phase.DESCEND
        if self.phase == Phase.DESCEND:
            goal = np.array([src[0], src[1], grasp_z])
            if _near(hand, goal, REACHED) and abs(yaw_err) < YAW_REACHED:
                self.phase, self._count = Phase.CLOSE, 0
        if self.phase == Phase.CLOSE:
            # hold the hand still: bring the controller's target back to the hand, which a descent blocked by the
            # table leaves centimetres above it (the arm would press the fingertips down and jam them)
            goal, gripper, hold = hand.copy(), 0.0, True
            self._count += 1
            jammed = self._count > 1 and e.gripper_opening() > JAMMED
            if jammed and self._count <= CLOSE_STEPS + FREE_STEPS:
                goal[2] += FREE_RISE  # fingertips pressed on the table do not slide shut: rise until they close
            elif self._count > CLOSE_STEPS:
                self.phase = Phase.LIFT
                self._carry_z = max(e.obstacle_top(), tgt_top) + CLEARANCE + (hand[2] - src_bottom)
        if self.phase == Phase.LIFT:
            goal, gripper = np.array([src[0], src[1], self._carry_z]), 0.0
            if hand[2] > grasp_z + 0.03 and not e.is_grasped(task.source):
                self.phase = Phase.APPROACH  # it slipped: open and try again
                gripper = 1.0
            elif hand[2] >= self._carry_z - 2 * REACHED:
                self.phase = Phase.CARRY
        if self.phase == Phase.CARRY:
            goal, gripper = np.array([tgt[0], tgt[1], self._carry_z]), 0.0
            if _near(hand[:2], goal[:2], REACHED):
                self.phase = Phase.LOWER
        if self.phase == Phase.LOWER:
            # move the hand by as much as the held object's base is above its release height
            z = hand[2] + (tgt_top + RELEASE_GAP) - src_bottom
            goal, gripper = np.array([tgt[0], tgt[1], z]), 0.0
            if src_bottom <= tgt_top + RELEASE_GAP + 0.005 or _near(hand, goal, REACHED):
                self.phase, self._count = Phase.RELEASE, 0
        if self.phase == Phase.RELEASE:
            goal, gripper = target.copy(), 1.0
            self._count += 1
            if self._count > CLOSE_STEPS:
                self.phase = Phase.RETREAT
        if self.phase == Phase.RETREAT:
            goal = np.array([hand[0], hand[1], max(hand[2], tgt_top + HOVER)])

        return self._action(e, goal, target, turn, gripper, steer_target=hold)

    @staticmethod
    def _finger_goal(e: SimplerEnv, task: SimplerTask) -> tuple[float, float]:
        """(finger-axis heading goal, period): across a long object's x axis, along a cube's faces."""
        if task.source in LONG:
            return e.yaw_in_base(task.source) + math.pi / 2, math.pi
        if task.source in SQUARE:
            return e.yaw_in_base(task.source), math.pi / 2
        return e.finger_axis_yaw() + e.target_yaw_lead(), math.pi  # round: keep the heading

    def _action(self, e: SimplerEnv, goal: np.ndarray, target: np.ndarray, turn: float, gripper: float,
                steer_target: bool = False) -> np.ndarray:
        cfg = e.config
        a = np.zeros(7)
        hand = e.ee_pose()[0]
        # far from the goal steer the target (the hand lags it); near it steer the hand, whose PD tracking leaves a
        # steady offset of up to a few cm from the target (gravity, joint limits)
        near = np.linalg.norm(goal - hand) < NEAR and not steer_target
        error = goal - hand if near else goal - target
        a[0:3] = np.clip(error, -cfg.max_delta_pos, cfg.max_delta_pos)
        a[5] = np.clip(turn, -cfg.max_delta_rot, cfg.max_delta_rot)
        if self.noise > 0 and self.phase in (Phase.APPROACH, Phase.CARRY):
            scale = min(1.0, float(np.linalg.norm(goal - target)) / (2 * cfg.max_delta_pos))
            a[0:3] = np.clip(a[0:3] + self._rng.normal(0.0, self.noise * scale, 3), -cfg.max_delta_pos, cfg.max_delta_pos)
        a[6] = gripper
        return a.astype(np.float32)


def imagine_simpler_chunk(
    env: Any, steps: int, task: SimplerTask | None = None, snapshot: dict[str, Any] | None = None
) -> np.ndarray:
    """(steps, 7) float32: what a fresh noise-free expert would do from the env's current state.

    The SIMPLER counterpart of `cover.sim.expert.imagine_chunk` (the privileged reference of the diagnostic
    oracle row). The look-ahead runs in a *shadow* env of the same task (one per process and task, built on first
    use, never rendered) that is given the env's state (`SimplerEnv.snapshot` / `restore`): the expert takes over
    there mid-episode (`SimplerExpert.resume`), its first `steps` - 1 actions are simulated
    (`SimplerEnv.step_unobserved`; the last one is only decided). The env itself is only read, so the rollout is
    bit for bit the one it would be without the call; restoring the env in place would not be, since PhysX keeps
    contact warm-start state that a state dict does not carry.

    `task`: another task of the same scene (`counterfactual_simpler_tasks`: another source or receiver among the
    scene's objects) — the expert's chunk from this state toward it: a counterfactual chunk, the same-scene
    negative of `NegativesConfig.counterfactual`; the real task's success does not count for it. `snapshot`: the
    env's `snapshot()` when the caller already took one (several counterfactuals of one frame share it).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    e: SimplerEnv = env.unwrapped if not isinstance(env, SimplerEnv) else env
    if task is not None and set(task.objects) != set(e.task.objects):
        raise ValueError(f"a counterfactual task must use the scene's own objects {sorted(e.task.objects)}, "
                         f"got {task.id!r} with {sorted(task.objects)}")
    shadow = _shadow(e)
    shadow.restore(e.snapshot() if snapshot is None else snapshot)
    real = shadow.task
    try:
        if task is not None:
            shadow.task, shadow._success = task, False
        expert = SimplerExpert()
        expert.resume(shadow)
        actions = np.zeros((steps, 7), np.float32)
        for t in range(steps):
            actions[t] = expert.act(shadow)
            if t < steps - 1:
                shadow.step_unobserved(actions[t])
    finally:
        shadow.task = real
    return actions


_SHADOWS: dict[tuple[str, SimplerConfig], SimplerEnv] = {}  # at most one: the last task's


def _shadow(env: SimplerEnv) -> SimplerEnv:
    """The process's look-ahead env for `env`'s task and config, built and reset on first use; the previous task's
    is closed (the closed loop runs a worker's jobs task by task, so memory stays flat)."""
    from dataclasses import replace

    cfg = replace(env.config, render_observations=False)
    key = (env.task.id, cfg)
    if key not in _SHADOWS:
        for old in _SHADOWS.values():
            old.close()
        _SHADOWS.clear()
        shadow = SimplerEnv(env.task, cfg)
        shadow.reset(seed=0)
        _SHADOWS[key] = shadow
    return _SHADOWS[key]


def _near(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b))) <= tol


@dataclass
class SimplerExpertStats:
    """Success of the scripted expert over SIMPLER episode configurations."""

    task: str
    episodes: int
    successes: int
    mean_steps: float
    episode_ids: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)  # episode configurations that failed

    @property
    def success_rate(self) -> float:
        return self.successes / max(1, self.episodes)


def run_simpler_episode(env: SimplerEnv, expert: SimplerExpert, episode_id: int) -> tuple[bool, int]:
    """One scripted rollout of SIMPLER episode configuration `episode_id`: (success, steps)."""
    env.reset(seed=episode_id, options={"episode_id": episode_id})
    expert.reset()
    steps, success, done = 0, False, False
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act(env))
        steps += 1
        success = success or bool(info["success"])
        done = terminated or truncated
    return success, steps


def evaluate_simpler_expert(
    task: str,
    episodes: int = 0,
    start: int = 0,
    noise: float = 0.0,
    config: SimplerConfig | None = None,
    on_episode: Callable[[bool, int], None] | None = None,
) -> SimplerExpertStats:
    """Expert success on episode configurations start .. start + episodes - 1 (episodes 0: all of the task's)."""
    env = SimplerEnv(task, config or SimplerConfig(render_observations=False))
    try:
        n = episodes or env.num_configs
        expert = SimplerExpert(noise=noise, seed=start)
        ids, failed, steps = [], [], []
        for k in range(start, start + n):
            ok, t = run_simpler_episode(env, expert, k)
            ids.append(k)
            steps.append(t)
            if not ok:
                failed.append(k)
            if on_episode is not None:
                on_episode(ok, t)
    finally:
        env.close()
    return SimplerExpertStats(env.task.id, n, n - len(failed), float(np.mean(steps)), ids, failed)
