"""`cover demo --preset quick|full`: the CLI layer over `cover.eval.pipeline.run_demo`, with progress bars on a
terminal and periodic progress lines otherwise."""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TextIO

import tyro

from cover.eval.demo_config import FULL, PRESETS, VISITED_RECIPE, DemoConfig
from cover.eval.pipeline import run_demo
from cover.eval.progress import Hooks
from cover.eval.visited import VisitedConfig


@dataclass(frozen=True)
class DemoArgs:
    """Options of `cover demo`."""

    # quick: a few minutes; full: about an hour on 2 CPU cores; smoke: CI; simpler: the full budgets on SIMPLER's
    # tasks (ManiSkill 3, hours on 2 cores; needs --simpler-assets or $MS_ASSET_DIR); simpler_smoke: its CI run
    preset: Literal["quick", "full", "smoke", "simpler", "simpler_smoke"] = "quick"
    out: str = ""  # artifacts folder; "" = the preset's (artifacts/demo)
    data_source: Literal["", "sim", "synthetic"] = ""  # "" = the preset's ("simpler" comes with its presets)
    simpler_assets: str = ""  # ManiSkill asset root for the simpler presets (`cover sim simpler-assets`); "" = $MS_ASSET_DIR
    seed: int = -1  # -1 = the preset's
    torch_threads: int = -1  # torch threads per process (-1 = the preset's, 1; 0 = by the machine's load)
    closed_loop_episodes: int = 0  # rollouts per (row, task, seed) in the closed loop; 0 = the preset's
    # the verifier also trains at the base policy's own states in this many training-mix rollouts, their
    # candidates ranked among themselves (DemoConfig.verifier_visited, negatives.rank_true False; docs/results.md);
    # on the full preset this also switches its verifier to VISITED_RECIPE (no mirrored pairs: visited windows
    # do not record the counterfactuals' tasks). -1 = the preset's, 0 = expert windows only
    visited_rollouts: int = -1
    # DAgger rounds for both policies (DemoConfig.policy_dagger_rounds: a driver base policy runs a share of the
    # chunks of new training-mix episodes, the scripted expert labels every frame); -1 = the preset's, 0 = none
    dagger_rounds: int = -1
    # the verifier also trains on those rounds' windows (DemoConfig.verifier_dagger); neither this nor
    # --no-verifier-dagger = the preset's
    verifier_dagger: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    # the verifier trains on the expert demos' windows only, even where the preset adds the DAgger rounds'
    no_verifier_dagger: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    # hard pairs for the words: the share of the verifier's extra scenes given a distractor of the target's
    # category (DemoConfig.verifier_extra_confusers; -1 = the preset's), and counterfactual c = 0's rule in the
    # training-mix data ("category": toward such a distractor; "" = the preset's)
    verifier_extra_confusers: float = -1.0
    counterfactual_pick: Literal["", "random", "category"] = ""
    # weight of the verifier's grounding loss (DemoConfig.verifier_grounding: the words' attention on the objects
    # they name, from the scene labels); -1 = the preset's
    verifier_grounding: float = -1.0
    resume: bool = False  # skip stages already recorded in the output folder's manifest
    from_stage: str = ""  # with --resume: rerun from this stage on (data, policies, verifier, offline, ...)
    until: str = ""  # stop after this stage (e.g. tower: data, policies and the tower for an ablation); no report
    # simpler presets: record SIMPLER's scene labels (object positions, counterfactual expert chunks) and pretrain
    # the image tower on them (the full preset's tower at 128 px); the verifier's negatives stay the preset's
    simpler_scene_labels: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False


