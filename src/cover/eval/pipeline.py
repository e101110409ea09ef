"""The demo pipeline (`cover demo`): the stages of `cover.eval.stages.STAGES` in order, data -> two base
policies -> pretrained image tower -> verifier ensemble -> offline metrics -> scaling analysis -> closed-loop table -> compute table ->
markdown report.

Every stage writes into its own folder under `out` with the resolved config beside it, and records its
outputs in `manifest.json` (`cover.eval.manifest`), which `cover eval ...` reads by default. Progress is
reported through a `Hooks` object so the CLI layer can draw bars; the library itself only logs.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from cover.eval.artifacts import write_config
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import (
    MANIFEST,
    DemoState,
    environment,
    environment_differences,
    save_manifest,
    state_from_manifest,
)
from cover.eval.progress import Hooks
from cover.eval.stages import STAGES

log = logging.getLogger(__name__)


def set_torch_threads(n: int) -> int:
    """Set torch's intra-op threads; 0 = every core on an idle machine, one on a loaded one.

    OpenMP workers spin while they wait, so on a machine whose cores are already busy two threads per
    process run several times slower than one (measured: 12x for policy training at load 6 on 2 cores).
    """
    import os

    import torch

    if n <= 0:
        cores = os.cpu_count() or 1
        n = 1 if os.getloadavg()[0] > 0.5 * cores else cores
    torch.set_num_threads(n)
    log.info("torch intra-op threads: %d", n)
    return n


def run_demo(cfg: DemoConfig, hooks: Hooks | None = None) -> dict[str, Any]:
    """Run every stage in order; returns the manifest (which also lands in `out/manifest.json`).

    With `cfg.resume`, stages the manifest in `out` already records are not run again (their data is reloaded).
    """
    hooks = hooks or Hooks()
    threads = set_torch_threads(cfg.torch_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = json.loads((out / MANIFEST).read_text()) if cfg.resume and (out / MANIFEST).is_file() else None
    if previous and "data" in previous:
        state = state_from_manifest(previous, out)
    else:
        previous = None
        state = DemoState(out=out, manifest={"preset": cfg.preset})
    state.manifest["preset"] = cfg.preset
    state.manifest["torch_threads"] = threads  # results are bit-identical for the same seed and thread count
    env = environment()  # ... and the same packages and CPU kernels: recorded so two runs can be compared
    changed = environment_differences(previous["environment"], env) if previous and "environment" in previous else []
    if changed:
        log.warning("resuming in another environment than the finished stages ran in: %s", "; ".join(changed))
    state.manifest["environment"] = env
    write_config(out, cfg, "demo_config.json")
    t_all = time.perf_counter()
    done = set(previous.get("timings_s", {})) if previous else set()  # stages that ran to completion
    names = [s.name for s in STAGES]
    for flag, name in (("from_stage", cfg.from_stage), ("until_stage", cfg.until_stage)):
        if name and name not in names:
            raise ValueError(f"unknown {flag} {name!r}; stages: {names}")
    if cfg.from_stage:
        done -= set(names[names.index(cfg.from_stage) :])
    last = names.index(cfg.until_stage) if cfg.until_stage else len(names) - 1
    stages = STAGES[: last + 1]
    for i, stage in enumerate(stages):
        if stage.name in done and not stage.always:
            continue
        # later stages of this call that run beside this one (`Stage.beside`): their jobs join its processes
        state.beside = {}
        for later in stages[i + 1 :]:
            if later.beside == stage.name and later.job is not None and (later.name not in done or later.always):
                job = later.job(cfg, state)
                if job is not None:
                    state.beside[later.name] = job
        t0 = time.perf_counter()
        stage.run(cfg, state, hooks)
        state.beside = {}  # a job the stage did not run (e.g. policy_workers 1) runs in its own stage instead
        state.timings[stage.name] = time.perf_counter() - t0
        state.manifest["timings_s"] = {**state.manifest.get("timings_s", {}), **state.timings}
        save_manifest(state)
    if "report" not in names[: last + 1]:
        # stopped before the report: a resumed folder's old report describes other results; do not point at it
        state.manifest.pop("report", None)
    state.manifest["wall_time_s"] = time.perf_counter() - t_all
    save_manifest(state)
    return state.manifest
