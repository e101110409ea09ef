"""Random, non-overlapping placement of a task's objects on the table (one layout per episode seed)."""

from __future__ import annotations

import math

import numpy as np

from cover.sim.objects import OBJECTS
from cover.sim.tasks import TaskSpec

PLACE_X = (-0.23, 0.23)  # range of body centres on the table (m), inside the camera's view and the reach
PLACE_Y = (-0.17, 0.17)
CLEARANCE = 0.015  # free gap kept between the bounding circles of any two items (m)


class LayoutError(RuntimeError):
    """The task's objects do not fit on the table without overlap."""


def sample_layout(task: TaskSpec, rng: np.random.Generator, tries: int = 100) -> dict[str, tuple[float, float, float]]:
    """{name: (x, y, yaw)} for every object of `task`; receivers are axis-aligned (yaw 0), objects get a random yaw.

    Big items are placed first; a layout that cannot be completed is restarted, so a fixed rng always gives the
    same result.
    """
    order = sorted(task.objects, key=lambda n: -OBJECTS[n].radius)
    for _ in range(tries):
        placed: dict[str, tuple[float, float, float]] = {}
        for name in order:
            spec = OBJECTS[name]
            r = spec.radius
            for _ in range(60):
                x = float(rng.uniform(PLACE_X[0] + 0.3 * r, PLACE_X[1] - 0.3 * r))
                y = float(rng.uniform(PLACE_Y[0] + 0.3 * r, PLACE_Y[1] - 0.3 * r))
                if all(
                    math.hypot(x - px, y - py) >= r + OBJECTS[other].radius + CLEARANCE
                    for other, (px, py, _) in placed.items()
                ):
                    yaw = 0.0 if spec.kind == "receptacle" else float(rng.uniform(-math.pi, math.pi))
                    placed[name] = (x, y, yaw)
                    break
            else:
                break
        if len(placed) == len(order):
            return {n: placed[n] for n in task.objects}
    raise LayoutError(f"could not lay out {task.objects} without overlap; use fewer or smaller distractors")