class _RichHooks(Hooks):
    """A rich progress bar per stage, plus one line per finished stage."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console()
        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=self.console
        )
        self.progress.start()

    def stage(self, name: str, total: int | None = None) -> Callable[[int], None]:
        task = self.progress.add_task(name, total=total)
        return lambda n=1: self.progress.advance(task, n)

    def done(self, name: str, summary: str) -> None:
        self.console.log(f"[bold]{name}[/bold]: {summary}")

    def close(self) -> None:
        self.progress.stop()

    def print(self, text: str) -> None:
        self.console.print(text)


class _LineHooks(Hooks):
    """Plain progress lines for a log or a pipe (`make demo | tee demo.log`, CI): one when a stage starts, one
    every `every_s` seconds while it advances (done / total, rate, time left), and one when it finishes."""

    def __init__(self, stream: TextIO | None = None, every_s: float = 30.0) -> None:
        self.stream = stream or sys.stdout
        self.every_s = every_s
        self.t0 = time.perf_counter()

    def _line(self, text: str) -> None:
        elapsed = time.perf_counter() - self.t0
        self.stream.write(f"[{int(elapsed // 60):3d}:{int(elapsed % 60):02d}] {text}\n")
        self.stream.flush()

    def stage(self, name: str, total: int | None = None) -> Callable[[int], None]:
        self._line(f"{name}: started" + (f" ({total} to do)" if total else ""))
        start = last = time.perf_counter()
        done = 0

        def advance(n: int = 1) -> None:
            nonlocal done, last
            done += n
            now = time.perf_counter()
            if now - last < self.every_s and not (total and done >= total):
                return
            last = now
            rate = done / max(now - start, 1e-9)
            left = f", about {(total - done) / rate:.0f} s left" if total and rate > 0 and done < total else ""
            of = f"/{total}" if total else ""
            self._line(f"{name}: {done}{of} in {now - start:.0f} s ({rate:.2f}/s{left})")

        return advance

    def done(self, name: str, summary: str) -> None:
        self._line(f"{name} done: {summary}")

    def close(self) -> None:
        pass

    def print(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()


def config_from_args(args: DemoArgs) -> DemoConfig:
    """The preset `args.preset` with the command line's changes applied."""
    cfg = PRESETS[args.preset]
    changes: dict[str, Any] = {}
    if args.out:
        changes["out"] = args.out
    if args.data_source:
        changes["data_source"] = args.data_source
    if args.simpler_assets:
        changes["simpler_assets"] = args.simpler_assets
    if args.closed_loop_episodes < 0:
        raise SystemExit(f"--closed-loop-episodes must be >= 0 (0 = the preset's), got {args.closed_loop_episodes}")
    if args.closed_loop_episodes:
        changes["closed_loop"] = dataclasses.replace(cfg.closed_loop, episodes=args.closed_loop_episodes)
    if args.visited_rollouts < -1:
        raise SystemExit(f"--visited-rollouts must be >= 0 (or -1 = the preset's), got {args.visited_rollouts}")
    if args.visited_rollouts == 0:
        changes["verifier_visited"] = None
    elif args.visited_rollouts > 0:
        base = cfg.verifier_visited or VisitedConfig()
        changes["verifier_visited"] = dataclasses.replace(base, episodes=args.visited_rollouts)
        if cfg.negatives.mirror:  # visited windows carry no counterfactual tasks: the recipe measured with them
            changes.update(VISITED_RECIPE)
        else:
            changes["negatives"] = dataclasses.replace(cfg.negatives, rank_true=False)
        changes["verifier_grounding"] = 0.0  # visited windows carry no scene labels either
    if args.dagger_rounds < -1:
        raise SystemExit(f"--dagger-rounds must be >= 0 (or -1 = the preset's), got {args.dagger_rounds}")
    if args.dagger_rounds >= 0:
        changes["policy_dagger_rounds"] = args.dagger_rounds
    if args.verifier_dagger and args.no_verifier_dagger:
        raise SystemExit("--verifier-dagger and --no-verifier-dagger contradict each other: give one of them")
    if args.verifier_dagger or args.no_verifier_dagger:
        changes["verifier_dagger"] = args.verifier_dagger
    elif args.dagger_rounds == 0:  # no rounds: no DAgger windows for the verifier either
        changes["verifier_dagger"] = False
    if args.simpler_scene_labels:
        if cfg.data_source != "simpler":
            raise SystemExit(f"--simpler-scene-labels needs a simpler preset; {args.preset} records the embedded "
                             "suite's scene labels already")
        changes.update(simpler_scene_labels=True, tower_preset=FULL.tower_preset,
                       verifier_image_size=FULL.verifier_image_size)
    if args.verifier_extra_confusers >= 0:
        changes["verifier_extra_confusers"] = args.verifier_extra_confusers
    if args.counterfactual_pick:
        changes["counterfactual_pick"] = args.counterfactual_pick
    if args.verifier_grounding >= 0:
        changes["verifier_grounding"] = args.verifier_grounding
    if args.seed >= 0:
        changes["seed"] = args.seed
    if args.torch_threads >= 0:
        changes["torch_threads"] = args.torch_threads
    try:
        return dataclasses.replace(cfg, resume=args.resume, from_stage=args.from_stage, until_stage=args.until, **changes)
    except ValueError as err:  # a preset that cannot take the change (e.g. visited states on SIMPLER)
        raise SystemExit(f"cover demo --preset {args.preset}: {err}") from err


def main(argv: list[str]) -> None:
    args = tyro.cli(DemoArgs, args=argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = config_from_args(args)
    # bars on a terminal; on a pipe or a log (where bars only appear when they close) periodic lines
    hooks: _RichHooks | _LineHooks = _RichHooks() if sys.stdout.isatty() else _LineHooks()
    t0 = time.perf_counter()
    try:
        manifest = run_demo(cfg, hooks)
    finally:
        hooks.close()
    wall = time.perf_counter() - t0
    report = manifest.get("report", "(no report written)")
    hooks.print(f"report: {report}")
    hooks.print(f"total wall time: {wall:.1f} s ({wall / 60:.1f} min)")
