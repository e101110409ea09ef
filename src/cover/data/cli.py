"""`cover data generate`: expert demonstrations as a LeRobot v3.0 dataset."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Literal

import tyro


@dataclass(frozen=True)
class GenerateConfig:
    """Roll the scripted expert (or a driver policy it labels) and write the episodes."""

    out: str  # dataset folder to create (must not exist unless --overwrite)
    episodes: int = 100  # successful episodes to write
    seed: int = 0  # seeds every episode's layout and task
    split: Literal["train", "eval"] = "train"  # training mix, or the evaluation tasks in turn
    image_size: int = 128  # camera H = W in pixels
    workers: int = 1  # rollout processes (2 saturates a 2-core machine)
    expert_noise: float = 0.0  # std (m) of noise on the expert's Δxyz
    perturbation: float = 0.0  # std (m) of DART noise on the executed Δxyz; the recorded action stays clean
    video: bool = False  # store the camera as mp4 (lossy) instead of PNG frames
    overwrite: bool = False  # replace an existing dataset at --out
    scene_labels: bool = True  # record every object's position and two counterfactual expert chunks per frame
    suite: Literal["tabletop", "simpler"] = "tabletop"  # the embedded MuJoCo suite, or SIMPLER scenes (needs MS_ASSET_DIR)
    driver: str | None = None  # FlowPolicy checkpoint that executes a share of the chunks (expert-labelled, DAgger)
    driver_share: float = 0.5  # with --driver: the share of chunks the driver executes
    grip_perturbation: float = 0.0  # per approach step: probability of a premature close (executed, not recorded)


def generate(argv: list[str]) -> None:
    from tqdm import tqdm

    from cover.data.generate import generate_dataset

    cfg = tyro.cli(GenerateConfig, args=argv)
    with tqdm(total=cfg.episodes, desc="episodes", unit="ep") as bar:
        summary = generate_dataset(**dataclasses.asdict(cfg), progress=lambda n: bar.update(n - bar.n))
    print(json.dumps(dataclasses.asdict(summary), indent=2))
