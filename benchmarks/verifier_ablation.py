"""Which change makes the verifier rank one scene's candidates: an ablation on a finished demo's data and policy.

Rows, each adding one step to the one before (fixed step budgets, the same data, templates split and seeds):
  paper       the paper-faithful recipe: random conv net, in-batch negatives only, batch 128, 1 member
  +tower      the pretrained image tower (stage `tower`, cover.backbones.tower) at 128 px
  +negatives  same-scene negatives: 2 counterfactual, 2 time-shifted, 4 policy-sample chunks per row
  +ranking    a listwise ranking term over those slots (target ∝ exp(-distance to the expert chunk / τ)), with
              8 policy samples as drawn under the template (--rephrased N: N of them under bank rephrases)
  +batch      batch 1,024 pairs per step
  +scores     an ensemble of 3, combined by averaged scores instead of averaged embeddings
  privileged  (diagnostic ceiling) the +negatives recipe with true object labels in place of the image tower
The demo may be a simpler preset's with scene labels (`cover demo --preset simpler --simpler-scene-labels
--until tower`); the visited-state G needs the embedded suite (`--visited-episodes 0` there).
For every row: held-out top-1 @ 64 on unseen layouts (templates, and held-out phrasings), top-1 in a same-scene
pool (true chunk vs counterfactual, time-shifted, policy-sample chunks), the gap closure G at 16 policy
candidates (all three at expert windows), G of Alg. 2 at the base policy's own closed-loop states with the
executed history and with it masked (`cover.eval.visited`, collected once per --out folder), and with
--closed-loop-episodes the paired closed-loop success of base and base + CoVer (or of --closed-loop-rows, e.g.
base base+cover_nohist base+cover_commit).

    .venv/bin/python benchmarks/verifier_ablation.py --demo artifacts/demo --out artifacts/ablation \
        [--rows paper +tower +negatives] [--steps 600] [--closed-loop-episodes 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cover.eval import offline as off
from cover.eval.demo_config import PAPER_NEGATIVES, RANKED_NEGATIVES, RANKING_NEGATIVES, DemoConfig
from cover.eval.manifest import load_manifest, load_policy, state_from_manifest
from cover.eval.stages.offline import SAME_SCENE_POOL, heldout_instructions
from cover.training.negatives import sample_policy_chunks

ROWS: dict[str, dict[str, Any]] = {
    "paper": dict(image_size=64, tower=False, negatives=PAPER_NEGATIVES, batch_size=128, ensemble=1,
                  combine="embeddings", rephrased=0),
    "+tower": dict(image_size=128, tower=True),
    "+negatives": dict(negatives=RANKING_NEGATIVES),
    "+ranking": dict(negatives=RANKED_NEGATIVES),
    "+batch": dict(batch_size=1024),
    "+scores": dict(ensemble=3, combine="scores"),
}
PRIVILEGED = "privileged"  # not cumulative: the +negatives recipe, perception replaced by the labels


def row_configs(names: list[str]) -> list[tuple[str, dict[str, Any]]]:
    """Cumulative settings: each row is the previous one plus its own change."""
    out, current = [], {}
    for name in ROWS:
        current = {**current, **ROWS[name]}
        if name in names:
            out.append((name, dict(current)))
        if name == "+negatives" and PRIVILEGED in names:
            out.append((PRIVILEGED, {**current, "tower": False}))
    return out


def train_config(settings: dict[str, Any], steps: int, tower_dir: str, cache: Path, seed: int):
    """The row's TrainConfig through the demo's own `verifier_train_config` (the "demo" verifier preset)."""
    from cover.data.features import FeatureCacheConfig
    from cover.eval.stages.verifier import verifier_train_config

    negatives = settings["negatives"]
    demo = DemoConfig(
        verifier_preset="demo",
        verifier_steps=steps,
        verifier_batch_size=settings["batch_size"],
        ensemble=settings["ensemble"],
        ensemble_combine=settings["combine"],
        negatives=negatives,
        policy_negative_samples=max(negatives.policy, DemoConfig.policy_negative_samples),
        verifier_image_size=settings["image_size"],
        verifier_history_dropout=settings.get("history_dropout", 0.0),
        seed=seed,
    )
    return verifier_train_config(
        demo,
        warmup_steps=max(1, steps // 10),
        tower_dir=tower_dir if settings["tower"] else "",
        cache=FeatureCacheConfig(root=str(cache)),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", default="artifacts/demo", help="a finished demo's output folder (data, policies, tower)")
    ap.add_argument("--out", default="artifacts/ablation")
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=[*ROWS, PRIVILEGED])
    ap.add_argument("--steps", type=int, default=600, help="optimizer steps per member (fixed budget)")
    ap.add_argument("--policy-samples", type=int, default=8, help="base-policy samples per window for negatives")
    ap.add_argument("--rephrased", type=int, default=None, help="override every row's samples under rephrases")
    ap.add_argument("--set-negatives", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="override NegativesConfig fields of rows that use negatives, e.g. rank_weight=3 policy=16")
    ap.add_argument("--extra-data", nargs="*", default=[], metavar="LEROBOT_ROOT",
                    help="more training-mix datasets (e.g. policy-driven, expert-labelled: cover data generate "
                         "--driver) added to the demo's training windows before the split")
    ap.add_argument("--train-data", default="", metavar="LEROBOT_ROOT",
                    help="read the demo's training windows again from this dataset: the same episodes regenerated "
                         "(cover data generate with the demo's seed and perturbation) with labels the demo's copy "
                         "lacks, e.g. which task each counterfactual chunk is for (--mirror); checked to match")
    ap.add_argument("--mirror", type=float, default=0.0,
                    help="every row: share of each batch's rows whose mirrored pair joins it (NegativesConfig.mirror: "
                         "the counterfactual chunk as the positive under the instruction naming its task)")
    ap.add_argument("--batch-size", type=int, default=0,
                    help="every row: pairs per step instead of the row's own (the paper's batch axis, e.g. 1024 for "
                         "the tower row on --extra-data); 0 = the row's")
    ap.add_argument("--history-dropout", type=float, default=0.0,
                    help="every row: share of training pairs whose action history is masked (TrainConfig.history_dropout)")
    ap.add_argument("--proprio", action="store_true",
                    help="every row: the verifier's context also reads the proprio state (VerifierConfig.state_dim)")
    ap.add_argument("--visited-episodes", type=int, default=10,
                    help="base-policy rollouts per red-team task for the visited-state G (0 = skip)")
    ap.add_argument("--closed-loop-episodes", type=int, default=0, help="> 0: rollouts per (row, task, seed)")
    ap.add_argument("--closed-loop-rows", nargs="+", default=["base", "base+cover"],
                    help="closed-loop rows run with each ablation row's verifier (cover.eval.agents.ROW_SPECS)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cover.ensemble import load_verifier
    from cover.eval.stages.verifier import split_for_verifier, with_state
    from cover.training.trainer import train_verifier

    manifest = load_manifest(args.demo)
    if manifest.get("data", {}).get("source", {}).get("kind") == "simpler" and args.visited_episodes:
        raise SystemExit("the visited-state G rolls the embedded suite's expert; on a SIMPLER demo pass --visited-episodes 0")
    state = state_from_manifest(manifest, args.demo)
    tower_dir = manifest.get("tower", {}).get("dir", "")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demo_cfg = json.loads((Path(args.demo) / "demo_config.json").read_text())
    split_cfg = DemoConfig(verifier_split=demo_cfg.get("verifier_split", "template"), seed=args.seed)
    from cover.data.windows import concat_windows

    windows = state.train
    if args.train_data:
        windows = same_windows(state.train, args.train_data)
    if state.verifier_extra is not None:  # the demo's verifier trained on more episodes: so does every row
        windows = concat_windows([windows, state.verifier_extra])
    if args.extra_data:
        from cover.data.lerobot import load_windows
        from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

        extra = []
        for root in args.extra_data:
            part = load_windows(root, DEFAULT_HISTORY, DEFAULT_CHUNK)
            # the training mix is combinatorial: a template the demo's data never drew has no bank rephrases
            known = part.of_templates(state.train.tasks)
            print(f"{root}: {len(part)} windows, {len(known)} of templates the demo's bank rephrases")
            extra.append(known)
        windows = concat_windows([windows, *extra])
    train, val = split_for_verifier(split_cfg, windows)  # the demo's own split rule
    policy = load_policy(manifest, "base")
    visited = visited_states(policy, out, args) if args.visited_episodes else None
    results = []
    for name, settings in row_configs(args.rows):
        if settings["tower"] and not tower_dir:
            raise SystemExit(f"row {name} needs the demo's pretrained tower; {args.demo} has none (tower_preset '')")
        if args.rephrased is not None:
            settings["rephrased"] = args.rephrased
        if args.batch_size:
            settings["batch_size"] = args.batch_size
        settings["history_dropout"] = args.history_dropout
        settings["proprio"] = args.proprio
        if args.set_negatives and settings["negatives"].total:
            settings["negatives"] = override(settings["negatives"], args.set_negatives)
        if args.mirror:
            settings["negatives"] = dataclasses.replace(settings["negatives"], mirror=args.mirror)
        samples = None
        if settings["negatives"].policy:
            samples = policy_samples(policy, train, state.bank, args, settings["rephrased"], out)
        cfg = train_config(settings, args.steps, tower_dir, out / "feature_cache", args.seed)
        if settings["proprio"]:
            cfg = with_state(cfg, train)
        t0 = time.perf_counter()
        if name == PRIVILEGED:
            from cover.eval.privileged import PrivilegedVerifier, train_privileged

            res = train_privileged(cfg, train, val, state.bank, out / name, policy_samples=samples)
            verifier = PrivilegedVerifier(res.verifier_dir, [state.heldout])
        else:
            res = train_verifier(cfg, train, val, state.bank, out / name, policy_samples=samples)
            verifier = load_verifier(res.verifier_dir).eval()
        t_train = time.perf_counter() - t0
        ocfg = dataclasses.replace(off.FULL, max_policy_queries=150, seed=args.seed)
        phr = heldout_instructions(state.heldout, state.heldout_phrasings, args.seed + 3)
        r = off.evaluate_offline(verifier, state.heldout, ocfg, phr, policy, same_scene=SAME_SCENE_POOL)
        templates = off.evaluate_offline(verifier, state.heldout, ocfg)["top1_retrieval"]
        row = {
            "row": name,
            "settings": {k: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v) for k, v in settings.items()},
            "val_top1_template_heldout": res.val_top1,
            "top1_64_templates": templates,
            "top1_64_phrasings": r["top1_retrieval"],
            "same_scene_top1": r["same_scene"]["top1"],
            "same_scene_pool": r["same_scene"]["mean_pool"],
            "same_scene_pairwise": r["same_scene"]["pairwise"],
            "gap_closure_16": r["candidates"]["gap_closure"][16],
            "rmse": {"selected": r["candidates"]["selected"], "oracle": r["candidates"]["oracle"]},
            "train_seconds": t_train,
            "steps": args.steps,
        }
        if visited is not None and name != PRIVILEGED:
            from cover.eval.visited import evaluate_visited

            row["visited"] = {h: evaluate_visited(verifier, visited, h, boot=300, seed=args.seed)
                              for h in ("executed", "none")}
        if args.closed_loop_episodes and name != PRIVILEGED:
            row["closed_loop"] = closed_loop_row(manifest, res.verifier_dir, out / name / "closed_loop", args)
        results.append(row)
        (out / "ablation.json").write_text(json.dumps(results, indent=2))
        print_row(row)
    print_table(results)


def same_windows(demo: Any, root: str) -> Any:
    """The demo's training windows as read from `root`, which must hold the same episodes (same windows, chunks,
    frames and templates): a regenerated copy that carries more labels."""
    from cover.data.lerobot import load_windows
    from cover.types import DEFAULT_CHUNK, DEFAULT_HISTORY

    again = load_windows(root, DEFAULT_HISTORY, DEFAULT_CHUNK)
    same = (len(again) == len(demo) and again.tasks == demo.tasks and np.array_equal(again.chunks, demo.chunks)
            and np.array_equal(again.task_index, demo.task_index) and np.array_equal(again.images, demo.images))
    if not same:
        raise SystemExit(f"--train-data {root} does not hold the demo's training episodes ({len(again)} windows "
                         f"against {len(demo)}): regenerate it with the demo's seed, episode count and perturbation")
    return again


def visited_states(policy: Any, out: Path, args: argparse.Namespace) -> Any:
    """The base policy's own states under the packaged red-team set (K = 8, M = 5), collected once per folder."""
    from cover.eval.agents import load_redteam_instructions, redteam_plan
    from cover.eval.visited import VisitedConfig, VisitedStates, collect_visited

    path = out / f"visited_{args.visited_episodes}.npz"
    if path.is_file():
        kept = VisitedStates.load(path)
        if kept.states is not None:  # files recorded before states were kept are collected again
            return kept
    tasks = sorted(load_redteam_instructions())
    instructions, rephrases, _ = redteam_plan(tasks)
    t0 = time.perf_counter()
    states = collect_visited(policy, {t: instructions[t][0] for t in tasks}, rephrases,
                             VisitedConfig(episodes=args.visited_episodes, seed=args.seed))
    print(f"visited states: {len(states)} decisions of {args.visited_episodes} base rollouts per task "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    states.save(path)
    return states


def override(negatives: Any, pairs: list[str]) -> Any:
    """NegativesConfig with FIELD=VALUE overrides (typed from the field's default)."""
    changes = {}
    for pair in pairs:
        field, _, value = pair.partition("=")
        if not hasattr(negatives, field) or not value:
            raise SystemExit(f"--set-negatives {pair!r}: expected FIELD=VALUE with a NegativesConfig field")
        changes[field] = type(getattr(negatives, field))(value)
    return dataclasses.replace(negatives, **changes)


def policy_samples(policy: Any, train: Any, bank: Any, args: argparse.Namespace, rephrased: int, out: Path) -> np.ndarray:
    """The base policy's samples at the training windows (`rephrased` of them under bank rephrases), cached."""
    # keyed by what decides the training windows (split seed, extra data): a cached file of the right shape from
    # another split would otherwise be taken for this one
    import hashlib

    extra = "_" + hashlib.sha256("\n".join(args.extra_data).encode()).hexdigest()[:8] if args.extra_data else ""
    path = out / f"policy_samples_{args.policy_samples}_r{rephrased}_seed{args.seed}{extra}.npy"
    if path.is_file() and np.load(path, mmap_mode="r").shape[:2] == (len(train), args.policy_samples):
        return np.load(path)
    samples = sample_policy_chunks(
        policy, train, args.policy_samples, seed=args.seed + 5, rephrases=bank, rephrased=rephrased
    )
    np.save(path, samples)
    return samples


def closed_loop_row(manifest: dict[str, Any], verifier_dir: str, folder: Path, args: argparse.Namespace) -> dict[str, Any]:
    """base and base + CoVer on the red-team set, paired (same layouts and seeds for every ablation row)."""
    from cover.eval import closed_loop as cl
    from cover.eval.stages.closed_loop import closed_loop_from_manifest

    m = {**manifest, "verifier": {**manifest.get("verifier", {}), "dir": verifier_dir}}
    # the demo's own tasks: the embedded suite's seven, or the simpler presets' simpler/... ones
    tasks = json.loads((Path(args.demo) / "demo_config.json").read_text())["closed_loop"]["tasks"]
    cfg = dataclasses.replace(cl.FULL, rows=tuple(args.closed_loop_rows), episodes=args.closed_loop_episodes,
                              seeds=tuple(args.seeds), videos_per_cell=0, tasks=tuple(tasks))
    res = closed_loop_from_manifest(m, cfg, folder)
    return {r: {"id": v["id_avg"], "ood": v["ood_avg"]} for r, v in res["rows"].items()}


def _visited_text(r: dict[str, Any]) -> str:
    if "visited" not in r:
        return "n/a"
    return " / ".join(f"{r['visited'][h]['gap_closure']:+.2f}" for h in ("executed", "none"))


def print_row(r: dict[str, Any]) -> None:
    cl_text = ""
    if "closed_loop" in r:
        c = r["closed_loop"]
        cl_text = " | " + ", ".join(f"{k} {v['id']:.1f}/{v['ood']:.1f}" for k, v in c.items())
    print(
        f"{r['row']:<11} top-1@64 {100 * r['top1_64_templates']:5.1f}% (phrasings {100 * r['top1_64_phrasings']:5.1f}%) "
        f"same-scene {100 * r['same_scene_top1']:5.1f}% (pool {r['same_scene_pool']:.1f}) "
        f"G@16 {r['gap_closure_16']:+.2f} visited G (executed / masked h) {_visited_text(r)}  "
        f"[{r['train_seconds']:.0f} s]{cl_text}",
        flush=True,
    )


def print_table(results: list[dict[str, Any]]) -> None:
    print("\n| row | top-1 @ 64 (templates / held-out phrasings) | same-scene top-1 | G @ 16 | visited G, executed / "
          "masked h | train s |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r['row']} | {100 * r['top1_64_templates']:.1f} / {100 * r['top1_64_phrasings']:.1f} % | "
            f"{100 * r['same_scene_top1']:.1f} % (pool {r['same_scene_pool']:.1f}) | {r['gap_closure_16']:+.2f} | "
            f"{_visited_text(r)} | {r['train_seconds']:.0f} |"
        )


if __name__ == "__main__":
    main()
