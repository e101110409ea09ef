"""Task success from physics state: the target rests on/in its receiver, released and settled.

A task succeeds when (1) the target's centre of mass lies over the receiver's accepted area (a disc for plates
and round containers, a rectangle otherwise; in the receiver's own frame, so a yawed block works for stacking),
(2) its height above the receiver's support surface is between -0.5 cm and the target's own height + 2 cm
(resting on it, not held above it and not on the table beside it), (3) neither target nor receiver is held
by the gripper, and (4) the target moves slower than `SETTLED_SPEED` (it is not still falling or rolling off).
"""

from __future__ import annotations

import math

import numpy as np

from cover.sim.objects import OBJECTS, ObjectSpec
from cover.sim.scene import Scene
from cover.sim.tasks import TaskSpec

SETTLED_SPEED = 0.1  # m/s; above this the target is still moving and the outcome is not decided
BELOW_TOLERANCE = 0.005  # m the target's centre may sit below the support surface (contact softness)
ABOVE_MARGIN = 0.02  # m above (support + target height) still counted as resting on the receiver


def rests_on(
    receiver: ObjectSpec,
    receiver_pos: np.ndarray,  # (3,) receiver body origin
    receiver_rot: np.ndarray,  # (3, 3) receiver body rotation
    target: ObjectSpec,
    target_com: np.ndarray,  # (3,) target centre of mass
) -> bool:
    """Whether a point-mass at `target_com` sits in the receiver's accepted volume (geometry only)."""
    local = receiver_rot.T @ (np.asarray(target_com) - np.asarray(receiver_pos))
    hx, hy = receiver.region
    inside = math.hypot(local[0], local[1]) <= hx if receiver.round_region else abs(local[0]) <= hx and abs(local[1]) <= hy
    lo = receiver.support_height - BELOW_TOLERANCE
    hi = receiver.support_height + target.height + ABOVE_MARGIN
    return bool(inside and lo <= local[2] <= hi)


def task_success(task: TaskSpec, scene: Scene, grasped: str | None) -> bool:
    """Success of `task` in the scene's current physics state (`grasped`: the object held, if any)."""
    if grasped in (task.target, task.receptacle):
        return False
    if scene.object_speed(task.target) > SETTLED_SPEED:
        return False
    return rests_on(
        OBJECTS[task.receptacle],
        scene.object_pos(task.receptacle),
        scene.object_rotation(task.receptacle),
        OBJECTS[task.target],
        scene.object_com(task.target),
    )
