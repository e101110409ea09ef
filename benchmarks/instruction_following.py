"""Does a verifier's choice of object follow the instruction? The swap test on a finished demo's held-out windows.

CoVer picks the rephrase whose candidates score best against the user's instruction (paper §3.3, Alg. 2), so on
an OOD scene it can steer the policy away from the distractor only if its scores depend on which object the
instruction names. For every evaluation task whose scene holds exactly one other graspable object (so the stored
counterfactual chunk c = 0, the expert's chunk from the same state toward that object, has a known object), on the
demo's held-out windows of unseen layouts (`cover.eval.offline.instruction_following`):
  named      share of windows where the true chunk (toward the target) beats the counterfactual under the task's
             template, which names the target;
  swapped    share where the counterfactual beats the true chunk under the template naming the other object;
  following  their mean: 1.0 goes where the instruction says, 0.5 ignores it.
Each with the window's executed history and with it masked (the first decision of an episode has none).
Beside them two mean score margins, m = s(true) − s(counterfactual): prior, (m_named + m_swapped) / 2, what the
verifier prefers whatever the words; sensitivity, m_named − m_swapped, how far the words move it toward the
object they name (< 0: against them).
With `--red-team`, "named" is scored under the task's packaged red-team instruction, the words CoVer scores
every candidate against, instead of its template.

With `--train-mix ROOT ...` (LeRobot datasets whose counterfactual chunks record their task: `cover data
generate` since `action.counterfactual_objects`) it runs instead on the training-mix templates the demo's split
rule holds out of verifier training (`split_for_verifier`, `--split-seed`), hundreds of episodes, for both
counterfactual kinds: c = 0 another graspable object onto the same receiver, c = 1 the same object onto another
receiver (else a second other object). Pass the roots the verifier was trained on, in the order
`benchmarks/verifier_ablation.py` joined them (`--train-data` first, then `--extra-data`), so the split is its.
`--held-out-templates` does the same on the demo's own verifier data (its training demos, then the verifier's
extra demos: `DemoConfig.verifier_extra_episodes`), the split the demo's verifier trained with.

On a SIMPLER demo recorded with `--simpler-scene-labels` the default run takes every held-out task whose scene
holds another object or receiver (the OOD variants), with SIMPLER's instruction templates.

With `--fresh ROOT` (a training-mix dataset no verifier trained on, e.g. `cover data generate --seed 50000
--confusers 1 --counterfactual-pick category`) it runs on all of ROOT's windows, c = 0, one row per (target,
other object) pair of one category (the OOD tasks' kind of pair: the Red Bull and the Coke can) and one row for
all other pairs, each split by whether the demo's verifier trained on the window's template: do the words tell
the two objects apart on scenes of the training distribution, where the OOD scenes say they do not?

    .venv/bin/python benchmarks/instruction_following.py --demo artifacts/demo \\
        [--verifier artifacts/demo/verifier/verifier other/verifier ...] [--out following.json] \\
        [--train-mix regenerated_train extra_a extra_b --split-seed 0 | --held-out-templates | --fresh ROOT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def one_distractor_tasks(tasks: list[str]) -> dict[str, tuple[str, str]]:
    """{task: (template, the template naming the scene's one other graspable object)} of the tasks that have one."""
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import get_task, instruction_for

    out = {}
    for task in tasks:
        spec = get_task(task)
        others = [d for d in spec.distractors if OBJECTS[d].kind == "object"]
        if len(others) == 1:
            out[task] = (spec.instruction, instruction_for(others[0], spec.receptacle))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", default="artifacts/demo", help="a finished demo's output folder (held-out windows)")
    ap.add_argument("--verifier", nargs="+", default=[], help="verifier folders (default: the demo's)")
    ap.add_argument("--out", default="", help="write the numbers as JSON here")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train-mix", nargs="*", default=[], metavar="LEROBOT_ROOT",
                    help="run on the held-out templates of these training-mix datasets instead (see above)")
    ap.add_argument("--held-out-templates", action="store_true",
                    help="run on the held-out templates of the demo's own verifier data (training demos and the "
                         "verifier's extra demos); --train-mix names other datasets instead")
    ap.add_argument("--split-seed", type=int, default=0, help="with --train-mix: the verifier's split seed")
    ap.add_argument("--fresh", default="", metavar="LEROBOT_ROOT",
                    help="run on every window of this unseen training-mix dataset, per same-category pair (above)")
    ap.add_argument("--min-windows", type=int, default=40, help="with --fresh: the fewest windows a pair row needs")
    ap.add_argument("--receivers", nargs="*", default=[], metavar="RECEIVER",
                    help="also score each OOD pair under the templates putting both objects on these receivers "
                         "(catalogue names, e.g. green_plate towel): the same scenes and chunks, other words")
    ap.add_argument("--red-team", action="store_true",
                    help="'named' under the task's packaged red-team instruction (what CoVer scores against) "
                         "instead of its template; 'swapped' stays the template naming the other object")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.fresh:
        fresh_pairs(args)
        return
    if args.train_mix or args.held_out_templates:
        held_out_templates(args)
        return

    from cover.ensemble import load_verifier
    from cover.eval.manifest import load_manifest, state_from_manifest
    from cover.eval.report import ID_TASKS, OOD_TASKS

    manifest = load_manifest(args.demo)
    state = state_from_manifest(manifest, args.demo)
    held = state.heldout
    if manifest.get("data", {}).get("source", {}).get("kind") == "simpler":
        simpler_heldout(args, manifest, held)
        return
    templates = np.asarray(held.tasks)[held.task_index]
    tasks = one_distractor_tasks(list(ID_TASKS + OOD_TASKS))
    if not tasks:
        raise SystemExit("no evaluation task has exactly one other graspable object")
    verifiers = args.verifier or [manifest["verifier"]["dir"]]
    results: dict[str, dict] = {}
    print("| verifier | task | windows | with history: named / swapped / following (prior, sensitivity) | history masked: named / swapped / following (prior, sensitivity) |")
    print("|---|---|---|---|---|")
    said = {}
    if args.red_team:
        from cover.eval.agents import load_redteam_instructions

        redteam = load_redteam_instructions()
        said = {task: redteam[task]["red_team"] for task in tasks if task in redteam}
    for vdir in verifiers:
        verifier = load_verifier(vdir).eval()
        results[vdir] = {}
        for task, (template, swapped) in tasks.items():
            sub = held.subset(np.flatnonzero(templates == template))
            named = said.get(task, template)
            row, cells = following_row(verifier, sub, [named] * len(sub), [swapped] * len(sub), 0)
            results[vdir][task] = row
            print(f"| {vdir} | {task} | {row['history']['windows']} | {cells} |", flush=True)
            for receiver in args.receivers:
                pair = receiver_pair(task, receiver)
                row, cells = following_row(verifier, sub, [pair[0]] * len(sub), [pair[1]] * len(sub), 0)
                results[vdir][f"{task} @ {receiver}"] = row
                print(f"| {vdir} | {task}: '{pair[0]}' / '{pair[1]}' | {row['history']['windows']} | {cells} |",
                      flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


def receiver_pair(task: str, receiver: str) -> tuple[str, str]:
    """(target, the scene's other graspable object) put on `receiver`, as templates: the words change, the
    chunks scored (toward the task's own receiver) do not."""
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import get_task, instruction_for

    if receiver not in OBJECTS or not OBJECTS[receiver].is_receiver:
        raise SystemExit(f"--receivers: {receiver!r} is not a receiver of the catalogue; choose from "
                         f"{sorted(n for n, o in OBJECTS.items() if o.is_receiver)}")
    spec = get_task(task)
    other = next(d for d in spec.distractors if OBJECTS[d].kind == "object")
    return instruction_for(spec.target, receiver), instruction_for(other, receiver)


def following_row(verifier, sub, named: list[str], swapped: list[str], c: int) -> tuple[dict, str]:
    """The swap test of counterfactual `c` on windows `sub`, with the history and with it masked, and its table
    cells (named / swapped / following, each way)."""
    from cover.eval.offline import instruction_following

    row = {h: instruction_following(verifier, sub, named, swapped, counterfactual=c, history=h == "history")
           for h in ("history", "masked")}
    cells = " | ".join(f"{100 * row[h]['named']:.1f} / {100 * row[h]['swapped']:.1f} / "
                       f"{100 * row[h]['following']:.1f} % ({row[h]['prior']:+.3f}, {row[h]['sensitivity']:+.3f})"
                       for h in ("history", "masked"))
    return row, cells


def simpler_heldout(args: argparse.Namespace, manifest: dict, held) -> None:
    """The swap test on a SIMPLER demo's held-out windows (the seven tasks' own configurations, recorded with
    `--simpler-scene-labels`): per task and counterfactual kind, the task's instruction against the one naming
    the counterfactual's task (`counterfactual_instructions`, SIMPLER's catalogue), where the scene offers one:
    the OOD scenes' distractors (the green block, the carrot: another object; the towel: another receiver)."""
    from cover.ensemble import load_verifier
    from cover.training.negatives import counterfactual_instructions

    if held.counterfactual_objects is None:
        raise SystemExit(f"{args.demo}'s held-out windows carry no counterfactual tasks: run the demo with "
                         "--simpler-scene-labels")
    said = counterfactual_instructions(held)
    templates = np.asarray(held.tasks)[held.task_index]
    results: dict[str, dict] = {}
    print("| verifier | template | counterfactual | windows | with history: named / swapped / following (prior, sensitivity) | "
          "history masked: named / swapped / following (prior, sensitivity) |")
    print("|---|---|---|---|---|---|")
    for vdir in args.verifier or [manifest["verifier"]["dir"]]:
        verifier = load_verifier(vdir).eval()
        results[vdir] = {}
        for template in sorted(set(templates)):
            for c, kind in enumerate(("other object", "other receiver")):
                keep = np.flatnonzero((templates == template) & np.array([row[c] is not None for row in said]))
                if not len(keep):
                    continue
                sub = held.subset(keep)
                named, swapped = [template] * len(sub), [said[k][c] for k in keep]
                row, cells = following_row(verifier, sub, named, swapped, c)
                results[vdir][f"{template} / {kind}"] = row
                print(f"| {vdir} | {template} | {kind}: {swapped[0]!r} | {row['history']['windows']} | {cells} |",
                      flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


def compare_to_first(results: dict[str, dict]) -> None:
    """Each verifier's "following" minus the first one's, per episode (the same episodes for all), with a paired
    bootstrap 95 % interval over episodes (windows of one episode are not independent)."""
    from cover.eval.stats import bootstrap_interval

    names = list(results)
    for vdir in names[1:]:
        for kind, row in results[vdir].items():
            for h in ("history", "masked"):
                a, b = row[h]["per_episode"], results[names[0]][kind][h]["per_episode"]
                if a["episode"] != b["episode"]:
                    raise SystemExit("the verifiers were scored on different episodes; nothing to pair")
                iv = bootstrap_interval([a["following"]], [b["following"]]).scaled(100.0)
                sig = "" if iv.low > 0 or iv.high < 0 else " (not significant)"
                print(f"{vdir} − {names[0]}, {kind}, {h}: following {iv.estimate:+.1f} [{iv.low:+.1f}, "
                      f"{iv.high:+.1f}] points per episode{sig}")


def held_out_templates(args: argparse.Namespace) -> None:
    """The swap test on the training-mix templates no verifier row trained on, c = 0 and c = 1."""
    from cover.data.lerobot import load_windows
    from cover.data.windows import concat_windows
    from cover.ensemble import load_verifier
    from cover.eval.demo_config import DemoConfig
    from cover.eval.manifest import load_manifest, state_from_manifest, verifier_windows
    from cover.eval.stages.verifier import split_for_verifier
    from cover.training.negatives import counterfactual_instructions

    manifest = load_manifest(args.demo)
    state = state_from_manifest(manifest, args.demo)
    if args.train_mix:
        parts = [load_windows(args.train_mix[0])]
        for root in args.train_mix[1:]:  # as verifier_ablation.py --extra-data: templates the demo's bank rephrases
            parts.append(load_windows(root).of_templates(state.train.tasks))
        windows = concat_windows(parts)
    else:
        windows = verifier_windows(state)
    split = json.loads((Path(args.demo) / "demo_config.json").read_text()).get("verifier_split", "template")
    _, val = split_for_verifier(DemoConfig(verifier_split=split, seed=args.split_seed), windows)
    named_all = counterfactual_instructions(val)
    results: dict[str, dict] = {}
    print("| verifier | counterfactual | windows (episodes) | with history: named / swapped / following (prior, sensitivity) | "
          "history masked: named / swapped / following (prior, sensitivity) |")
    print("|---|---|---|---|---|")
    for vdir in args.verifier or [manifest["verifier"]["dir"]]:
        verifier = load_verifier(vdir).eval()
        results[vdir] = {}
        for c, kind in enumerate(("other object", "other receiver")):
            keep = np.flatnonzero([row[c] is not None for row in named_all])
            if not len(keep):  # e.g. SIMPLER's training scenes: one distractor, never another receiver
                print(f"| {vdir} | {kind} | 0 | – | – |")
                continue
            sub = val.subset(keep)
            named, swapped = [sub.instruction(i) for i in range(len(sub))], [named_all[k][c] for k in keep]
            row, cells = following_row(verifier, sub, named, swapped, c)
            row["episodes"] = int(len(np.unique(sub.episode)))
            results[vdir][kind] = row
            print(f"| {vdir} | {kind} | {row['history']['windows']} ({row['episodes']}) | {cells} |", flush=True)
    compare_to_first(results)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


def fresh_pairs(args: argparse.Namespace) -> None:
    """The swap test (c = 0) on every window of an unseen dataset, per same-category (target, other object) pair,
    split by whether the demo's verifier trained on the window's template."""
    from cover.data.lerobot import load_windows
    from cover.ensemble import load_verifier
    from cover.eval.demo_config import DemoConfig
    from cover.eval.manifest import load_manifest, state_from_manifest, verifier_windows
    from cover.eval.stages.verifier import split_for_verifier
    from cover.sim.objects import OBJECTS
    from cover.sim.tasks import TRAIN_COMBINATIONS, instruction_for
    from cover.training.negatives import counterfactual_instructions

    manifest = load_manifest(args.demo)
    state = state_from_manifest(manifest, args.demo)
    split = json.loads((Path(args.demo) / "demo_config.json").read_text()).get("verifier_split", "template")
    trained, _ = split_for_verifier(DemoConfig(verifier_split=split, seed=args.split_seed), verifier_windows(state))
    trained_templates = set(trained.tasks[i] for i in np.unique(trained.task_index))
    windows = load_windows(args.fresh)
    if windows.counterfactual_objects is None:
        raise SystemExit(f"{args.fresh}: its counterfactual chunks do not say which object they head to; generate "
                         "it with this version's `cover data generate`")
    swapped_all = [row[0] for row in counterfactual_instructions(windows)]
    target_of = {instruction_for(t, r): t for t, r in TRAIN_COMBINATIONS}
    names = list(OBJECTS)
    groups: dict[tuple[str, bool], list[int]] = {}
    for w in range(len(windows)):
        if swapped_all[w] is None:
            continue
        template = windows.instruction(w)
        target, other = target_of[template], names[int(windows.counterfactual_objects[w, 0, 0])]
        pair = f"{target} vs {other}" if OBJECTS[target].category == OBJECTS[other].category else "other categories"
        groups.setdefault((pair, template in trained_templates), []).append(w)
    results: dict[str, dict] = {}
    print("| verifier | pair (target vs other object) | templates | windows (episodes) | with history: named / swapped / "
          "following (prior, sensitivity) | history masked: named / swapped / following (prior, sensitivity) |")
    print("|---|---|---|---|---|---|")
    for vdir in args.verifier or [manifest["verifier"]["dir"]]:
        verifier = load_verifier(vdir).eval()
        results[vdir] = {}
        for (pair, seen), keep in sorted(groups.items()):
            if len(keep) < args.min_windows:
                continue
            sub = windows.subset(np.asarray(keep))
            named = [sub.instruction(i) for i in range(len(sub))]
            row, cells = following_row(verifier, sub, named, [swapped_all[k] for k in keep], 0)
            row["episodes"] = int(len(np.unique(sub.episode)))
            kind = "trained" if seen else "not trained"
            results[vdir][f"{pair} ({kind})"] = row
            print(f"| {vdir} | {pair} | {kind} | {row['history']['windows']} ({row['episodes']}) | {cells} |",
                  flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
