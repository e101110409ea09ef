"""The demo pipeline (`cover demo`): data -> two base policies -> verifier ensemble -> offline metrics ->
scaling analysis -> closed-loop table -> compute table -> markdown report.

Every stage writes into its own folder under `out` with the resolved config beside it, and records its
outputs in `manifest.json`, which `cover eval ...` reads by default. Progress is reported through a
`Hooks` object so the CLI layer can draw bars; the library itself only logs.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval import closed_loop as cl
from cover.eval import offline as off
from cover.eval import scaling as sc
from cover.eval import sweeps as sw
from cover.eval.artifacts import write_config, write_json_atomic
from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

log = logging.getLogger(__name__)

DEFAULT_OUT = Path("artifacts/demo")
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class DemoConfig:
    """Everything the demo runs; presets QUICK and FULL below."""

    preset: str = "quick"  # name recorded in the manifest
    out: str = str(DEFAULT_OUT)  # artifacts folder (fixed, so `cover eval` finds the last demo's checkpoints)
    data_source: str = "sim"  # "sim" (MuJoCo expert demos, LeRobot v3) or "synthetic" (cover.data.synthetic)
    episodes: int = 48  # expert demonstrations of the training mix (sim)
    perturbation: float = 0.02  # DART noise (m) on the training demos' executed Δxyz (cover.data.generate)
    heldout_episodes: int = 14  # expert demonstrations of the 7 evaluation tasks, unseen layouts (sim)
    testtime_rephrases: int = 40  # offline rephrases per held-out template for the scaling analysis
    bank_size: int = 16  # training rephrases per template (the paper's 16x)
    heldout_phrasings: int = 8  # extra rephrases per template kept out of training, for held-out evaluation
    synthetic_preset: str = "small"  # cover.data.synthetic preset when data_source = "synthetic"
    heldout_fraction: float = 0.2  # share of episodes (unseen layouts) held out from all training
    policy_preset: str = "tiny"  # cover.policies.training.TRAIN_PRESETS key
    policy_time_limit_s: float = 40.0  # wall-clock cap per policy training run
    policy_steps: int = 0  # optimizer steps; 0 = the preset's
    verifier_preset: str = "quick"  # cover.training.config.TrainConfig preset
    verifier_steps: int = 80  # optimizer steps per ensemble member
    verifier_batch_size: int = 64  # (window, rephrase) pairs per step = in-batch negatives + 1
    ensemble: int = 2  # verifier ensemble members (paper deploys 3)
    offline: off.OfflineConfig = off.QUICK  # offline metric sizes
    scaling: sc.ScalingConfig = sc.QUICK  # scaling-analysis sizes
    closed_loop: cl.ClosedLoopConfig = cl.QUICK  # closed-loop table sizes
    sweeps: sw.SweepConfig | None = None  # verifier scaling sweeps (None: skipped)
    seed: int = 0  # data, training and evaluation seed
    resume: bool = False  # skip stages the manifest in `out` records as finished
    from_stage: str = ""  # with resume: rerun this stage and every later one ("" = only unfinished ones)
    torch_threads: int = 0  # intra-op threads of this process; 0 = all cores if the machine is idle, else 1

    def __post_init__(self) -> None:
        if self.data_source not in ("sim", "synthetic"):
            raise ValueError(f"data_source must be 'sim' or 'synthetic', got {self.data_source!r}")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.ensemble < 1:
            raise ValueError(f"ensemble must be >= 1, got {self.ensemble}")


QUICK = DemoConfig()
FULL = DemoConfig(
    preset="full",
    episodes=360,
    heldout_episodes=42,
    policy_preset="default",
    policy_time_limit_s=300.0,
    verifier_preset="demo",  # small head: the tiny one memorises the simulator data (benchmarks/verifier_accuracy.py)
    verifier_steps=600,
    verifier_batch_size=128,
    ensemble=3,
    offline=off.FULL,
    scaling=sc.FULL,
    closed_loop=cl.FULL,
)
# CI smoke test: every stage and every table row / task, with the smallest sizes that still mean something.
SMOKE = dataclasses.replace(
    QUICK,
    preset="smoke",
    episodes=10,
    heldout_episodes=7,
    bank_size=4,
    heldout_phrasings=2,
    testtime_rephrases=8,
    policy_time_limit_s=10.0,
    policy_steps=8,
    verifier_steps=6,
    verifier_batch_size=16,
    offline=dataclasses.replace(off.QUICK, max_queries=96, max_policy_queries=8, pool_size=16),
    scaling=dataclasses.replace(sc.QUICK, num_tuples=8, ks=(1, 2, 4)),
    closed_loop=dataclasses.replace(cl.QUICK, episodes=1, seeds=(0, 1), max_chunks=2, videos_per_cell=1),
)
PRESETS = {"quick": QUICK, "full": FULL, "smoke": SMOKE}


class Hooks:
    """Progress callbacks; the default does nothing. `stage` returns an `advance(n)` function."""

    def stage(self, name: str, total: int | None = None) -> Callable[[int], None]:
        log.info("stage: %s", name)
        return lambda n=1: None

    def done(self, name: str, summary: str) -> None:
        log.info("%s: %s", name, summary)


@dataclass
class DemoState:
    """What the stages produced so far (paths are relative to nothing: absolute or cwd-relative)."""

    out: Path
    manifest: dict[str, Any] = field(default_factory=dict)
    train: Any = None  # WindowDataset for policy / verifier training
    heldout: Any = None  # WindowDataset of unseen layouts
    bank: dict[str, list[str]] | None = None  # training rephrase bank {template: [rephrases]}
    heldout_phrasings: dict[str, list[str]] | None = None  # rephrases never trained on, per template
    testtime_bank: dict[str, list[str]] | None = None  # test-time rephrases per held-out template
    timings: dict[str, float] = field(default_factory=dict)


def _save_manifest(state: DemoState) -> None:
    write_json_atomic(state.out / MANIFEST, state.manifest)


def load_manifest(out: str | Path = DEFAULT_OUT) -> dict[str, Any]:
    """The manifest of the last demo run in `out`, with a clear error when there is none."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no demo manifest at {path}; run `cover demo --preset quick` (or `make demo`) first")
    return json.loads(path.read_text())


