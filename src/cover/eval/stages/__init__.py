"""The demo's stages in run order: adding a stage is one module with `run(cfg, state, hooks)` + one line here.

Each stage reads what earlier ones left in `DemoState` / the manifest, writes its artifacts under
`state.out / <name>` with the resolved config beside them, and records them in the manifest.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState
from cover.eval.progress import Hooks
from cover.eval.stages import closed_loop, compute, data, offline, policies, report, scaling, tower, verifier


@dataclass(frozen=True)
class Stage:
    name: str  # manifest key, `--from-stage` value and timing label
    run: Callable[[DemoConfig, DemoState, Hooks], None]
    always: bool = False  # rerun on --resume even when finished (the report reflects every later change)
    # run as `job(cfg, state)` (a `policies.Job`, or None) in the processes of stage `beside`, when that stage runs
    # in the same call; this stage then records what the job left (`DemoState.beside_done`)
    beside: str = ""
    job: Callable[[DemoConfig, DemoState], Any] | None = None


STAGES: tuple[Stage, ...] = (
    Stage("data", data.run),
    Stage("policies", policies.run),
    Stage("tower", tower.run, beside="policies", job=tower.job),
    Stage("verifier", verifier.run),
    Stage("offline", offline.run),
    Stage("scaling", scaling.run),
    Stage("closed_loop", closed_loop.run),
    Stage("compute", compute.run),
    Stage("report", report.run, always=True),
)


def stage_names() -> list[str]:
    return [s.name for s in STAGES]
