"""MuJoCo tabletop suite mirroring SIMPLER's Bridge tasks (paper §4.3): gymnasium envs, objects, tasks, expert.

Importing `cover.sim` chooses MuJoCo's OpenGL backend (EGL, else OSMesa, unless MUJOCO_GL is set) and
registers the gymnasium ids: `cover/<TaskId>-v0` for each evaluation task (e.g. `cover/CarrotOnPlate-v0`)
and `cover/Tabletop-v0`, which takes `task=` (an evaluation id, or "train" for the training mix).
"""

from __future__ import annotations

from cover.sim import gl  # noqa: F401  (first: MUJOCO_GL must be set before mujoco is imported)

try:
    import gymnasium as _gym
except ImportError as err:  # pragma: no cover - depends on the installed extras
    raise ImportError("cover.sim needs the simulator extra: pip install 'cover[sim]'") from err

from cover.sim.tasks import EVAL_TASKS, gym_id

ENTRY_POINT = "cover.sim.env:TabletopEnv"
MAX_EPISODE_STEPS = 50  # = EnvConfig.max_episode_steps; gymnasium's TimeLimit uses the same horizon
GENERIC_ID = "cover/Tabletop-v0"
ENV_IDS: dict[str, str] = {t.id: gym_id(t.id) for t in EVAL_TASKS}  # task id -> gymnasium id


def _register() -> None:
    registry = _gym.envs.registry
    for task_id, env_id in ENV_IDS.items():
        if env_id not in registry:
            _gym.register(env_id, entry_point=ENTRY_POINT, kwargs={"task": task_id}, max_episode_steps=MAX_EPISODE_STEPS)
    if GENERIC_ID not in registry:
        _gym.register(GENERIC_ID, entry_point=ENTRY_POINT, max_episode_steps=MAX_EPISODE_STEPS)


_register()

__all__ = ["ENV_IDS", "GENERIC_ID", "MAX_EPISODE_STEPS"]
