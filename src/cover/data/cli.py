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
    confusers: float = 0.0  # share of training scenes given a distractor of the target's category, where one exists
    counterfactual_pick: Literal["random", "category"] = "random"  # c = 0 toward such a distractor ("category")


def generate(argv: list[str]) -> None:
    from tqdm import tqdm

    from cover.data.generate import generate_dataset

    cfg = tyro.cli(GenerateConfig, args=argv)
    with tqdm(total=cfg.episodes, desc="episodes", unit="ep") as bar:
        summary = generate_dataset(**dataclasses.asdict(cfg), progress=lambda n: bar.update(n - bar.n))
    print(json.dumps(dataclasses.asdict(summary), indent=2))


@dataclass(frozen=True)
class VisitedArgs:
    """Roll a base policy on the training mix and record, at every chunk boundary, its K·M candidates and the
    scripted expert's chunk from that state (`cover.eval.visited.collect_training_visited`): training windows at
    the policy's own states for `cover train verifier --visited`."""

    out: str  # .npz file to write (temp file, then renamed)
    policy: str  # FlowPolicy checkpoint folder (the base policy CoVer will verify)
    rephrase_bank: str  # JSON {template: [rephrases]}: the training bank of the policy's data
    episodes: int = 200  # training-mix rollouts
    seed: int = 0  # layouts and candidate noise (`training_layout_seed`)
    first: int = 0  # index of the first rollout (split one collection over several runs)
    num_rephrases: int = 8  # K phrasings per decision (the template + K - 1 bank rephrases)
    num_samples: int = 5  # M samples per phrasing
    max_chunks: int = 13  # decisions per rollout at most


def visited(argv: list[str]) -> None:
    from tqdm import tqdm

    from cover.data.augment import load_rephrase_bank
    from cover.eval.visited import VisitedConfig, collect_training_visited
    from cover.policies.flow import FlowPolicy

    args = tyro.cli(VisitedArgs, args=argv)
    try:
        bank = load_rephrase_bank(args.rephrase_bank)
    except FileNotFoundError:
        raise SystemExit(
            f"no rephrase bank at {args.rephrase_bank}: pass the training bank (e.g. artifacts/demo/data/rephrase_bank.json)"
        ) from None
    except ValueError as e:
        raise SystemExit(str(e)) from None
    cfg = VisitedConfig(episodes=args.episodes, seed=args.seed, num_rephrases=args.num_rephrases,
                        num_samples=args.num_samples, max_chunks=args.max_chunks)
    wins = []
    with tqdm(total=args.episodes, desc="rollouts", unit="ep") as bar:
        def step(task: str, e: int, success: bool) -> None:
            wins.append(success)
            bar.update(1)

        states = collect_training_visited(FlowPolicy.from_pretrained(args.policy), bank, cfg, on_episode=step,
                                          first=args.first)
    states.save(args.out)
    print(json.dumps({"out": args.out, "rollouts": len(wins), "decisions": len(states),
                      "success_rate": sum(wins) / max(1, len(wins))}, indent=2))