def state_from_manifest(manifest: dict[str, Any], out: str | Path | None = None) -> DemoState:
    """Reload the data a finished demo run trained and evaluated on."""
    from cover.data.windows import WindowDataset

    d = manifest.get("data")
    if not d:
        raise ValueError("the manifest records no data stage; rerun `cover demo`")
    state = DemoState(out=Path(out) if out else Path(d["train"]).parent.parent, manifest=manifest)
    state.train, state.heldout = WindowDataset.load(d["train"]), WindowDataset.load(d["heldout"])
    state.bank = json.loads(Path(d["bank"]).read_text())
    state.heldout_phrasings = json.loads(Path(d["heldout_phrasings"]).read_text())
    state.testtime_bank = json.loads(Path(d["testtime_rephrases"]).read_text())
    return state


# ---------------------------------------------------------------- stage 1: data
def _split_bank(full_bank: dict[str, list[str]], n_held: int) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """Training bank and held-out phrasings: the tail of each template's rephrases is never trained on."""
    bank, held = {}, {}
    for template, reps in full_bank.items():
        k = min(n_held, max(1, len(reps) // 4))
        bank[template], held[template] = reps[: len(reps) - k], reps[len(reps) - k :]
    return bank, held


def _sim_data(cfg: DemoConfig, folder: Path, hooks: Hooks) -> tuple[Any, Any, dict, dict, dict, dict]:
    """Expert demos of the training mix (policy / verifier data) and of the 7 evaluation tasks (held out)."""
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows
    from cover.eval.agents import load_redteam_instructions
    from cover.rephrase.bank import build_bank
    from cover.sim.tasks import TASKS

    roots = {"train": folder / "lerobot_train", "heldout": folder / "lerobot_heldout"}
    for name, episodes, split, seed, perturbation in (
        ("train", cfg.episodes, "train", cfg.seed, cfg.perturbation),
        # unseen layouts of the 7 eval tasks, clean expert paths (the offline metrics score the expert's chunks)
        ("heldout", cfg.heldout_episodes, "eval", cfg.seed + 10_000, 0.0),
    ):
        advance = hooks.stage(f"expert demos ({name})", episodes)
        last = [0]

        def tick(n: int, last=last, advance=advance) -> None:
            advance(n - last[0])
            last[0] = n

        generate_dataset(
            roots[name], episodes, seed=seed, split=split, workers=2, perturbation=perturbation, overwrite=True,
            progress=tick,
        )
    train = load_windows(roots["train"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    heldout = load_windows(roots["heldout"], DEFAULT_HISTORY, DEFAULT_CHUNK)
    bank = build_bank(train.tasks, n=cfg.bank_size, seed=cfg.seed)
    # test-time rephrases of the held-out templates (scaling analysis), from the same offline rephraser
    testtime = build_bank(heldout.tasks, n=cfg.testtime_rephrases, seed=cfg.seed + 1)
    trained = {r for reps in bank.values() for r in reps} | set(train.tasks)
    redteam = load_redteam_instructions()
    by_template = {TASKS[t].instruction: redteam[t]["red_team"] for t in TASKS if t in redteam}
    held = {}
    for template in heldout.tasks:
        unseen = [r for r in testtime.get(template, []) if r not in trained][: cfg.heldout_phrasings]
        held[template] = ([by_template[template]] if template in by_template else []) + unseen
    source = {"kind": "sim", "train_root": str(roots["train"]), "heldout_root": str(roots["heldout"])}
    return train, heldout, bank, held, testtime, source


def stage_data(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Training and held-out windows plus the training rephrase bank and held-out phrasings."""
    folder = state.out / "data"
    if cfg.data_source == "synthetic":
        from cover.data import synthetic

        base = synthetic.preset(cfg.synthetic_preset)
        data = synthetic.make_synthetic(dataclasses.replace(base, seed=cfg.seed))
        full_bank = synthetic.rephrase_bank()
        bank, held = _split_bank(full_bank, cfg.heldout_phrasings)
        train, heldout = data.split_by_episode(cfg.heldout_fraction, seed=cfg.seed)
        testtime = full_bank
        source = {"kind": "synthetic", "preset": cfg.synthetic_preset}
    else:
        train, heldout, bank, held, testtime, source = _sim_data(cfg, folder, hooks)
    state.train, state.heldout, state.bank, state.heldout_phrasings = train, heldout, bank, held
    state.testtime_bank = testtime
    train.save(folder / "train.npz")
    heldout.save(folder / "heldout.npz")
    write_json_atomic(folder / "rephrase_bank.json", bank)
    write_json_atomic(folder / "heldout_phrasings.json", held)
    write_json_atomic(folder / "testtime_rephrases.json", testtime)
    write_config(folder, {"demo": cfg, "source": source})
    state.manifest["data"] = {
        "source": source,
        "train": str(folder / "train.npz"),
        "heldout": str(folder / "heldout.npz"),
        "bank": str(folder / "rephrase_bank.json"),
        "heldout_phrasings": str(folder / "heldout_phrasings.json"),
        "testtime_rephrases": str(folder / "testtime_rephrases.json"),
        "train_windows": len(train),
        "heldout_windows": len(heldout),
        "train_episodes": int(len(np.unique(train.episode))),
        "heldout_episodes": int(len(np.unique(heldout.episode))),
        "train_templates": len(train.tasks),
        "bank_rephrases_per_template": float(np.mean([len(v) for v in bank.values()])) if bank else 0.0,
    }
    _save_manifest(state)
    hooks.done("data", f"{len(train)} training / {len(heldout)} held-out windows, {len(train.tasks)} templates")


# ---------------------------------------------------------------- stage 2: policies
def stage_policies(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The base policy (templates only) and the instruction-augmented one ("π0 (rephrase)")."""
    from cover.policies.training import TRAIN_PRESETS, train_policy

    if cfg.policy_preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown policy preset {cfg.policy_preset!r}; choose from {sorted(TRAIN_PRESETS)}")
    base = TRAIN_PRESETS[cfg.policy_preset]
    tcfg = dataclasses.replace(
        base, time_limit_s=cfg.policy_time_limit_s, seed=cfg.seed, steps=cfg.policy_steps or base.steps
    )
    state.manifest["policies"] = {}
    for name, bank in (("base", None), ("inst_aug", state.bank)):
        folder = state.out / "policies" / name
        advance = hooks.stage(f"policy {name}", tcfg.steps)
        result = train_policy(tcfg, state.train, folder, rephrase_bank=bank, progress=lambda s, t, loss, adv=advance: adv(1))
        state.manifest["policies"][name] = {"dir": str(folder), "training": result.to_dict()}
        _save_manifest(state)
        hooks.done(f"policy {name}", f"{result.steps} steps in {result.seconds:.0f} s, held-out MSE {result.val_mse:.3f}")


def load_policy(state_or_manifest: Any, name: str) -> Any:
    from cover.policies.flow import FlowPolicy

    manifest = state_or_manifest.manifest if isinstance(state_or_manifest, DemoState) else state_or_manifest
    return FlowPolicy.from_pretrained(manifest["policies"][name]["dir"])


# ---------------------------------------------------------------- stage 3: verifier
def verifier_train_config(cfg: DemoConfig, **overrides: Any) -> Any:
    """The demo's verifier TrainConfig: the named preset, with the demo's sizes, cache and seed."""
    from cover.data.features import FeatureCacheConfig
    from cover.training.config import TrainConfig

    base = TrainConfig.preset(cfg.verifier_preset)
    fields = dict(
        steps=cfg.verifier_steps,
        batch_size=cfg.verifier_batch_size,
        warmup_steps=min(base.warmup_steps, max(1, cfg.verifier_steps // 10)),
        ensemble=cfg.ensemble,
        seed=cfg.seed,
        tensorboard=False,
        checkpoint_every=0,
        resume=False,
        device="cpu",
        cache=FeatureCacheConfig(root=str(Path(cfg.out) / "feature_cache")),
    )
    fields.update(overrides)
    if "verifier_size" in fields:
        from cover.verifier import VerifierConfig

        size = fields.pop("verifier_size")
        v = VerifierConfig.preset(size)
        v = dataclasses.replace(v, backbone=dataclasses.replace(v.backbone, image_size=base.verifier.backbone.image_size))
        fields["verifier"] = v
    return dataclasses.replace(base, **fields)


def stage_verifier(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """The CoVer verifier ensemble, trained with rephrase augmentation (paper §3.2, Alg. 1)."""
    from cover.training.trainer import train_verifier

    tcfg = verifier_train_config(cfg)
    n_eps = len(np.unique(state.train.episode))
    train, val = state.train.split_by_episode(max(0.1, 2.5 / n_eps), seed=cfg.seed)  # >= 2 val episodes
    folder = state.out / "verifier"
    advance = hooks.stage("verifier ensemble", tcfg.steps * tcfg.ensemble)
    result = train_verifier(tcfg, train, val, state.bank, folder, on_step=lambda info: advance(1))
    state.manifest["verifier"] = {
        "dir": result.verifier_dir,
        "training": result.to_dict(),
        "train_config": str(folder / "train_config.json"),
        "steps": tcfg.steps,
        "batch_size": tcfg.batch_size,
        "ensemble": tcfg.ensemble,
        "preset": cfg.verifier_preset,
    }
    _save_manifest(state)
    top1 = "n/a" if result.val_top1 is None else f"{100 * result.val_top1:.1f}%"
    hooks.done("verifier", f"{tcfg.ensemble} member(s), {result.train_pairs} pairs, val top-1 {top1} (pool {result.val_pool})")


# ---------------------------------------------------------------- stage 5: scaling
def heldout_instructions(data: Any, phrasings: dict[str, list[str]] | None, seed: int) -> list[str]:
    """One held-out phrasing per window (seeded), falling back to the template when none exist."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(data)):
        template = data.instruction(i)
        options = (phrasings or {}).get(template) or [template]
        out.append(options[int(rng.integers(len(options)))])
    return out


def scaling_run(state: DemoState, cfg: sc.ScalingConfig, folder: Path, hooks: Hooks | None = None) -> sc.ScalingResult:
    """Oracle NRMSE vs k and FLOPs for the four strategies on held-out tuples (paper §3)."""
    import torch

    from cover.eval.compute import count_flops
    from cover.eval.metrics import action_range

    hooks = hooks or Hooks()
    policy = load_policy(state, "base")
    data, _ = off.subsample(state.heldout, cfg.num_tuples, cfg.seed + 7)
    instructions = [data.instruction(i) for i in range(len(data))]
    rephrases = _rephrases_for(instructions, state, max(cfg.ks))
    scale = action_range(state.train.chunks, state.train.chunk_mask)
    _, flops = count_flops(
        policy.sample_chunks,
        torch.from_numpy(data.images[:1]),
        torch.from_numpy(data.states[:1]),
        instructions[:1],
        None,
        torch.Generator().manual_seed(0),
    )
    advance = hooks.stage("scaling analysis", len(data))
    result = sc.run_scaling(
        policy, data.images, data.states, data.chunks, data.chunk_mask, instructions, rephrases, scale,
        float(flops), cfg, progress=advance,
    )
    write_json_atomic(folder / "scaling.json", result.to_dict())
    write_config(folder, cfg)
    sc.plot_scaling(result, folder / "scaling.png")
    return result


def scaling_from_manifest(
    manifest: dict[str, Any], cfg: sc.ScalingConfig, out: str | Path, heldout: str | Path | None = None
) -> sc.ScalingResult:
    """The scaling analysis with the demo's base policy; `heldout` (a LeRobot dataset of unseen episodes, e.g.
    `cover data generate --split eval --seed 7`) replaces the demo's held-out windows as the tuple source."""
    state = state_from_manifest(manifest)
    if heldout:
        from cover.data.lerobot import load_windows

        state.heldout = load_windows(heldout, DEFAULT_HISTORY, DEFAULT_CHUNK)
    if cfg.num_tuples > len(state.heldout):
        log.warning("asked for %d tuples but the held-out data has %d windows; using all of them",
                    cfg.num_tuples, len(state.heldout))
    return scaling_run(state, cfg, Path(out))


def stage_scaling(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    folder = state.out / "scaling"
    result = scaling_run(state, cfg.scaling, folder, hooks)
    state.manifest["scaling"] = {"json": str(folder / "scaling.json"), "plot": str(folder / "scaling.png")}
    _save_manifest(state)
    hooks.done("scaling", ", ".join(f"{s}: b={b:.3f}" for s, (_, b) in result.fits_k.items()))


def _rephrases_for(instructions: list[str], state: DemoState, n: int) -> list[list[str]]:
    """n test-time rephrases of each instruction (cycled when the rephraser has fewer)."""
    out = []
    for ins in instructions:
        pool = list((state.testtime_bank or {}).get(ins, [])) or list((state.bank or {}).get(ins, [])) or [ins]
        out.append([pool[i % len(pool)] for i in range(n)])
    return out


# ---------------------------------------------------------------- stage 4: offline metrics
def load_verifier_from(manifest: dict[str, Any]) -> Any:
    from cover.ensemble import load_verifier

    v = load_verifier(manifest["verifier"]["dir"])
    v.eval()
    return v


def offline_run(state: DemoState, cfg: off.OfflineConfig, folder: Path, with_policy: bool = True, hooks: Hooks | None = None,
                seed: int = 0) -> dict[str, Any]:
    """Offline metrics for the state's verifier on its held-out windows; writes folder/offline.json."""
    hooks = hooks or Hooks()
    verifier = load_verifier_from(state.manifest)
    policy = load_policy(state, "base") if with_policy else None
    instructions = heldout_instructions(state.heldout, state.heldout_phrasings, seed + 3)
    advance = hooks.stage("offline metrics", 3 if with_policy else 2)
    result = off.evaluate_offline(verifier, state.heldout, cfg, instructions, policy, lambda _: advance(1))
    # the same windows under their template instructions, to show what the phrasing shift costs
    result["template_top1_retrieval"] = off.evaluate_offline(verifier, state.heldout, cfg)["top1_retrieval"]
    write_json_atomic(folder / "offline.json", result)
    write_config(folder, cfg)
    return result


def offline_from_manifest(manifest: dict[str, Any], cfg: off.OfflineConfig, out: str | Path, with_policy: bool = True):
    return offline_run(state_from_manifest(manifest), cfg, Path(out), with_policy)


def stage_offline(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Retrieval@64, P/R/F1 and selected RMSE vs candidates on unseen layouts under held-out phrasings."""
    folder = state.out / "offline"
    result = offline_run(state, cfg.offline, folder, True, hooks, cfg.seed)
    state.manifest["offline"] = {"json": str(folder / "offline.json"), "summary": offline_summary(result)}
    _save_manifest(state)
    hooks.done("offline", state.manifest["offline"]["summary"])


def offline_summary(r: dict[str, Any]) -> str:
    b = r["binary"]
    return (
        f"top-1 retrieval {100 * r['top1_retrieval']:.1f}% (pool {r['pool_size']}, chance {100 * r['top1_chance']:.1f}%), "
        f"P/R/F1 {b['precision']:.3f}/{b['recall']:.3f}/{b['f1']:.3f}"
    )


# ---------------------------------------------------------------- stage 6: closed loop
def closed_loop_from_manifest(
    manifest: dict[str, Any],
    cfg: cl.ClosedLoopConfig,
    out_dir: str | Path,
    instructions_file: str | None = None,
    num_rephrases: int = 8,
    num_samples: int = 5,
    progress: Callable[[int], None] | None = None,
    env_factory: Any = None,
) -> dict[str, Any]:
    """The closed-loop table over the manifest's checkpoints (paper appendix table; K = 8, M = 5 by default).

    Default instructions: the red-team set with the paper's rephrases; `instructions_file` ({task: [...]})
    switches to those instructions with offline scene-grounded rephrases.
    """
    from cover.eval.agents import CoverAgents, load_instruction_file, redteam_plan

    if instructions_file:
        instructions = load_instruction_file(instructions_file)
        fixed, random = {}, {}
    else:
        instructions, fixed, random = redteam_plan(list(cfg.tasks))
    agents = CoverAgents(
        policies={k: v["dir"] for k, v in manifest["policies"].items()},
        verifier=manifest["verifier"]["dir"],
        num_rephrases=num_rephrases,
        num_samples=num_samples,
        fixed_rephrases=fixed,
        random_rephrase=random,
    )
    out = Path(out_dir)
    results = cl.run_closed_loop(cfg, agents, instructions, out, env_factory=env_factory, progress=progress)
    episodes = cl.load_episodes(out / "episodes.jsonl")
    results["scores_plot"] = None
    row = "base+cover" if "base+cover" in cfg.rows else None
    if cl.plot_scores_over_time(episodes, out / "scores_over_time.png", row=row):
        results["scores_plot"] = str(out / "scores_over_time.png")
    write_config(out, {"closed_loop": cfg, "num_rephrases": num_rephrases, "num_samples": num_samples,
                       "instructions_file": instructions_file, "checkpoints": agents})
    return results


def stage_closed_loop(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    if cfg.data_source != "sim":
        state.manifest["closed_loop"] = {
            "skipped": "Skipped: the synthetic data source has no simulator to roll out in (use data_source=sim)."
        }
        _save_manifest(state)
        return
    c = cfg.closed_loop
    total = len(c.rows) * len(c.tasks) * len(c.seeds) * c.episodes
    advance = hooks.stage("closed loop", total)
    folder = state.out / "closed_loop"
    results = closed_loop_from_manifest(state.manifest, c, folder, progress=advance)
    state.manifest["closed_loop"] = {
        "json": str(folder / "results.json"),
        "scores_plot": results.get("scores_plot"),
        "diagnosis": diagnose(results, state.manifest),
    }
    _save_manifest(state)
    rows = results["rows"]
    hooks.done(
        "closed loop",
        ", ".join(f"{r}: ID {v['id_avg']:.0f} / OOD {v['ood_avg']:.0f}" for r, v in rows.items() if v["id_avg"] is not None),
    )


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)


def diagnose(results: dict[str, Any], manifest: dict[str, Any]) -> str:
    """When base + CoVer does not beat base by >= 15 points, the numbers that say why."""
    rows = results["rows"]
    if "base" not in rows or "base+cover" not in rows or rows["base"]["id_avg"] is None:
        return ""
    avg = lambda r: np.nanmean([v for v in (rows[r]["id_avg"], rows[r]["ood_avg"]) if v is not None])  # noqa: E731
    gain = float(avg("base+cover") - avg("base"))
    lines = [f"base + CoVer vs base: {gain:+.1f} points (mean of ID and OOD averages)."]
    if gain >= 15:
        return lines[0]
    lines.append("It is below the paper's >= 15-point gap; the evidence on the three usual causes:")
    offline = _read(manifest.get("offline", {}).get("json"))
    if offline:
        lines.append(
            f"- verifier accuracy: held-out top-1 retrieval {100 * offline['top1_retrieval']:.1f}% "
            f"(chance {100 * offline['top1_chance']:.1f}%), F1 {offline['binary']['f1']:.3f}"
            + (
                f"; selected-chunk RMSE {offline['candidates']['selected'].get('1', float('nan')):.4f} (n=1) -> "
                f"{offline['candidates']['selected'].get(str(max(int(k) for k in offline['candidates']['selected'])), float('nan')):.4f} "
                f"(n=max), oracle {offline['candidates']['oracle'].get(str(max(int(k) for k in offline['candidates']['oracle'])), float('nan')):.4f}"
                if offline.get("candidates") else ""
            )
            + "."
        )
    scaling = _read(manifest.get("scaling", {}).get("json"))
    if scaling:
        e = scaling["errors"]
        lines.append(
            "- policy diversity: oracle NRMSE from k=1 to k=max falls "
            + ", ".join(f"{s} {v[0]:.4f} -> {v[-1]:.4f}" for s, v in e.items())
            + " (little drop = little to choose from)."
        )
    base_ok = rows["base"]["id_avg"], rows["base"]["ood_avg"]
    rnd = rows.get("base+random_rephrase", {})
    lines.append(
        f"- rephrase quality: base {base_ok[0]:.1f} / {base_ok[1]:.1f} vs one random paper rephrase "
        f"{_num(rnd.get('id_avg')):.1f} / {_num(rnd.get('ood_avg')):.1f} (ID / OOD); "
        "rephrases that do not move the policy toward the task cannot be selected into success."
    )
    return "\n".join(lines)


# ---------------------------------------------------------------- verifier scaling sweeps
def curated_banks(templates: list[str], sizes: tuple[int, ...], seed: int = 0) -> dict[int, dict[str, list[str]]]:
    """{size: bank} of k-means-curated subsets of one large offline bank (paper appendix: 8x..64x).

    Templates whose rephraser yields fewer distinct rephrases than a size keep all of theirs at that size.
    """
    from cover.rephrase.bank import build_bank
    from cover.rephrase.curate import curate, minilm_embedder

    big = build_bank(templates, n=max(sizes), seed=seed)
    embed = minilm_embedder()
    out: dict[int, dict[str, list[str]]] = {int(s): {} for s in sizes}
    for size in sizes:
        rich = {t: r for t, r in big.items() if len(set(r)) > size}
        picked = curate(rich, (size,), embed, seed)[int(size)] if rich else {}
        for t, reps in big.items():
            out[int(size)][t] = picked.get(t, list(dict.fromkeys(reps))[:size])
    return out


def sweeps_run(state: DemoState, cfg: sw.SweepConfig, folder: Path, base: DemoConfig, hooks: Hooks | None = None,
               seed: int = 0) -> dict[str, list[tuple[Any, float]]]:
    """Fig. 4 at embedded scale: held-out top-1 retrieval (held-out phrasing) vs each scaling axis."""
    from cover.ensemble import VerifierEnsemble
    from cover.training.trainer import train_verifier
    from cover.verifier import Verifier

    hooks = hooks or Hooks()
    n_eps = len(np.unique(state.train.episode))
    train, val = state.train.split_by_episode(max(0.1, 2.5 / n_eps), seed=seed)
    banks = curated_banks(train.tasks, cfg.multiplicities, seed) if "multiplicity" in cfg.axes else {}
    instructions = heldout_instructions(state.heldout, state.heldout_phrasings, seed + 3)
    pool = min(64, len(state.heldout))
    count = [0]

    def train_one(axis: str, value: Any, member_seed: int) -> Any:
        over: dict[str, Any] = {
            "ensemble": 1, "seed": seed + member_seed, "steps": cfg.base_steps, "batch_size": cfg.base_batch_size,
        }
        bank = state.bank
        if axis == "multiplicity":
            bank = banks[int(value)]
        elif axis == "model_size":
            over["verifier_size"] = value
        elif axis == "batch_size":
            over["batch_size"] = int(value)
        elif axis == "epochs":
            from cover.data.augment import rephrase_pairs

            pairs = len(rephrase_pairs(train, bank, None))
            over["steps"] = max(1, round(int(value) * pairs / cfg.base_batch_size))
        count[0] += 1
        tcfg = verifier_train_config(base, **over)
        run_dir = folder / "runs" / f"{axis}-{value}-s{member_seed}"
        result = train_verifier(tcfg, train, val, bank, run_dir)
        return Verifier.from_pretrained(result.verifier_dir)

    def evaluate(verifier: Any) -> float:
        verifier.eval()
        return off.retrieval_accuracy(verifier, state.heldout, instructions, pool, seed)

    advance = hooks.stage("verifier sweeps", len(cfg.axes))
    result = sw.run_sweeps(
        cfg, train_one, evaluate, lambda members: VerifierEnsemble.from_verifiers(list(members)),
        progress=lambda _axis: advance(1),
    )
    write_json_atomic(folder / "sweeps.json", result)
    write_config(folder, {"sweeps": cfg, "demo": base, "pool": pool})
    sw.plot_sweeps(result, folder / "sweeps.png", chance=1.0 / pool)
    return result


def sweeps_from_manifest(manifest: dict[str, Any], cfg: sw.SweepConfig, out: str | Path, seed: int = 0,
                         base: DemoConfig | None = None) -> dict[str, list[tuple[Any, float]]]:
    state = state_from_manifest(manifest)
    base = base or PRESETS.get(manifest.get("preset", "quick"), QUICK)
    base = dataclasses.replace(base, out=str(state.out))
    result = sweeps_run(state, cfg, Path(out), base, seed=seed)
    manifest["sweeps"] = {"json": str(Path(out) / "sweeps.json"), "plot": str(Path(out) / "sweeps.png")}
    write_json_atomic(state.out / MANIFEST, manifest)
    return result


# ---------------------------------------------------------------- stage 7: compute
def compute_costs(state: DemoState) -> list[dict[str, Any]]:
    """Training FLOPs of the base policy, the augmented policy and the verifier ensemble, relative to the base."""
    import torch

    from cover.data.augment import rephrase_pairs
    from cover.eval.compute import TrainingCost, cost_table, verifier_train_cost

    m = state.manifest
    costs = []
    for name, label in (("base", "base policy"), ("inst_aug", "policy w/ inst. aug.")):
        t = m["policies"][name]["training"]
        costs.append(TrainingCost(label, t["flops_per_sample"], t["samples_seen"], t["one_time_flops"], "measured (policy trainer)"))
    aug = m["policies"]["inst_aug"]["training"]
    variants = float(aug.get("instruction_variants", 1.0))
    costs.append(
        TrainingCost(
            f"policy w/ inst. aug., equal epochs over the {variants:.1f}x augmented set",
            aug["flops_per_sample"], int(aug["samples_seen"] * variants), aug["one_time_flops"],
            "extrapolated: measured per-sample FLOPs × samples an equal-epoch run over the augmented set would see",
        )
    )
    v = m["verifier"]
    verifier = load_verifier_from(m)
    probe = state.train.subset(np.arange(min(16, len(state.train))))
    pairs = rephrase_pairs(state.train, state.bank, None)
    costs.append(
        verifier_train_cost(
            verifier,
            torch.from_numpy(probe.images), torch.from_numpy(probe.histories), torch.from_numpy(probe.chunks),
            torch.from_numpy(probe.history_mask), torch.from_numpy(probe.chunk_mask),
            [probe.instruction(i) for i in range(len(probe))],
            num_images=len(state.train), num_texts=len(pairs.texts),
            pairs_seen=v["steps"] * v["batch_size"], members=v["ensemble"],
        )
    )
    return cost_table(costs)


def stage_compute(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    folder = state.out / "compute"
    table = compute_costs(state)
    write_json_atomic(folder / "compute.json", table)
    state.manifest["compute"] = {"json": str(folder / "compute.json")}
    _save_manifest(state)
    hooks.done("compute", ", ".join(f"{c['name']}: {c['total_flops']:.2g} ({c['relative']:.2f}x)" for c in table))


# ---------------------------------------------------------------- stage 8: report
def _read(path: str | None) -> Any:
    return json.loads(Path(path).read_text()) if path and Path(path).is_file() else None


def _number(record: dict[str, Any], key: str, fmt: str, scale: float = 1.0) -> str:
    """record[key] × scale formatted with `fmt`, or "—" where it is missing or NaN (e.g. a policy without
    keypoint or goal heads)."""
    value = float(record.get(key, math.nan))
    return format(scale * value, fmt) if math.isfinite(value) else "—"


def _rel(path: str, out: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(out.resolve()))
    except ValueError:
        return str(path)


def stage_report(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """report.md with every table beside the paper's numbers and the plots next to it."""
    from cover.eval import report as rp

    m, out = state.manifest, state.out
    sections: list[tuple[str, str]] = []
    d = m.get("data", {})
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in m.get("timings_s", {}).items())
    sections.append(
        (
            "Run",
            f"Preset `{cfg.preset}`, data source `{d.get('source', {}).get('kind', '?')}`: "
            f"{d.get('train_windows', '?')} training windows ({d.get('train_episodes', '?')} episodes), "
            f"{d.get('heldout_windows', '?')} held-out windows ({d.get('heldout_episodes', '?')} unseen-layout episodes). "
            f"Stage wall times: {timing}. Resolved configs sit next to every artifact (`config.json`).",
        )
    )
    policies = m.get("policies", {})
    if policies:
        rows = []
        for name, entry in policies.items():
            t = entry.get("training", {})
            rows.append(
                [name, t.get("steps"), _number(t, "seconds", ".0f"), _number(t, "val_mse", ".3f"),
                 _number(t, "val_keypoint_error", ".3f"), _number(t, "val_goal_error_m", ".1f", 100.0)]
            )
        sections.append(
            (
                "Base policies",
                "Held-out episodes of the training mix. Action MSE is in normalised units (predicting the mean "
                "action scores about 1.0); keypoint error is the distance of the target / receiver keypoints "
                "from the labelled image positions (1.0 = half the image width); goal error is the goal head's "
                "error on the target / receiver offsets from the gripper.\n\n"
                + rp.markdown_table(
                    ["policy", "steps", "seconds", "action MSE", "keypoint error", "goal error (cm)"], rows
                ),
            )
        )
    closed = _read(m.get("closed_loop", {}).get("json"))
    if closed:
        rates = closed.get("decisions_per_second", {})
        rate_txt = ", ".join(f"{r}: {v:.2f}/s" for r, v in rates.items())
        body = [
            "Success rate (%) under red-team instructions, mean ± std over seeds; paper columns are the "
            "paper's SIMPLER numbers (π0 base policy) for the matching row.",
            "",
            rp.closed_loop_markdown(closed),
            "",
            f"{closed.get('episodes', '?')} episodes in {closed.get('wall_time_s', 0):.0f} s. "
            f"Chunk decisions per second (one torch thread per worker): {rate_txt}.",
        ]
        if m["closed_loop"].get("scores_plot"):
            body += ["", f"![verifier scores]({_rel(m['closed_loop']['scores_plot'], out)})"]
        if m["closed_loop"].get("diagnosis"):
            body += ["", m["closed_loop"]["diagnosis"]]
        sections.append(("Closed loop", "\n".join(body)))
    elif m.get("closed_loop", {}).get("skipped"):
        sections.append(("Closed loop", m["closed_loop"]["skipped"]))
    offline = _read(m.get("offline", {}).get("json"))
    if offline:
        b = offline["binary"]
        rows = [
            ["top-1 retrieval (held-out phrasing)", f"{100 * offline['top1_retrieval']:.1f}%", "–"],
            ["top-1 retrieval (template instruction)", f"{100 * offline.get('template_top1_retrieval', float('nan')):.1f}%", "–"],
            ["chance (1 / pool)", f"{100 * offline['top1_chance']:.1f}%", "1.6%"],
            ["precision", f"{b['precision']:.3f}", f"{rp.PAPER_PRF['precision']:.3f}"],
            ["recall", f"{b['recall']:.3f}", f"{rp.PAPER_PRF['recall']:.3f}"],
            ["F1", f"{b['f1']:.3f}", f"{rp.PAPER_PRF['f1']:.3f}"],
        ]
        body = [
            f"{offline['num_queries']} held-out windows from unseen layouts, instructions replaced by phrasings never "
            f"trained on; pool of {offline['pool_size']} (ground truth + distractors from other episodes). "
            f"P/R/F1: ground truth vs a random other-episode action window, threshold {b['threshold']:.3f} chosen on "
            f"{b['val_windows']} validation windows and applied to {b['test_windows']} others.",
            "",
            rp.markdown_table(["metric", "ours", "paper"], rows),
        ]
        cand = offline.get("candidates")
        if cand:
            ns = sorted(int(n) for n in cand["selected"])
            body += [
                "",
                f"RMSE of the verifier-selected chunk among n base-policy candidates ({cand['num_queries']} windows; "
                "env units, ours) vs the paper's table (Bridge, its units); oracle = best of n by ground truth.",
                "",
                rp.markdown_table(
                    ["# actions", "selected RMSE", "oracle RMSE", "paper RMSE"],
                    [
                        [n, cand["selected"][str(n)] if str(n) in cand["selected"] else cand["selected"][n],
                         cand["oracle"][str(n)] if str(n) in cand["oracle"] else cand["oracle"][n],
                         rp.PAPER_SELECTED_RMSE.get(n, "–")]
                        for n in ns
                    ],
                ),
            ]
        sections.append(("Offline verifier metrics", "\n".join(body)))
    scaling = _read(m.get("scaling", {}).get("json"))
    if scaling:
        rows = []
        for s_name, errs in scaling["errors"].items():
            fk = scaling["fits_k"][s_name]
            ff = scaling["fits_flops"].get(s_name)
            rows.append([s_name, f"{errs[0]:.4f}", f"{errs[-1]:.4f}", f"{fk['b']:.3f}", f"{fk['a']:.4f}",
                         "–" if ff is None else f"{ff['b']:.3f}"])
        body = [
            f"Oracle NRMSE (best of k, each dimension divided by its range) over {scaling['num_tuples']} held-out "
            f"tuples; k = {scaling['ks']}. Power law log e = log a + b log k. Policy forward: "
            f"{scaling['policy_flops_per_sample']:.3g} FLOPs per sample.",
            "",
            rp.markdown_table(
                ["strategy", f"e(k={scaling['ks'][0]})", f"e(k={scaling['ks'][-1]})", "b (vs k)", "a", "b (vs FLOPs)"], rows
            ),
            "",
            f"![scaling]({_rel(m['scaling']['plot'], out)})",
        ]
        sections.append(("Test-time scaling (paper §3)", "\n".join(body)))
    sweeps = _read(m.get("sweeps", {}).get("json"))
    if sweeps:
        rows = [[axis, ", ".join(f"{v}: {100 * acc:.1f}%" for v, acc in vals)] for axis, vals in sweeps.items()]
        body = [
            "Top-1 retrieval (held-out phrasing, pool of 64) as one knob changes, the rest at the base verifier config.",
            "",
            rp.markdown_table(["axis", "value: top-1"], rows),
            "",
            f"![sweeps]({_rel(m['sweeps']['plot'], out)})",
        ]
        sections.append(("Verifier scaling sweeps (paper §4.1)", "\n".join(body)))
    compute = _read(m.get("compute", {}).get("json"))
    if compute:
        rows = [[c["name"], f"{c['total_flops']:.3g}", f"{c['relative']:.2f}x", c["note"]] for c in compute]
        paper_rows = [[k, f"{v[0]:.2g}", f"{v[1]:.1f}x"] for k, v in rp.PAPER_COMPUTE.items()]
        body = [
            "Training FLOPs of the runs made (measured with torch's FLOP counter per sample × samples seen, plus "
            "one-time frozen-tower forwards):",
            "",
            rp.markdown_table(["run", "total FLOPs", "relative", "how"], rows),
            "",
            "Paper (6ND estimate for π0, per-sample passes for CoVer):",
            "",
            rp.markdown_table(["run", "total FLOPs", "relative"], paper_rows),
        ]
        sections.append(("Training compute", "\n".join(body)))
    path = rp.write_report(out, sections)
    m["report"] = str(path)
    _save_manifest(state)
    hooks.done("report", str(path))


# ---------------------------------------------------------------- the whole run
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


STAGES: tuple[tuple[str, Callable[[DemoConfig, DemoState, Hooks], None]], ...] = ()  # filled below


def run_demo(cfg: DemoConfig, hooks: Hooks | None = None) -> dict[str, Any]:
    """Run every stage in order; returns the manifest (which also lands in `out/manifest.json`).

    With `cfg.resume`, stages the manifest in `out` already records are not run again (their data is reloaded).
    """
    hooks = hooks or Hooks()
    set_torch_threads(cfg.torch_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = json.loads((out / MANIFEST).read_text()) if cfg.resume and (out / MANIFEST).is_file() else None
    if previous and "data" in previous:
        state = state_from_manifest(previous, out)
    else:
        previous = None
        state = DemoState(out=out, manifest={"preset": cfg.preset})
    state.manifest["preset"] = cfg.preset
    write_config(out, cfg, "demo_config.json")
    t_all = time.perf_counter()
    done = set(previous.get("timings_s", {})) if previous else set()  # stages that ran to completion
    if cfg.from_stage:
        names = [n for n, _ in STAGES]
        if cfg.from_stage not in names:
            raise ValueError(f"unknown stage {cfg.from_stage!r}; stages: {names}")
        done -= set(names[names.index(cfg.from_stage) :])
    for name, fn in STAGES:
        if name in done and name != "report":
            continue
        t0 = time.perf_counter()
        fn(cfg, state, hooks)
        state.timings[name] = time.perf_counter() - t0
        state.manifest["timings_s"] = {**state.manifest.get("timings_s", {}), **state.timings}
        _save_manifest(state)
    state.manifest["wall_time_s"] = time.perf_counter() - t_all
    _save_manifest(state)
    return state.manifest


STAGES = (
    ("data", stage_data),
    ("policies", stage_policies),
    ("verifier", stage_verifier),
    ("offline", stage_offline),
    ("scaling", stage_scaling),
    ("closed_loop", stage_closed_loop),
    ("compute", stage_compute),
    ("report", stage_report),
)
