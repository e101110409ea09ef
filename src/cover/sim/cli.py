"""`cover sim expert`, `cover sim render` and `cover sim simpler-assets`: thin wrappers over `evaluate_expert` /
`evaluate_simpler_expert`, `render_suite` and `layout_assets`."""

from __future__ import annotations

import json as jsonlib
from dataclasses import dataclass
from pathlib import Path

import tyro
from tqdm import tqdm


@dataclass(frozen=True)
class ExpertConfig:
    """Run the scripted expert on one task and report its success rate."""

    task: str = "carrot_on_plate"  # evaluation task id, "train" for the training mix, or a "simpler/..." task
    episodes: int = 20  # number of episodes (seeds seed .. seed + episodes - 1); SIMPLER: 0 = all its configurations
    seed: int = 0  # first episode seed (SIMPLER: first episode configuration)
    assets: str = ""  # SIMPLER tasks: the ManiSkill asset root ("" = $MS_ASSET_DIR, else ~/.maniskill)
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


@dataclass(frozen=True)
class SimplerAssetsConfig:
    """Lay out ManiSkill 3's asset tree for SIMPLER's Bridge tasks, writing reported stand-ins for missing files."""

    source: Path  # a SIMPLER checkout (ManiSkill2_real2sim) or a ManiSkill asset tree  (--from)
    out: Path  # the asset root to write (then pass it as MS_ASSET_DIR or --assets)
    json: bool = False  # print one JSON object instead of sentences


def expert(argv: list[str]) -> None:
    cfg = tyro.cli(ExpertConfig, args=argv)
    if cfg.task.startswith("simpler/"):
        return _simpler_expert(cfg)
    from cover.sim.expert import evaluate_expert

    with tqdm(total=cfg.episodes, desc=f"expert {cfg.task}", disable=cfg.json) as bar:
        stats = evaluate_expert(cfg.task, cfg.episodes, cfg.seed, cfg.noise, on_episode=lambda _: bar.update())
    _report(cfg.json, stats, {"failed_seeds": stats.failed_seeds}, "")


def _report(as_json: bool, stats, failed: dict, where: str) -> None:
    """Print an expert's success as one JSON line or one sentence; `where` names the episodes it ran."""
    if as_json:
        print(jsonlib.dumps({
            "task": stats.task, "episodes": stats.episodes, "successes": stats.successes,
            "success_rate": stats.success_rate, "mean_steps": stats.mean_steps, **failed,
        }))  # fmt: skip
    else:
        print(
            f"{stats.task}: expert success {stats.successes}/{stats.episodes} = {stats.success_rate:.1%}{where}, "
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


def _simpler_expert(cfg: ExpertConfig) -> None:
    from cover.sim.simpler.env import SimplerConfig
    from cover.sim.simpler.expert import evaluate_simpler_expert

    sim = SimplerConfig(assets=cfg.assets, render_observations=False)
    with tqdm(total=cfg.episodes or None, desc=f"expert {cfg.task}", disable=cfg.json) as bar:
        stats = evaluate_simpler_expert(cfg.task, cfg.episodes, cfg.seed, cfg.noise, sim, on_episode=lambda *_: bar.update())
    where = f" over SIMPLER episode configurations {stats.episode_ids[0]}..{stats.episode_ids[-1]}"
    _report(cfg.json, stats, {"failed_episode_ids": stats.failed}, where)


def simpler_assets(argv: list[str]) -> None:
    argv = ["--source" if a == "--from" else a for a in argv]
    cfg = tyro.cli(SimplerAssetsConfig, args=argv)
    from dataclasses import asdict

    from cover.sim.simpler.assets import layout_assets

    report = layout_assets(cfg.source, cfg.out)
    if cfg.json:
        print(jsonlib.dumps(asdict(report)))
        return
    print(f"asset root {report.root}: {report.linked} files linked, {report.kept} genuine files kept")
    for old in report.replaced:
        print(f"replaced stand-in by the genuine file: {old}")
    for s in report.stand_ins:
        print(f"STAND-IN {s.path}: {s.differs}")
    print(f"use it with MS_ASSET_DIR={report.root} or --assets {report.root}")
