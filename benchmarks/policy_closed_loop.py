"""Base-policy closed-loop success: train a FlowPolicy within a time budget, then roll it on the ID tasks.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/policy_closed_loop.py --data DIR [--preset default]
     [--episodes 10] [--threads 2] [--ckpt DIR (skip training, evaluate this checkpoint)]
     [--policy-set keypoints=32 coord_conv=True width=64 depth=2 mlp_ratio=2 aux_head=True] [--train-set ema_decay=0.99]

DIR is a LeRobot dataset from `cover data generate --out DIR --episodes N`. Each ID task is rolled `--episodes`
times with its template instruction (the plain "π0" row), the whole chunk executed open-loop as in
`cover.eval.closed_loop`. Prints the training time, held-out action MSE (overall and per action dimension) and
the success rate per task, plus the machine's load average so shared-CPU runs can be read in context.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import cover.sim  # noqa: E402,F401  (registers the gymnasium ids)
from cover.data.lerobot import load_windows  # noqa: E402
from cover.eval.closed_loop import layout_seed, run_episode  # noqa: E402
from cover.policies.agent import PolicyAgent  # noqa: E402
from cover.policies.flow import FlowPolicy  # noqa: E402
from cover.policies.training import TRAIN_PRESETS, train_policy  # noqa: E402
from cover.sim.tasks import EVAL_TASKS, gym_id  # noqa: E402


def per_dim_mse(policy: FlowPolicy, data, n: int = 256, seed: int = 0) -> np.ndarray:
    """(A,) held-out normalised MSE per action dimension (one sampled chunk per window)."""
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(len(data), size=min(n, len(data)), replace=False))
    pred = policy.sample_chunks(
        torch.from_numpy(data.images[rows]),
        torch.from_numpy(data.states[rows]),
        [data.instruction(i) for i in rows],
        generator=torch.Generator().manual_seed(seed),
    ).numpy()
    mask = data.chunk_mask[rows][..., None]
    err = ((pred - data.chunks[rows]) / policy.action_stats.std) ** 2 * mask
    return err.sum((0, 1)) / mask.sum()


def parse_overrides(items: list[str]) -> dict:
    """["width=64", "coord_conv=True"] -> {"width": 64, "coord_conv": True} (values as Python literals)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"override {item!r} must be key=value")
        out[key] = ast.literal_eval(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="default", choices=sorted(TRAIN_PRESETS))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=10, help="closed-loop episodes per ID task")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ckpt", default=None, help="evaluate this checkpoint instead of training")
    ap.add_argument("--out", default=None, help="where to save the trained checkpoint")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument(
        "--policy-set", nargs="*", default=[], help="PolicyConfig overrides, e.g. keypoints=32 width=64"
    )
    ap.add_argument(
        "--train-set", nargs="*", default=[], help="PolicyTrainConfig overrides, e.g. ema_decay=0.99"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"load average before: {os.getloadavg()}")
    data = load_windows(args.data, history=6, chunk=4)
    episodes = len(np.unique(data.episode))
    print(f"dataset: {len(data)} frames, {episodes} episodes")
    if args.ckpt:
        policy = FlowPolicy.from_pretrained(args.ckpt)
        val = data.split_by_episode(0.1, seed=0)[1]
    else:
        cfg = TRAIN_PRESETS[args.preset]
        changes = {"num_threads": args.threads}
        if args.steps is not None:
            changes["steps"] = args.steps
        changes.update(parse_overrides(args.train_set))
        cfg = dataclasses.replace(
            cfg, policy=cfg.policy.replace(**parse_overrides(args.policy_set)), **changes
        )
        out = args.out or tempfile.mkdtemp(prefix="policy_cl_")
        res = train_policy(cfg, data, out)
        print(
            f"trained {res.steps} steps in {res.seconds:.0f} s, "
            f"{res.num_parameters} params, final loss {res.final_loss:.4f}, held-out MSE {res.val_mse:.3f}, "
            f"held-out keypoint error {res.val_keypoint_error:.3f}, goal error {res.val_goal_error_m:.3f} m -> {out}"
        )
        policy = FlowPolicy.from_pretrained(out)
        val = data.split_by_episode(cfg.val_fraction, seed=cfg.seed)[1]
    print("held-out normalised MSE per action dim:", np.round(per_dim_mse(policy, val), 3).tolist())
    agent = PolicyAgent(policy, seed=args.seed)
    rates = []
    start = time.perf_counter()
    for task in (t for t in EVAL_TASKS if not t.ood):
        env = gym.make(gym_id(task.id))
        wins = [
            run_episode(agent, env, task.instruction, layout_seed(args.seed, e))[0]
            for e in range(args.episodes)
        ]
        env.close()
        rates.append(float(np.mean(wins)))
        print(f"  {task.id:24s} success {sum(wins)}/{len(wins)} = {rates[-1]:.2f}")
    print(
        f"ID mean success {np.mean(rates):.2f} over {args.episodes} episodes/task "
        f"({time.perf_counter() - start:.0f} s rollouts); load average after: {os.getloadavg()}"
    )


if __name__ == "__main__":
    main()
