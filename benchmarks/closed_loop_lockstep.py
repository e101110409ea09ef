"""Closed-loop rollouts per second at K×M = 40 candidates: episodes one by one vs a cell's episodes in lockstep.

One worker, one torch thread, the MuJoCo suite at 128 px. Models: the last demo's checkpoints when
artifacts/demo/manifest.json names them, else untrained models of the full demo's sizes (same FLOPs; an
untrained policy never succeeds, so every episode runs its full `--max-chunks`). Each repeat runs the same
cell (same seeds) both ways, interleaved, and checks that every episode's success, steps and decisions match.
Environments are made before timing. Prints medians over repeats and the lockstep / one-by-one ratio, and where
the time goes: the policy's sampling calls (timed around `sample_chunks`, with their measured FLOPs) against
everything else (simulation, rendering, the verifier, bookkeeping). Lockstep can only remove per-call overhead;
sampling time that scales with the number of candidates is arithmetic no batching removes.

    .venv/bin/python benchmarks/closed_loop_lockstep.py                  # rows base and base+cover, 10 episodes
    .venv/bin/python benchmarks/closed_loop_lockstep.py --episodes 5 --repeats 2
    .venv/bin/python benchmarks/closed_loop_lockstep.py --flow-steps 0 5 3  # also fewer Euler steps (0 = own)
    .venv/bin/python benchmarks/closed_loop_lockstep.py --flow-steps 0 5 --precision fp32 bf16  # and bf16 sampling
    .venv/bin/python benchmarks/closed_loop_lockstep.py --camera every chunk  # rendering every step vs chunk ends

With several settings (`--flow-steps` x `--precision` x `--camera`) each row is also compared with the first setting's
one-by-one rate (with `--camera every chunk`, the loop before the camera switch): fewer flow steps and bf16 are
cheaper samples, and `cover eval closed-loop --flow-steps N --bf16` measures what they cost in success; the
camera at chunk ends only skips frames no decision reads, so it costs nothing. In fp32 a lockstep batch can round differently from
one episode's (the last lines print by how much, per setting), so "episodes differing" counts how often that
changed an outcome.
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
from cover.eval.closed_loop import (  # noqa: E402
    ClosedLoopConfig,
    EveryFrame,
    SimEnvFactory,
    load_episodes,
    run_closed_loop,
)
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
    """Environments made before the clock starts (a worker keeps its environments across a task's cells).
    `every_frame`: hand them out behind `EveryFrame`."""

    def __init__(self, task: str, n: int) -> None:
        self.envs = [SimEnvFactory().make(task) for _ in range(n)]
        self.next = 0
        self.every_frame = False

    def make(self, task: str) -> Any:
        env = self.envs[self.next % len(self.envs)]
        self.next += 1
        return EveryFrame(env) if self.every_frame else env


class _SamplingTimer:
    """Wall time spent inside the policy's `sample_chunks` (an instance attribute wraps the bound method)."""

    def __init__(self, policy: Any) -> None:
        self.seconds = 0.0
        inner = policy.sample_chunks

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        policy.sample_chunks = timed

    def reset(self) -> None:
        self.seconds = 0.0


def _sampling_cost(policy: Any, rows: int, episodes: int, repeats: int = 5) -> tuple[float, float, float]:
    """(GFLOP of one K×M call, median s of one K×M call, median s of one call over `episodes` observations)."""
    from torch.utils.flop_counter import FlopCounterMode

    obs, _ = SimEnvFactory().make("carrot_on_plate").reset(seed=0)
    image = torch.as_tensor(obs["image"])[None]
    state = torch.as_tensor(obs["state"])[None]
    texts = [f"put the carrot on the plate, phrasing {k}" for k in range(rows // 5 or 1) for _ in range(5)][:rows]
    texts += [texts[-1]] * (rows - len(texts))

    def call(n: int) -> None:
        images = torch.cat([(image + e).expand(rows, -1, -1, -1) for e in range(n)])  # n distinct frames
        policy.sample_chunks(images, torch.cat([state.expand(rows, -1)] * n), texts * n,
                             generator=torch.Generator().manual_seed(0))

    with FlopCounterMode(display=False) as counter:
        call(1)
    timings = {}
    for n in (1, episodes):
        call(n)
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            call(n)
            runs.append(time.perf_counter() - t0)
        timings[n] = statistics.median(runs)
    return counter.get_total_flops() / 1e9, timings[1], timings[episodes]


def _batch_rounding(policy: Any, k: int, m: int, episodes: int) -> float:
    """Largest |difference| between chunks sampled for `episodes` observations in one call (lockstep) and the
    same rows sampled one observation per call (one by one): same inputs, same noise, K phrasings x M samples
    per observation as Alg. 2 lays them out (the policy shares each phrasing's context over its M rows)."""
    rows = k * m
    env = SimEnvFactory().make("carrot_on_plate")
    obs = [env.reset(seed=e)[0] for e in range(episodes)]
    images = torch.stack([torch.as_tensor(o["image"]) for o in obs for _ in range(rows)])
    states = torch.stack([torch.as_tensor(o["state"]) for o in obs for _ in range(rows)])
    texts = [f"put the carrot on the plate, phrasing {i}" for i in range(k) for _ in range(m)]
    noise = torch.randn(rows * episodes, policy.config.chunk_size, policy.config.action_dim,
                        generator=torch.Generator().manual_seed(0))
    together = policy.sample_chunks(images, states, texts * episodes, noise=noise)
    worst = 0.0
    for e in range(episodes):
        part = slice(rows * e, rows * (e + 1))
        alone = policy.sample_chunks(images[part], states[part], texts, noise=noise[part])
        worst = max(worst, float((alone - together[part]).abs().max()))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=["base", "base+cover"])
    ap.add_argument("--task", default="carrot_on_plate")
    ap.add_argument("--episodes", type=int, default=10, help="episodes of the cell (lockstep batch)")
    ap.add_argument("--max-chunks", type=int, default=13, help="chunk decisions per episode (13 x 4 steps ~ 50)")
    ap.add_argument("--num-rephrases", type=int, default=8)
    ap.add_argument("--num-samples", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--flow-steps", type=int, nargs="+", default=[0],
                    help="Euler steps the policy samples with, one pass per value (0 = the checkpoint's own)")
    ap.add_argument("--precision", nargs="+", choices=["fp32", "bf16"], default=["fp32"],
                    help="sampling precision, one pass per value and flow-step setting (bf16: FlowPolicy.sampling_bf16)")
    ap.add_argument("--camera", nargs="+", choices=["every", "chunk"], default=["chunk"],
                    help="render every step ('every', the loop before the camera switch) or only each chunk's last "
                         "step ('chunk', the harness's default), one pass per value")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy, verifier, what = _models()
    sampling = _SamplingTimer(policy)
    instructions, fixed, _ = redteam_plan([args.task])
    agents = _InMemoryAgents(policy, verifier, fixed, args.num_rephrases, args.num_samples)
    print(f"models: {what}; one worker, one torch thread; task {args.task}, {args.episodes} episodes x "
          f"{args.max_chunks} chunks, K x M = {args.num_rephrases} x {args.num_samples}")
    envs = _BuiltEnvs(args.task, args.episodes)
    seq_decision_s: dict[str, float] = {}
    own_steps = policy.config.num_steps
    settings = [(steps, precision, camera) for camera in args.camera for precision in args.precision
                for steps in args.flow_steps]
    # (row, setting index, lockstep) -> per-repeat rollouts/s, decisions/s, sampling share; outcomes per episode
    rates: dict[tuple[str, int, bool], list[float]] = {}
    decisions: dict[tuple[str, int, bool], list[float]] = {}
    policy_s: dict[tuple[str, int, bool], list[float]] = {}
    mismatched: dict[tuple[str, int], int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        # settings interleaved inside each repeat, so a slower minute on a shared machine hits every setting
        # alike and each repeat's ratios compare runs made minutes apart at most
        for r in range(args.repeats):
            for row in args.rows:
                for i, (steps, precision, camera) in enumerate(settings):
                    policy.config = policy.config.replace(num_steps=steps or own_steps)
                    policy.sampling_bf16 = precision == "bf16"
                    envs.every_frame = camera == "every"
                    seen = {}
                    for lockstep in (False, True):
                        cfg = ClosedLoopConfig(rows=(row,), tasks=(args.task,), episodes=args.episodes, seeds=(0,),
                                               workers=0, videos_per_cell=0, max_chunks=args.max_chunks,
                                               lockstep=lockstep)
                        out = Path(tmp) / f"{row}-{r}-{lockstep}-{steps}-{precision}-{camera}"
                        envs.next = 0
                        sampling.reset()
                        t0 = time.perf_counter()
                        run_closed_loop(cfg, agents, instructions, out, env_factory=envs)
                        wall = time.perf_counter() - t0
                        eps = load_episodes(out / "episodes.jsonl")
                        key = (row, i, lockstep)
                        rates.setdefault(key, []).append(len(eps) / wall)
                        policy_s.setdefault(key, []).append(sampling.seconds / wall)
                        decisions.setdefault(key, []).append(sum(e.decisions for e in eps) / wall)
                        seen[lockstep] = [(e.success, e.steps, e.decisions) for e in eps]
                    mismatched[(row, i)] = mismatched.get((row, i), 0) + sum(
                        a != b for a, b in zip(seen[False], seen[True])
                    )
    envs.every_frame = False
    for i, (steps, precision, camera) in enumerate(settings):
        print(f"-- {steps or own_steps} flow steps" + (" (the checkpoint's own)" if not steps else "")
              + f", {precision} sampling, camera {'every step' if camera == 'every' else 'at chunk ends'}")
        for row in args.rows:
            seq, lock = statistics.median(rates[(row, i, False)]), statistics.median(rates[(row, i, True)])
            if i == 0:
                seq_decision_s[row] = 1.0 / statistics.median(decisions[(row, 0, False)])
            print(f"{row:>12}: one by one {seq:6.3f} rollouts/s ({statistics.median(decisions[(row, i, False)]):6.2f} "
                  f"decisions/s) | lockstep {lock:6.3f} rollouts/s ({statistics.median(decisions[(row, i, True)]):6.2f} "
                  f"decisions/s) | ratio {lock / seq:5.2f}x | episodes differing {mismatched[(row, i)]}/"
                  f"{args.repeats * args.episodes}")
            print(f"{'':>12}  policy sampling: {100 * statistics.median(policy_s[(row, i, False)]):4.1f} % of the wall "
                  f"time one by one, {100 * statistics.median(policy_s[(row, i, True)]):4.1f} % in lockstep")
            if len(settings) > 1:
                base = rates[(row, 0, False)]
                one = statistics.median(a / b for a, b in zip(rates[(row, i, False)], base))
                both = [a / b for a, b in zip(rates[(row, i, True)], base)]
                print(f"{'':>12}  against the first setting one by one, median of per-repeat ratios: one by one "
                      f"{one:5.2f}x, lockstep {statistics.median(both):5.2f}x (repeats {min(both):.2f}-{max(both):.2f}x)")
    policy.config = policy.config.replace(num_steps=own_steps)
    policy.sampling_bf16 = False
    rows = args.num_rephrases * args.num_samples
    gflop, sec_1, sec_n = _sampling_cost(policy, rows, args.episodes)
    print(f"one sampling call, {rows} candidates: {gflop:.2f} GFLOP, {1e3 * sec_1:.1f} ms "
          f"({gflop / sec_1:.1f} GFLOP/s); {args.episodes} episodes' {rows * args.episodes} candidates in one call: "
          f"{1e3 * sec_n:.1f} ms = {1e3 * sec_n / args.episodes:.1f} ms per episode "
          f"({sec_1 * args.episodes / sec_n:.2f}x)")
    for steps, precision in dict.fromkeys((steps, precision) for steps, precision, _ in settings):
        policy.config = policy.config.replace(num_steps=steps or own_steps)
        policy.sampling_bf16 = precision == "bf16"
        print(f"lockstep vs one-by-one chunks, {steps or own_steps} flow steps, {precision}: max |difference| "
              f"{_batch_rounding(policy, args.num_rephrases, args.num_samples, args.episodes):.1e} (0 = bit-identical; a larger batch may take "
              f"other BLAS kernels, and their rounding can flip an outcome: 'episodes differing')")
    policy.config = policy.config.replace(num_steps=own_steps)
    policy.sampling_bf16 = False
    for row, seconds in seq_decision_s.items():
        if ROW_SPECS[row][1] == "cover":  # rows that sample K x M candidates
            print(f"{row}: a decision one by one takes {1e3 * seconds:.1f} ms; if everything but the batched "
                  f"sampling arithmetic ({1e3 * sec_n / args.episodes:.1f} ms per episode) cost nothing, lockstep "
                  f"could reach at most {seconds * args.episodes / sec_n:.2f}x")


if __name__ == "__main__":
    main()
