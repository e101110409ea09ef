"""SIMPLER's Bridge (WidowX) tasks through ManiSkill 3 (paper §4.3), behind the `cover.sim` environment contract.

`tasks` names them (`simpler/carrot_on_plate`, ...), `assets` lays out ManiSkill's asset tree from a SIMPLER
checkout with reported stand-ins, `scenes` adds SIMPLER scenes with other objects (OOD, training), `env` is the
gymnasium adapter and `expert` the scripted expert. Needs the `simpler` extra (mani-skill) and a Vulkan driver;
mani_skill is imported only when an environment is built.
"""

from cover.sim.simpler.tasks import (
    ID_TASK_IDS,
    OOD_TASK_IDS,
    TASKS,
    SimplerTask,
    get_simpler_task,
    is_simpler,
)

__all__ = ["ID_TASK_IDS", "OOD_TASK_IDS", "TASKS", "SimplerTask", "get_simpler_task", "is_simpler"]
