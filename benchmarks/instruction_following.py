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

    .venv/bin/python benchmarks/instruction_following.py --demo artifacts/demo \\
        [--verifier artifacts/demo/verifier/verifier other/verifier ...] [--out following.json]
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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cover.ensemble import load_verifier
    from cover.eval.manifest import load_manifest, state_from_manifest
    from cover.eval.offline import instruction_following
    from cover.eval.report import ID_TASKS, OOD_TASKS

    manifest = load_manifest(args.demo)
    state = state_from_manifest(manifest, args.demo)
    held = state.heldout
    templates = np.asarray(held.tasks)[held.task_index]
    tasks = one_distractor_tasks(list(ID_TASKS + OOD_TASKS))
    if not tasks:
        raise SystemExit("no evaluation task has exactly one other graspable object")
    verifiers = args.verifier or [manifest["verifier"]["dir"]]
    results: dict[str, dict] = {}
    print("| verifier | task | windows | with history: named / swapped / following | history masked: named / swapped / following |")
    print("|---|---|---|---|---|")
    for vdir in verifiers:
        verifier = load_verifier(vdir).eval()
        results[vdir] = {}
        for task, (named, swapped) in tasks.items():
            sub = held.subset(np.flatnonzero(templates == named))
            row = {h: instruction_following(verifier, sub, [named] * len(sub), [swapped] * len(sub), history=h == "history")
                   for h in ("history", "masked")}
            results[vdir][task] = row
            cells = " | ".join(f"{100 * r['named']:.1f} / {100 * r['swapped']:.1f} / {100 * r['following']:.1f} %"
                               for r in row.values())
            print(f"| {vdir} | {task} | {row['history']['windows']} | {cells} |", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
