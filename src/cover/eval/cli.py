"""`cover eval offline | scaling | closed-loop | sweeps`: thin verbs over the demo's checkpoints (manifest.json)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import tyro

from cover.eval import closed_loop as cl
from cover.eval import offline as off
from cover.eval import scaling as sc
from cover.eval import sweeps as sw
from cover.eval.diagnostics import oracle_rephrase_markdown
from cover.eval.manifest import DEFAULT_OUT, load_manifest
from cover.eval.report import (
    ID_TASKS,
    OOD_TASKS,
    ROWS,
    closed_loop_markdown,
    comparisons_markdown,
    ending_comparisons_markdown,
    endings_markdown,
)
from cover.eval.stages.closed_loop import closed_loop_from_manifest
from cover.eval.stages.offline import offline_from_manifest, offline_summary
from cover.eval.stages.scaling import scaling_from_manifest
from cover.eval.stages.sweeps import sweeps_from_manifest


def _setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


@dataclass(frozen=True)
class ClosedLoopArgs:
    """Closed-loop success table (paper appendix table) over the last demo's checkpoints."""

    out: str = "artifacts/eval/closed_loop"  # results.json, episodes.jsonl, videos/, scores_over_time.png
    artifacts: str = str(DEFAULT_OUT)  # folder of the demo run whose manifest.json names the checkpoints
    instructions: str = ""  # JSON {task id: [instruction, ...]}; "" = the packaged red-team set
    rows: tuple[str, ...] = ROWS  # which table rows to run; diagnostic: oracle, rephrase_0 .. rephrase_<K-1>
    tasks: tuple[str, ...] = ()  # which tasks; none = the demo's own (its demo_config.json), else the embedded seven
    episodes: int = 10  # rollouts per (row, task, instruction, seed)
    seeds: tuple[int, ...] = (0, 1, 2)  # mean ± std over these
    num_rephrases: int = 8  # K
    num_samples: int = 5  # M
    workers: int = 2  # processes, one torch thread each
    videos_per_cell: int = 1  # videos saved per (row, task)
    max_chunks: int = 0  # cap on chunk decisions per episode; 0 = the environment's time limit
    verifier: str = ""  # a verifier folder to deploy instead of the manifest's (same policies, layouts and seeds)
    policy: str = ""  # a base-policy folder to deploy instead of the manifest's (same verifier, layouts and seeds)
    flow_steps: int = 0  # Euler steps every policy samples with (0 = each checkpoint's own; fewer = faster)
    bf16: bool = False  # every policy samples under bf16 autocast (faster at large batches; see benchmarks/policy_precision.py)
    # ManiSkill asset root for simpler/ tasks; "" = $MS_ASSET_DIR if set, else the root the demo ran with
    simpler_assets: str = ""
    # paired differences to report beside every row minus base: "A:B" = row A minus row B, e.g. base+cover_boot:base+cover
    compare: tuple[str, ...] = ()


