"""Closed-loop rollouts per second at K×M = 40 candidates: episodes one by one vs a cell's episodes in lockstep.

One worker, one torch thread, the MuJoCo suite at 128 px. Models: the last demo's checkpoints when
artifacts/demo/manifest.json names them, else untrained models of the full demo's sizes (same FLOPs; an
untrained policy never succeeds, so every episode runs its full `--max-chunks`). Each repeat runs the same
cell (same seeds) both ways, interleaved, and checks that every episode's success, steps and decisions match.
Environments are made before timing. Prints medians over repeats and the lockstep / one-by-one ratio.

    .venv/bin/python benchmarks/closed_loop_lockstep.py                  # rows base and base+cover, 10 episodes
    .venv/bin/python benchmarks/closed_loop_lockstep.py --episodes 5 --repeats 2
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cover.eval.agents import ROW_SPECS, redteam_plan  # noqa: E402
from cover.eval.closed_loop import ClosedLoopConfig, SimEnvFactory, load_episodes, run_closed_loop  # noqa: E402
from cover.inference.verified import VerifiedPolicy, VerifyConfig  # noqa: E402
from cover.rephrase.boot import FixedRephrases  # noqa: E402


def _models() -> tuple[Any, Any, str]:
    from cover.eval.manifest import DEFAULT_OUT, MANIFEST, load_manifest, load_policy, load_verifier

    if (Path(DEFAULT_OUT) / MANIFEST).is_file():
        m = load_manifest()
        if "verifier" in m and "policies" in m:
            return load_policy(m, "base"), load_verifier(m), "the last demo's checkpoints"
    from cover.data.windows import ActionStats
    from cover.eval.demo_config import FULL
    from cover.policies.flow import FlowPolicy
    from cover.policies.training import TRAIN_PRESETS
    from latency import build_verifier  # benchmarks/latency.py: random heads of the full demo's verifier

    state_dim = int(SimEnvFactory().make("carrot_on_plate").reset(seed=0)[0]["state"].shape[0])
    config = TRAIN_PRESETS[FULL.policy_preset].policy.replace(state_dim=state_dim)
    actions = ActionStats(np.zeros(config.action_dim, np.float32), np.full(config.action_dim, 0.02, np.float32))
    states = ActionStats(np.zeros(state_dim, np.float32), np.ones(state_dim, np.float32))
    verifier, what = build_verifier("", 0, "")
    return FlowPolicy(config, actions, states), verifier.eval(), f"untrained models of the full demo's sizes ({what})"


@dataclass(frozen=True)
class _InMemoryAgents:
    """The demo's rows over models already in this process (workers = 0)."""

    policy: Any
    verifier: Any
    fixed: dict[str, list[str]]
    k: int
    m: int

    def build(self, row: str, task: str, instruction: str, seed: int) -> VerifiedPolicy:
        mode = ROW_SPECS[row][1]
        cfg = VerifyConfig(mode=mode, num_rephrases=self.k, num_samples=self.m, seed=seed, context_threads=1)
        source = FixedRephrases({instruction: self.fixed[instruction]}) if mode == "cover" else None
        return VerifiedPolicy(self.policy, self.verifier if mode != "base" else None, cfg, rephrase_source=source)


class _BuiltEnvs:
    """Environments made before the clock starts (a worker keeps its environments across a task's cells)."""

    def __init__(self, task: str, n: int) -> None:
        self.envs = [SimEnvFactory().make(task) for _ in range(n)]
        self.next = 0

    def make(self, task: str) -> Any:
        env = self.envs[self.next % len(self.envs)]
        self.next += 1
        return env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=["base", "base+cover"])
    ap.add_argument("--task", default="carrot_on_plate")
    ap.add_argument("--episodes", type=int, default=10, help="episodes of the cell (lockstep batch)")
    ap.add_argument("--max-chunks", type=int, default=13, help="chunk decisions per episode (13 x 4 steps ~ 50)")
    ap.add_argument("--num-rephrases", type=int, default=8)
    ap.add_argument("--num-samples", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy, verifier, what = _models()
    instructions, fixed, _ = redteam_plan([args.task])
    agents = _InMemoryAgents(policy, verifier, fixed, args.num_rephrases, args.num_samples)
    print(f"models: {what}; one worker, one torch thread; task {args.task}, {args.episodes} episodes x "
          f"{args.max_chunks} chunks, K x M = {args.num_rephrases} x {args.num_samples}")
    envs = _BuiltEnvs(args.task, args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        for row in args.rows:
            rates: dict[bool, list[float]] = {False: [], True: []}
            decisions: dict[bool, list[float]] = {False: [], True: []}
            mismatched = 0
            for r in range(args.repeats):
                seen = {}
                for lockstep in (False, True):
                    cfg = ClosedLoopConfig(rows=(row,), tasks=(args.task,), episodes=args.episodes, seeds=(0,),
                                           workers=0, videos_per_cell=0, max_chunks=args.max_chunks,
                                           lockstep=lockstep)
                    out = Path(tmp) / f"{row}-{r}-{lockstep}"
                    envs.next = 0
                    t0 = time.perf_counter()
                    run_closed_loop(cfg, agents, instructions, out, env_factory=envs)
                    wall = time.perf_counter() - t0
                    eps = load_episodes(out / "episodes.jsonl")
                    rates[lockstep].append(len(eps) / wall)
                    decisions[lockstep].append(sum(e.decisions for e in eps) / wall)
                    seen[lockstep] = [(e.success, e.steps, e.decisions) for e in eps]
                mismatched += sum(a != b for a, b in zip(seen[False], seen[True]))
            seq, lock = statistics.median(rates[False]), statistics.median(rates[True])
            print(f"{row:>12}: one by one {seq:6.3f} rollouts/s ({statistics.median(decisions[False]):6.2f} "
                  f"decisions/s) | lockstep {lock:6.3f} rollouts/s ({statistics.median(decisions[True]):6.2f} "
                  f"decisions/s) | ratio {lock / seq:5.2f}x | episodes differing {mismatched}/"
                  f"{args.repeats * args.episodes}")


if __name__ == "__main__":
    main()
