"""Stage `closed_loop`: the paper's table rows rolled out under red-team instructions (paper §4.4, appendix
table); also `cover eval closed-loop`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cover.eval import closed_loop as cl
from cover.eval.artifacts import write_config
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, read_json, save_manifest
from cover.eval.progress import Hooks


def closed_loop_from_manifest(
    manifest: dict[str, Any],
    cfg: cl.ClosedLoopConfig,
    out_dir: str | Path,
    instructions_file: str | None = None,
    num_rephrases: int = 8,
    num_samples: int = 5,
    progress: Callable[[int], None] | None = None,
    env_factory: Any = None,
    flow_steps: int = 0,
    bf16: bool = False,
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
        flow_steps=flow_steps,
        bf16=bf16,
    )
    out = Path(out_dir)
    results = cl.run_closed_loop(cfg, agents, instructions, out, env_factory=env_factory, progress=progress)
    episodes = cl.load_episodes(out / "episodes.jsonl")
    results["scores_plot"] = None
    row = "base+cover" if "base+cover" in cfg.rows else None
    if cl.plot_scores_over_time(episodes, out / "scores_over_time.png", row=row):
        results["scores_plot"] = str(out / "scores_over_time.png")
    from cover.eval.report import plot_success

    results["success_plot"] = str(plot_success(results, out / "success.png"))
    write_config(out, {"closed_loop": cfg, "num_rephrases": num_rephrases, "num_samples": num_samples,
                       "instructions_file": instructions_file, "checkpoints": agents})
    return results


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    if cfg.data_source == "synthetic":
        state.manifest["closed_loop"] = {
            "skipped": "Skipped: the synthetic data source has no simulator to roll out in (use data_source=sim)."
        }
        save_manifest(state)
        return
    if cfg.data_source == "simpler":
        from cover.sim.simpler.env import use_asset_root

        use_asset_root(cfg.simpler_assets or None)  # before the workers (spawned) import ManiSkill
    c = cfg.closed_loop
    total = len(c.rows) * len(c.tasks) * len(c.seeds) * c.episodes
    advance = hooks.stage("closed loop", total)
    folder = state.out / "closed_loop"
    results = closed_loop_from_manifest(state.manifest, c, folder, progress=advance)
    state.manifest["closed_loop"] = {
        "json": str(folder / "results.json"),
        "scores_plot": results.get("scores_plot"),
        "success_plot": results.get("success_plot"),
        "diagnosis": diagnose(results, state.manifest),
    }
    save_manifest(state)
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
    offline = read_json(manifest.get("offline", {}).get("json"))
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
    scaling = read_json(manifest.get("scaling", {}).get("json"))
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
