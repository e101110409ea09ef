"""Stage `scaling`: oracle NRMSE vs k and FLOPs for the four candidate strategies (paper §3); also
`cover eval scaling`."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from cover.eval import offline as off
from cover.eval import scaling as sc
from cover.eval.artifacts import write_config, write_json_atomic
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, load_policy, save_manifest, state_from_manifest
from cover.eval.progress import Hooks
from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

log = logging.getLogger(__name__)


def scaling_run(state: DemoState, cfg: sc.ScalingConfig, folder: Path, hooks: Hooks | None = None) -> sc.ScalingResult:
    """Oracle NRMSE vs k and FLOPs for the four strategies on held-out tuples (paper §3)."""
    import torch

    from cover.eval.compute import count_flops
    from cover.metrics import action_range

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


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    folder = state.out / "scaling"
    result = scaling_run(state, cfg.scaling, folder, hooks)
    state.manifest["scaling"] = {"json": str(folder / "scaling.json"), "plot": str(folder / "scaling.png")}
    save_manifest(state)
    hooks.done("scaling", ", ".join(f"{s}: b={b:.3f}" for s, (_, b) in result.fits_k.items()))


def _rephrases_for(instructions: list[str], state: DemoState, n: int) -> list[list[str]]:
    """n test-time rephrases of each instruction (cycled when the rephraser has fewer)."""
    out = []
    for ins in instructions:
        pool = list((state.testtime_bank or {}).get(ins, [])) or list((state.bank or {}).get(ins, [])) or [ins]
        out.append([pool[i % len(pool)] for i in range(n)])
    return out
