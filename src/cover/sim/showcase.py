"""Media of the suite: one scripted rollout video per evaluation task and a grid picture of all of them."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cover.sim.env import EnvConfig, TabletopEnv
from cover.sim.expert import ExpertEpisode, ScriptedExpert, run_expert_episode
from cover.sim.tasks import EVAL_TASKS
from cover.sim.video import image_grid, record_video, save_png

log = logging.getLogger(__name__)


@dataclass
class SuiteMedia:
    """What `render_suite` wrote."""

    videos: dict[str, Path] = field(default_factory=dict)  # task id -> mp4
    grid: Path | None = None  # the task-suite PNG
    strip: Path | None = None  # a filmstrip PNG of one rollout
    success: dict[str, bool] = field(default_factory=dict)  # task id -> did the recorded rollout succeed


def render_suite(
    out_dir: str | Path,
    seed: int = 0,
    image_size: int = 256,
    fps: float = 5.0,
    grid_name: str = "task_suite.png",
    include_training_example: bool = True,
    strip_task: str | None = "redbull_on_plate",
    strip_frames: int = 6,
    on_task: Callable[[str, ExpertEpisode], None] | None = None,
) -> SuiteMedia:
    """Record an expert rollout of every evaluation task (mp4), tile their first frames into a captioned grid,
    and lay `strip_frames` evenly spaced frames of the `strip_task` rollout side by side (rollout_strip.png)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = EnvConfig(image_size=image_size)
    media = SuiteMedia()
    tiles, captions = [], []
    tasks: list[str] = [t.id for t in EVAL_TASKS] + (["train"] if include_training_example else [])
    for task_id in tasks:
        env = TabletopEnv(task=task_id, config=config)
        try:
            ep = run_expert_episode(env, ScriptedExpert(seed=seed), seed, keep_frames=True)
        finally:
            env.close()
        assert ep.images is not None
        if task_id != "train":
            media.videos[task_id] = record_video(ep.images, out / f"{task_id}.mp4", fps=fps)
            media.success[task_id] = ep.success
        tag = "OOD" if task_id in {t.id for t in EVAL_TASKS if t.ood} else ("training mix" if task_id == "train" else "ID")
        tiles.append(ep.images[0])
        captions.append(f"{task_id if task_id != 'train' else 'train (example)'}  [{tag}]\n\"{ep.instruction}\"")
        log.info("rendered %s: success=%s in %d steps", task_id, ep.success, ep.steps)
        if task_id == strip_task:
            idx = np.linspace(0, len(ep.images) - 1, strip_frames).round().astype(int)
            labels = [f"step {i}" + (f"  \"{ep.instruction}\"" if k == 0 else "") for k, i in enumerate(idx)]
            media.strip = save_png(image_grid([ep.images[i] for i in idx], labels, columns=strip_frames), out / "rollout_strip.png")
        if on_task is not None:
            on_task(task_id, ep)
    media.grid = save_png(image_grid(tiles, captions, columns=4), out / grid_name)
    return media


def first_frames(task_ids: list[str], seed: int = 0, image_size: int = 128) -> np.ndarray:
    """(N, H, W, 3) uint8 initial observations of `task_ids` at `seed` (for quick looks and tests)."""
    frames = []
    for task_id in task_ids:
        env = TabletopEnv(task=task_id, config=EnvConfig(image_size=image_size))
        try:
            obs, _ = env.reset(seed=seed)
            frames.append(obs["image"])
        finally:
            env.close()
    return np.stack(frames)
