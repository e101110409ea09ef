"""`cover sim expert` and `cover sim render`: thin wrappers over `evaluate_expert` and `render_suite`."""

from __future__ import annotations

import json as jsonlib
from dataclasses import dataclass
from pathlib import Path

import tyro
from tqdm import tqdm


@dataclass(frozen=True)
class ExpertConfig:
    """Run the scripted expert on one task and report its success rate."""

    task: str = "carrot_on_plate"  # evaluation task id, or "train" for the training mix
    episodes: int = 20  # number of episodes (seeds seed .. seed + episodes - 1)
    seed: int = 0  # first episode seed
    noise: float = 0.0  # std (m) of the Gaussian noise on the expert's Δxyz
    json: bool = False  # print one JSON object instead of a sentence


@dataclass(frozen=True)
class RenderConfig:
    """Render one expert rollout video per evaluation task and the task-suite grid picture."""

    out: Path = Path("outputs/sim_media")  # output folder (mp4 per task + the grid PNG)
    seed: int = 0  # layout seed of every rollout
    image_size: int = 256  # rendered frame side (pixels)
    fps: float = 5.0  # video frame rate (the 5 Hz control rate plays in real time)
    grid_name: str = "task_suite.png"  # file name of the grid picture inside `out`


def expert(argv: list[str]) -> None:
    cfg = tyro.cli(ExpertConfig, args=argv)
    from cover.sim.expert import evaluate_expert

    with tqdm(total=cfg.episodes, desc=f"expert {cfg.task}", disable=cfg.json) as bar:
        stats = evaluate_expert(cfg.task, cfg.episodes, cfg.seed, cfg.noise, on_episode=lambda _: bar.update())
    if cfg.json:
        print(
            jsonlib.dumps(
                {
                    "task": stats.task,
                    "episodes": stats.episodes,
                    "successes": stats.successes,
                    "success_rate": stats.success_rate,
                    "mean_steps": stats.mean_steps,
                    "failed_seeds": stats.failed_seeds,
                }
            )
        )
    else:
        print(
            f"{stats.task}: expert success {stats.successes}/{stats.episodes} = {stats.success_rate:.1%}, "
            f"mean {stats.mean_steps:.1f} steps"
        )


def render(argv: list[str]) -> None:
    cfg = tyro.cli(RenderConfig, args=argv)
    from cover.sim.showcase import render_suite
    from cover.sim.tasks import EVAL_TASKS

    with tqdm(total=len(EVAL_TASKS) + 1, desc="render") as bar:
        media = render_suite(cfg.out, cfg.seed, cfg.image_size, cfg.fps, cfg.grid_name, on_task=lambda *_: bar.update())
    for task, path in media.videos.items():
        print(f"{task}: {path} (success={media.success[task]})")
    print(f"grid: {media.grid}")
    if media.strip is not None:
        print(f"rollout strip: {media.strip}")
