"""The `cover` command: a thin dispatcher. Each verb lives next to the library code it drives.

Every entry maps a command path to `module:function`; the function takes the remaining argv,
parses its own frozen config with tyro and calls one library function.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("train", "verifier"): ("cover.training.cli:train_verifier", "train a CoVer verifier (or an ensemble)"),
    ("train", "pool-verifiers"): ("cover.training.cli:pool_verifiers", "pool the heads of several trained verifiers into one ensemble"),
    ("train", "tower"): ("cover.backbones.cli:train_tower", "pretrain the embedded image tower on object labels"),
    ("train", "policy"): ("cover.policies.cli:train_policy", "train the embedded flow-matching base policy"),
    ("sim", "expert"): ("cover.sim.cli:expert", "run the scripted expert on a task and print its success rate"),
    ("sim", "render"): ("cover.sim.cli:render", "render rollout videos and the task-suite grid image"),
    ("sim", "simpler-assets"): ("cover.sim.cli:simpler_assets", "lay out ManiSkill's SIMPLER asset tree from a SIMPLER checkout"),
    ("data", "generate"): ("cover.data.cli:generate", "generate expert demonstrations as a LeRobot v3.0 dataset"),
    ("data", "visited"): ("cover.data.cli:visited", "record a base policy's own training-mix states for verifier training"),
    ("data", "rephrase-bank"): ("cover.rephrase.cli:build_bank", "build and curate the offline rephrase bank"),
    ("eval", "offline"): ("cover.eval.cli:offline", "offline verifier metrics (retrieval, P/R/F1, RMSE)"),
    ("eval", "scaling"): ("cover.eval.cli:scaling", "test-time scaling analysis: oracle NRMSE vs k and FLOPs"),
    ("eval", "closed-loop"): ("cover.eval.cli:closed_loop", "closed-loop success under red-team instructions"),
    ("eval", "pair"): ("cover.eval.cli:pair", "pair two closed-loop runs over the layouts both ran (paired intervals)"),
    ("eval", "sweeps"): ("cover.eval.cli:sweeps", "verifier scaling sweeps: rephrases, size, batch, epochs, ensemble"),
    ("serve",): ("cover.serving.cli:serve", "serve a base or verified policy over the openpi websocket protocol"),
    ("demo",): ("cover.eval.demo:main", "the main job: data -> policies -> verifier -> metrics -> report"),
}


def _usage() -> str:
    lines = ["usage: cover <command> [options]   (cover <command> --help for options)", "", "commands:"]
    for path, (_, help_text) in COMMANDS.items():
        lines.append(f"  {' '.join(path):<22} {help_text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    for path, (target, _) in sorted(COMMANDS.items(), key=lambda kv: -len(kv[0])):
        if tuple(argv[: len(path)]) == path:
            module_name, func_name = target.split(":")
            func = getattr(importlib.import_module(module_name), func_name)
            sys.argv[0] = "cover " + " ".join(path)  # usage lines read "cover train verifier ...", not the script path
            func(argv[len(path) :])
            return
    print(_usage(), file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
    raise SystemExit(0 if not argv or argv[0] in ("-h", "--help") else 2)


if __name__ == "__main__":
    main()
