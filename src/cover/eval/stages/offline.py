"""Stage `offline`: retrieval@64, P/R/F1 and selected RMSE vs candidates on unseen layouts under held-out
phrasings (appendix "Verifier Performance Analysis"); also `cover eval offline`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cover.eval import offline as off
from cover.eval.artifacts import write_config, write_json_atomic
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, load_policy, load_verifier, save_manifest, state_from_manifest
from cover.eval.progress import Hooks
from cover.training.negatives import NegativesConfig

# the same-scene pool of the offline metrics: both counterfactuals, 4 time shifts, 4 policy samples (+ the true chunk)
SAME_SCENE_POOL = NegativesConfig(counterfactual=2, time_shift=4, policy=4)


def heldout_instructions(data: Any, phrasings: dict[str, list[str]] | None, seed: int) -> list[str]:
    """One held-out phrasing per window (seeded), falling back to the template when none exist."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(data)):
        template = data.instruction(i)
        options = (phrasings or {}).get(template) or [template]
        out.append(options[int(rng.integers(len(options)))])
    return out


def offline_run(state: DemoState, cfg: off.OfflineConfig, folder: Path, with_policy: bool = True, hooks: Hooks | None = None,
                seed: int = 0) -> dict[str, Any]:
    """Offline metrics for the state's verifier on its held-out windows; writes folder/offline.json."""
    hooks = hooks or Hooks()
    verifier = load_verifier(state.manifest)
    policy = load_policy(state, "base") if with_policy else None
    instructions = heldout_instructions(state.heldout, state.heldout_phrasings, seed + 3)
    advance = hooks.stage("offline metrics", 4 if with_policy else 2)
    result = off.evaluate_offline(
        verifier, state.heldout, cfg, instructions, policy, lambda _: advance(1), same_scene=SAME_SCENE_POOL
    )
    # the same windows under their template instructions, to show what the phrasing shift costs
    result["template_top1_retrieval"] = off.evaluate_offline(verifier, state.heldout, cfg)["top1_retrieval"]
    write_json_atomic(folder / "offline.json", result)
    write_config(folder, cfg)
    return result


def offline_from_manifest(manifest: dict[str, Any], cfg: off.OfflineConfig, out: str | Path, with_policy: bool = True):
    return offline_run(state_from_manifest(manifest), cfg, Path(out), with_policy)


def visited_run(state: DemoState, cfg: Any, tasks: tuple[str, ...], folder: Path, hooks: Hooks | None = None) -> dict[str, Any]:
    """G of the state's verifier at the base policy's own states under the packaged red-team set, with the
    executed history (as deployed) and with it masked; the states are saved as folder/visited.npz."""
    from cover.eval.agents import redteam_plan
    from cover.eval.visited import collect_visited, evaluate_visited

    hooks = hooks or Hooks()
    instructions, rephrases, _ = redteam_plan(list(tasks))
    advance = hooks.stage("visited states", len(tasks) * cfg.episodes + 2)
    policy = load_policy(state, "base")
    states = collect_visited(policy, {t: instructions[t][0] for t in tasks}, rephrases, cfg,
                             on_episode=lambda *_: advance(1))
    states.save(folder / "visited.npz")
    verifier = load_verifier(state.manifest)
    out: dict[str, Any] = {"decisions": len(states), "episodes_per_task": cfg.episodes,
                           "num_rephrases": cfg.num_rephrases, "num_samples": cfg.num_samples}
    for history in ("executed", "none"):
        out[history] = evaluate_visited(verifier, states, history, seed=cfg.seed,
                                        action_std=np.asarray(policy.action_stats.std))
        advance(1)
    return out


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """Retrieval@64, P/R/F1 and selected RMSE vs candidates on unseen layouts under held-out phrasings, and the
    gap closure at the base policy's own closed-loop states."""
    folder = state.out / "offline"
    result = offline_run(state, cfg.offline, folder, True, hooks, cfg.seed)
    if cfg.visited is not None:
        result["visited"] = visited_run(state, cfg.visited, cfg.closed_loop.tasks, folder, hooks)
        write_json_atomic(folder / "offline.json", result)
    state.manifest["offline"] = {"json": str(folder / "offline.json"), "summary": offline_summary(result)}
    save_manifest(state)
    hooks.done("offline", state.manifest["offline"]["summary"])


def offline_summary(r: dict[str, Any]) -> str:
    b = r["binary"]
    return (
        f"top-1 retrieval {100 * r['top1_retrieval']:.1f}% (pool {r['pool_size']}, chance {100 * r['top1_chance']:.1f}%), "
        f"P/R/F1 {b['precision']:.3f}/{b['recall']:.3f}/{b['f1']:.3f}"
        + (f", same-scene top-1 {100 * r['same_scene']['top1']:.1f}% (pool {r['same_scene']['mean_pool']:.1f})" if "same_scene" in r else "")
        + (f", G@16 {r['candidates']['gap_closure'].get(16, float('nan')):.2f}" if "candidates" in r else "")
        + (f", G at visited states {r['visited']['executed']['gap_closure']:+.2f} (executed h_t) / "
           f"{r['visited']['none']['gap_closure']:+.2f} (masked)" if "visited" in r else "")
    )
