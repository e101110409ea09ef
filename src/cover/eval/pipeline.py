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

log = logging.getLogger(__name__)

DEFAULT_OUT = Path("artifacts/demo")
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class DemoConfig:
    """Everything the demo runs; presets QUICK and FULL below."""

    preset: str = "quick"  # name recorded in the manifest
    out: str = str(DEFAULT_OUT)  # artifacts folder (fixed, so `cover eval` finds the last demo's checkpoints)
    data_source: str = "sim"  # "sim" (MuJoCo expert demos, LeRobot v3) or "synthetic" (cover.data.synthetic)
    episodes_per_task: int = 6  # expert demos per training task (sim)
    synthetic_preset: str = "small"  # cover.data.synthetic preset when data_source = "synthetic"
    heldout_fraction: float = 0.2  # share of episodes (unseen layouts) held out from all training
    policy_preset: str = "tiny"  # cover.policies.training.TRAIN_PRESETS key
    policy_time_limit_s: float = 40.0  # wall-clock cap per policy training run
    policy_steps: int = 0  # optimizer steps; 0 = the preset's
    verifier_preset: str = "tiny"  # verifier training preset
    verifier_time_limit_s: float = 40.0  # wall-clock cap per verifier member
    ensemble: int = 2  # verifier ensemble members (paper deploys 3)
    offline: off.OfflineConfig = off.QUICK  # offline metric sizes
    scaling: sc.ScalingConfig = sc.QUICK  # scaling-analysis sizes
    closed_loop: cl.ClosedLoopConfig = cl.QUICK  # closed-loop table sizes
    sweeps: sw.SweepConfig | None = None  # verifier scaling sweeps (None: skipped)
    seed: int = 0  # data, training and evaluation seed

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
    episodes_per_task=30,
    policy_preset="default",
    policy_time_limit_s=200.0,
    verifier_preset="small",
    verifier_time_limit_s=80.0,
    ensemble=3,
    offline=off.FULL,
    scaling=sc.FULL,
    closed_loop=cl.FULL,
)
PRESETS = {"quick": QUICK, "full": FULL}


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
    timings: dict[str, float] = field(default_factory=dict)


def _save_manifest(state: DemoState) -> None:
    write_json_atomic(state.out / MANIFEST, state.manifest)


def load_manifest(out: str | Path = DEFAULT_OUT) -> dict[str, Any]:
    """The manifest of the last demo run in `out`, with a clear error when there is none."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no demo manifest at {path}; run `cover demo --preset quick` (or `make demo`) first")
    return json.loads(path.read_text())


# ---------------------------------------------------------------- stage 1: data
def stage_data(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Training and held-out windows plus the training rephrase bank and held-out phrasings."""
    folder = state.out / "data"
    if cfg.data_source == "synthetic":
        from cover.data import synthetic

        base = synthetic.preset(cfg.synthetic_preset)
        data = synthetic.make_synthetic(dataclasses.replace(base, seed=cfg.seed))
        full_bank = synthetic.rephrase_bank()
        source = {"kind": "synthetic", "preset": cfg.synthetic_preset}
    else:
        raise NotImplementedError("sim data source is wired in stage_data_sim")
    # held-out phrasings: the last quarter of each template's rephrases is never trained on
    bank, held = {}, {}
    for template, reps in full_bank.items():
        cut = max(1, len(reps) - max(1, len(reps) // 4))
        bank[template], held[template] = reps[:cut], reps[cut:]
    train, heldout = data.split_by_episode(cfg.heldout_fraction, seed=cfg.seed)
    state.train, state.heldout, state.bank, state.heldout_phrasings = train, heldout, bank, held
    train.save(folder / "train.npz")
    heldout.save(folder / "heldout.npz")
    write_json_atomic(folder / "rephrase_bank.json", bank)
    write_json_atomic(folder / "heldout_phrasings.json", held)
    write_config(folder, {"demo": cfg, "source": source})
    state.manifest["data"] = {
        "source": source,
        "train": str(folder / "train.npz"),
        "heldout": str(folder / "heldout.npz"),
        "bank": str(folder / "rephrase_bank.json"),
        "heldout_phrasings": str(folder / "heldout_phrasings.json"),
        "train_windows": len(train),
        "heldout_windows": len(heldout),
        "train_episodes": int(len(np.unique(train.episode))),
        "heldout_episodes": int(len(np.unique(heldout.episode))),
    }
    _save_manifest(state)
    hooks.done("data", f"{len(train)} training / {len(heldout)} held-out windows")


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


def stage_scaling(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Oracle NRMSE vs k and FLOPs for the four strategies on held-out tuples (paper §3)."""
    from cover.eval.compute import count_flops
    from cover.eval.metrics import action_range

    policy = load_policy(state, "base")
    data, idx = off.subsample(state.heldout, cfg.scaling.num_tuples, cfg.seed + 7)
    instructions = [data.instruction(i) for i in range(len(data))]
    rephrases = _rephrases_for(instructions, state, max(cfg.scaling.ks))
    scale = action_range(state.train.chunks, state.train.chunk_mask)
    import torch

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
        float(flops), cfg.scaling, progress=advance,
    )
    folder = state.out / "scaling"
    write_json_atomic(folder / "scaling.json", result.to_dict())
    write_config(folder, cfg.scaling)
    sc.plot_scaling(result, folder / "scaling.png")
    state.manifest["scaling"] = {"json": str(folder / "scaling.json"), "plot": str(folder / "scaling.png")}
    _save_manifest(state)
    hooks.done("scaling", ", ".join(f"{s}: b={b:.3f}" for s, (_, b) in result.fits_k.items()))


def _rephrases_for(instructions: list[str], state: DemoState, n: int) -> list[list[str]]:
    """n rephrases of each instruction for test-time sampling: its bank entries, then held-out phrasings."""
    out = []
    for ins in instructions:
        pool = list((state.bank or {}).get(ins, [])) + list((state.heldout_phrasings or {}).get(ins, []))
        if not pool:
            pool = [ins]
        out.append([pool[i % len(pool)] for i in range(n)])
    return out


# ---------------------------------------------------------------- the whole run
def run_demo(cfg: DemoConfig, hooks: Hooks | None = None) -> dict[str, Any]:
    """Run every stage in order; returns the manifest (which also lands in `out/manifest.json`)."""
    hooks = hooks or Hooks()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    state = DemoState(out=out, manifest={"preset": cfg.preset, "started": time.time()})
    write_config(out, cfg, "demo_config.json")
    t_all = time.perf_counter()
    stages: list[tuple[str, Callable[[DemoConfig, DemoState, Hooks], None]]] = [
        ("data", stage_data),
        ("policies", stage_policies),
        ("scaling", stage_scaling),
    ]
    for name, fn in stages:
        t0 = time.perf_counter()
        fn(cfg, state, hooks)
        state.timings[name] = time.perf_counter() - t0
        state.manifest["timings_s"] = state.timings
        _save_manifest(state)
    state.manifest["wall_time_s"] = time.perf_counter() - t_all
    _save_manifest(state)
    return state.manifest
