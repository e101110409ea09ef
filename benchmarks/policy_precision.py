"""FlowPolicy sampling at lower precision: fp32 against bf16 autocast and int8 dynamic quantisation.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/policy_precision.py [--policy artifacts/demo/policies/base]
     [--episodes 10] [--repeats 7] [--threads 1]

One lockstep chunk boundary of the closed loop: `--episodes` first frames of the embedded suite's carrot task
(the closed loop's layout seeds), each with the packaged red-team instruction's K = 8 phrasings × M = 5 samples,
all in one `sample_chunks` call with fixed noise. For each precision it prints the median wall time over
`--repeats` calls, the ratio to fp32, and how far the chunks move from fp32's under the same noise: RMSE of the
normalised actions and the share of gripper commands that flip (open vs closed at 0.5). A precision only helps
if it is faster AND the chunks stay put; the closed loop would have to confirm any that pass.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cover.eval.agents import redteam_entry  # noqa: E402
from cover.eval.closed_loop import SimEnvFactory, layout_seed  # noqa: E402
from cover.policies.flow import FlowPolicy  # noqa: E402
from cover.sim.env import GRIPPER_CLOSED_BELOW  # noqa: E402


def _median_ms(fn, repeats: int) -> tuple[float, torch.Tensor]:
    out = fn()  # warm-up (and the output compared below)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="artifacts/demo/policies/base", help="FlowPolicy checkpoint folder")
    ap.add_argument("--task", default="carrot_on_plate")
    ap.add_argument("--episodes", type=int, default=10, help="observations in the one lockstep call")
    ap.add_argument("--samples", type=int, default=5, help="M per phrasing")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    policy = FlowPolicy.from_pretrained(args.policy)
    entry = redteam_entry(args.task)
    phrasings = [entry["red_team"], *entry["rephrases"][:7]]
    env = SimEnvFactory().make(args.task)
    frames, states = [], []
    for e in range(args.episodes):
        obs, _ = env.reset(seed=layout_seed(0, e))
        frames.append(obs["image"])
        states.append(obs["state"])
    per = len(phrasings) * args.samples
    images = torch.from_numpy(np.stack(frames)).repeat_interleave(per, 0)
    state = torch.from_numpy(np.stack(states)).repeat_interleave(per, 0)
    instructions = [t for _ in range(args.episodes) for t in phrasings for _ in range(args.samples)]
    noise = torch.randn(len(instructions), policy.chunk_size, policy.action_dim,
                        generator=torch.Generator().manual_seed(0))

    def call(p: FlowPolicy, autocast: bool = False):
        def run():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                return p.sample_chunks(images, state, instructions, noise=noise)
        return run

    quantised = copy.deepcopy(policy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.ao's deprecation notices
        quantised.net = torch.ao.quantization.quantize_dynamic(quantised.net, {torch.nn.Linear}, dtype=torch.qint8)
    variants = {"fp32": call(policy), "bf16 autocast": call(policy, autocast=True), "int8 dynamic (Linear)": call(quantised)}
    print(f"{len(instructions)} candidates ({args.episodes} observations × {len(phrasings)} phrasings × "
          f"{args.samples}), {policy.config.num_steps} flow steps, {args.threads} thread(s)")
    base_ms, reference = _median_ms(variants["fp32"], args.repeats)
    ref_norm = policy.normalize_actions(reference)
    ref_closed = reference[..., -1] < GRIPPER_CLOSED_BELOW
    print("| precision | median ms | speed vs fp32 | RMSE vs fp32 (normalised) | gripper commands flipped |")
    print("|---|---|---|---|---|")
    for name, fn in variants.items():
        ms, out = (base_ms, reference) if name == "fp32" else _median_ms(fn, args.repeats)
        rmse = float((policy.normalize_actions(out) - ref_norm).pow(2).mean().sqrt())
        flipped = float(((out[..., -1] < GRIPPER_CLOSED_BELOW) != ref_closed).float().mean())
        print(f"| {name} | {ms:.1f} | {base_ms / ms:.2f}× | {rmse:.4f} | {100 * flipped:.1f} % |")


if __name__ == "__main__":
    main()
