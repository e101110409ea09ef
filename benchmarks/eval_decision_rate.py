"""Chunk decisions per second of each closed-loop row's agent, one torch thread (as in a closed-loop worker).

Uses the last demo's checkpoints (artifacts/demo/manifest.json) when present, else untrained default-size
models (same FLOPs). Prints the median latency per decision and the rate relative to the base policy.
    .venv/bin/python benchmarks/eval_decision_rate.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch


def _models():
    from cover.data.windows import ActionStats
    from cover.eval.manifest import DEFAULT_OUT, MANIFEST, load_manifest, load_policy, load_verifier

    if (Path(DEFAULT_OUT) / MANIFEST).is_file():
        m = load_manifest()
        if "verifier" in m:
            return load_policy(m, "base"), load_verifier(m), "demo checkpoints"
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.verifier import Verifier, VerifierConfig

    stats = ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32))
    policy = FlowPolicy(POLICY_PRESETS["default"].replace(state_dim=7), stats, stats)
    return policy, Verifier(VerifierConfig.preset("tiny")).eval(), "untrained default-size models"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    from cover.inference.verified import VerifiedPolicy, VerifyConfig

    policy, verifier, what = _models()
    state_dim = policy.config.state_dim
    obs = {
        "observation/image": np.zeros((128, 128, 3), np.uint8),
        "observation/state": np.zeros(state_dim, np.float32),
        "prompt": "put the carrot on the plate",
    }
    print(f"models: {what}; one torch thread")
    rows = [("base", "base", 1, 1), ("gaussian+verifier", "gaussian", 1, 1), ("cover K=8 M=5 (40)", "cover", 8, 5)]
    base_ms = None
    for name, mode, k, m in rows:
        agent = VerifiedPolicy(policy, verifier if mode != "base" else None,
                               VerifyConfig(mode=mode, num_rephrases=k, num_samples=m, context_threads=1))
        agent.reset()
        agent.infer(obs)  # boot + warm-up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            agent.infer(obs)
            times.append(1e3 * (time.perf_counter() - t0))
        agent.close()
        med = statistics.median(times)
        base_ms = base_ms or med
        print(f"{name:>22}: median {med:7.1f} ms/decision  {1e3 / med:6.2f} decisions/s  {med / base_ms:5.2f}x base latency")


if __name__ == "__main__":
    main()