def parse_comparisons(specs: tuple[str, ...], rows: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    """("A:B", ...) -> ((A, B), ...), each A and B a row that runs; a bad spec is an error naming it."""
    out = []
    for spec in specs:
        a, sep, b = spec.partition(":")
        if not sep or not a or not b:
            raise SystemExit(f"--compare {spec!r}: write ROW_A:ROW_B, e.g. base+cover_boot:base+cover")
        missing = [r for r in (a, b) if r not in rows]
        if missing:
            raise SystemExit(f"--compare {spec!r}: {', '.join(missing)} not among --rows {' '.join(rows)}")
        out.append((a, b))
    return tuple(out)


def _demo_config(artifacts: str | Path) -> dict:
    path = Path(artifacts) / "demo_config.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def demo_tasks(artifacts: str | Path) -> tuple[str, ...]:
    """The closed-loop tasks the demo in `artifacts` was run on (a SIMPLER demo's are `simpler/...`), or the
    embedded suite's seven when its demo_config.json names none."""
    tasks = _demo_config(artifacts).get("closed_loop", {}).get("tasks")
    return tuple(str(t) for t in tasks) if tasks else ID_TASKS + OOD_TASKS


def simpler_asset_root(flag: str, artifacts: str | Path, environ: Mapping[str, str]) -> str | None:
    """Where SIMPLER tasks read their assets: `--simpler-assets`, else $MS_ASSET_DIR, else the root the demo in
    `artifacts` ran with (its demo_config.json); None when none is known (ManiSkill's default then)."""
    return flag or environ.get("MS_ASSET_DIR") or _demo_config(artifacts).get("simpler_assets") or None


def closed_loop(argv: list[str]) -> None:
    args = tyro.cli(ClosedLoopArgs, args=argv)
    _setup_logging()
    cfg = cl.ClosedLoopConfig(
        rows=args.rows, tasks=args.tasks or demo_tasks(args.artifacts), episodes=args.episodes, seeds=args.seeds, workers=args.workers,
        videos_per_cell=args.videos_per_cell, max_chunks=args.max_chunks,
        comparisons=cl.ClosedLoopConfig.comparisons + parse_comparisons(args.compare, args.rows),
    )
    from tqdm import tqdm

    total = len(cfg.rows) * len(cfg.tasks) * len(cfg.seeds) * cfg.episodes
    if args.instructions:
        from cover.eval.agents import load_instruction_file

        total *= max(len(v) for v in load_instruction_file(args.instructions).values())
    manifest = load_manifest(args.artifacts)
    if any(t.startswith("simpler/") for t in cfg.tasks):
        from cover.sim.simpler.env import use_asset_root

        use_asset_root(simpler_asset_root(args.simpler_assets, args.artifacts, os.environ))  # before the workers start
    if args.verifier:
        from cover.verifier import CheckpointError, read_checkpoint_meta

        try:
            read_checkpoint_meta(args.verifier)
        except CheckpointError as e:
            raise SystemExit(f"--verifier {args.verifier}: not a verifier folder ({e}); pass the 'verifier' folder "
                             "that `cover train verifier --out DIR` writes under DIR") from None
        manifest = {**manifest, "verifier": {**manifest.get("verifier", {}), "dir": args.verifier}}
    if args.policy:
        from cover.policies.flow import FlowPolicy

        try:
            FlowPolicy.read_metadata(args.policy)
        except (FileNotFoundError, ValueError) as e:
            raise SystemExit(f"--policy {args.policy}: not a policy folder ({e}); pass the folder "
                             "`cover train policy --out DIR` writes") from None
        policies = dict(manifest.get("policies", {}))
        policies["base"] = {**policies.get("base", {}), "dir": args.policy}
        manifest = {**manifest, "policies": policies}
    with tqdm(total=total, desc="closed loop", unit="episode") as bar:
        results = closed_loop_from_manifest(
            manifest, cfg, args.out, args.instructions or None,
            args.num_rephrases, args.num_samples, progress=bar.update, flow_steps=args.flow_steps,
            bf16=args.bf16,
        )
    print(closed_loop_markdown(results))
    differences = comparisons_markdown(results)
    if differences:
        print("\npaired differences (the same layouts and seeds)\n" + differences)
    endings = endings_markdown(results)
    if endings:
        print("\nhow the episodes ended (% of each split's episodes)\n" + endings)
    ending_differences = ending_comparisons_markdown(results)
    if ending_differences:
        print("\npaired differences of those shares\n" + ending_differences)
    diagnostic = oracle_rephrase_markdown(results, cl.load_episodes(Path(args.out) / "episodes.jsonl"))
    if diagnostic:
        print("\n*diagnostic*: the base policy with each rephrase fixed\n" + diagnostic)
    print("chunk decisions per second:", json.dumps({k: round(v, 3) for k, v in results["decisions_per_second"].items()}))
    print(f"results: {Path(args.out) / 'results.json'}")


@dataclass(frozen=True)
class PairArgs:
    """Row A of one closed-loop run minus row B of another (two verifiers, two base policies, two recipes
    evaluated apart), paired over the layouts both ran, with paired bootstrap 95 % intervals."""

    a: str  # run A: a `cover eval closed-loop` (or demo closed_loop) output folder, or its episodes.jsonl
    b: str  # run B, the same
    a_row: str = "base+cover"  # the row of run A
    b_row: str = "base"  # the row of run B
    out: str = ""  # also write the comparison as JSON here


def _episodes_file(path: str, flag: str) -> Path:
    p = Path(path)
    p = p / "episodes.jsonl" if p.is_dir() else p
    if not p.is_file():
        raise SystemExit(f"--{flag} {path}: no episodes.jsonl there; pass a closed-loop output folder")
    return p


def pair(argv: list[str]) -> None:
    args = tyro.cli(PairArgs, args=argv)
    files = _episodes_file(args.a, "a"), _episodes_file(args.b, "b")
    names = f"A {args.a_row}", f"B {args.b_row}"
    try:
        result = cl.pair_runs(cl.load_episodes(files[0]), args.a_row, cl.load_episodes(files[1]), args.b_row, *names)
    except ValueError as e:
        raise SystemExit(f"cover eval pair: {e}") from None
    print(f"A = row {args.a_row} of {files[0].parent}\nB = row {args.b_row} of {files[1].parent}")
    print("paired layouts per task: " + ", ".join(f"{t} {n}" for t, n in result["shared"].items())
          + f" (unpaired: A {result['unpaired'][names[0]]}, B {result['unpaired'][names[1]]})\n")
    print(comparisons_markdown(result))
    endings = ending_comparisons_markdown(result)
    if endings:
        print("\n" + endings)
    if args.out:
        from cover.eval.artifacts import write_json_atomic

        write_json_atomic(Path(args.out), {"a": str(files[0]), "b": str(files[1]), "a_row": args.a_row,
                                           "b_row": args.b_row, **result})


@dataclass(frozen=True)
class OfflineArgs:
    """Offline verifier metrics on the demo's held-out windows."""

    artifacts: str = str(DEFAULT_OUT)  # demo run folder (manifest.json)
    out: str = "artifacts/eval/offline"  # offline.json
    max_queries: int = 1000  # held-out windows evaluated
    pool_size: int = 64  # retrieval pool
    with_policy: bool = True  # also the selected-RMSE-vs-candidates table (needs the base policy)
    seed: int = 0


def offline(argv: list[str]) -> None:
    args = tyro.cli(OfflineArgs, args=argv)
    _setup_logging()
    cfg = dataclasses.replace(off.FULL, max_queries=args.max_queries, pool_size=args.pool_size, seed=args.seed)
    result = offline_from_manifest(load_manifest(args.artifacts), cfg, args.out, args.with_policy)
    print(offline_summary(result))
    print(f"results: {Path(args.out) / 'offline.json'}")


@dataclass(frozen=True)
class ScalingArgs:
    """Test-time scaling analysis (oracle NRMSE vs k and FLOPs) with the demo's base policy."""

    artifacts: str = str(DEFAULT_OUT)  # demo run folder (manifest.json)
    out: str = "artifacts/eval/scaling"  # scaling.json + scaling.png
    num_tuples: int = 1000  # held-out (s, a*, I) tuples (paper: 1,000)
    ks: tuple[int, ...] = (1, 2, 4, 8, 16, 32)  # candidate counts
    seed: int = 0
    heldout: str = ""  # LeRobot dataset of unseen episodes to draw tuples from ("" = the demo's held-out windows)


def scaling(argv: list[str]) -> None:
    args = tyro.cli(ScalingArgs, args=argv)
    _setup_logging()
    cfg = dataclasses.replace(sc.FULL, num_tuples=args.num_tuples, ks=args.ks, seed=args.seed)
    result = scaling_from_manifest(load_manifest(args.artifacts), cfg, args.out, heldout=args.heldout or None)
    for s, (a, b) in result.fits_k.items():
        print(f"{s:>10}: e(k) = {a:.4f} * k^{b:.3f}   e(k=1) {result.errors[s][0]:.4f}  e(k={result.ks[-1]}) {result.errors[s][-1]:.4f}")
    print(f"results: {Path(args.out) / 'scaling.json'}")


@dataclass(frozen=True)
class SweepArgs:
    """Verifier scaling sweeps (paper Fig. 4) on the demo's data."""

    artifacts: str = str(DEFAULT_OUT)  # demo run folder (manifest.json)
    out: str = "artifacts/eval/sweeps"  # sweeps.json + sweeps.png
    preset: str = "quick"  # sweep sizes: quick | full
    seed: int = 0
    # overrides of the preset's values along an axis (None = the preset's)
    multiplicities: tuple[int, ...] | None = None
    model_sizes: tuple[str, ...] | None = None
    batch_sizes: tuple[int, ...] | None = None
    epochs: tuple[int, ...] | None = None
    ensemble_sizes: tuple[int, ...] | None = None
    axes: tuple[str, ...] | None = None  # run only these axes
    base_steps: int | None = None  # optimizer steps of every run off the epochs axis


def sweeps(argv: list[str]) -> None:
    args = tyro.cli(SweepArgs, args=argv)
    _setup_logging()
    if args.preset not in ("quick", "full"):
        raise SystemExit(f"--preset must be quick or full, got {args.preset!r}")
    cfg = sw.QUICK if args.preset == "quick" else sw.FULL
    # every SweepConfig field that SweepArgs exposes and the command line set
    fields = (f.name for f in dataclasses.fields(cfg))
    overrides = {n: getattr(args, n) for n in fields if getattr(args, n, None) is not None}
    cfg = dataclasses.replace(cfg, **overrides)
    result = sweeps_from_manifest(load_manifest(args.artifacts), cfg, args.out, seed=args.seed)
    for axis, vals in result.items():
        print(f"{axis:>14}: " + ", ".join(f"{v}: {100 * acc:.1f}%" for v, acc in vals))
    print(f"results: {Path(args.out) / 'sweeps.json'}")
