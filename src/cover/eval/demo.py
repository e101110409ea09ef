"""`cover demo --preset quick|full`: the CLI layer over `cover.eval.pipeline.run_demo`, with progress bars."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import tyro

from cover.eval.demo_config import PRESETS
from cover.eval.pipeline import run_demo
from cover.eval.progress import Hooks


@dataclass(frozen=True)
class DemoArgs:
    """Options of `cover demo`."""

    preset: Literal["quick", "full", "smoke"] = "quick"  # quick: a few minutes; full: ~30 min on 2 CPU cores; smoke: CI
    out: str = ""  # artifacts folder; "" = the preset's (artifacts/demo)
    data_source: Literal["", "sim", "synthetic"] = ""  # "" = the preset's
    seed: int = -1  # -1 = the preset's
    resume: bool = False  # skip stages already recorded in the output folder's manifest
    from_stage: str = ""  # with --resume: rerun from this stage on (data, policies, verifier, offline, ...)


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


def main(argv: list[str]) -> None:
    args = tyro.cli(DemoArgs, args=argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = PRESETS[args.preset]
    changes = {}
    if args.out:
        changes["out"] = args.out
    if args.data_source:
        changes["data_source"] = args.data_source
    if args.seed >= 0:
        changes["seed"] = args.seed
    cfg = dataclasses.replace(cfg, resume=args.resume, from_stage=args.from_stage, **changes)
    hooks = _RichHooks()
    t0 = time.perf_counter()
    try:
        manifest = run_demo(cfg, hooks)
    finally:
        hooks.close()
    wall = time.perf_counter() - t0
    report = manifest.get("report", "(no report written)")
    hooks.console.print(f"report: {report}")
    hooks.console.print(f"total wall time: {wall:.1f} s ({wall / 60:.1f} min)")
