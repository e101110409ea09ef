"""Per-step latency of CoVer-VLA's test-time verification (paper §4.5, appendix "Latency and Throughput Analysis").

For K×M candidates in {1, 8, 16, 40} it measures, with the embedded FlowPolicy ("default" preset) and the
verifier the full demo deploys (its TrainConfig's head and ensemble size; random init: latency does not depend
on the weights; `--verifier-preset` / `--ensemble` pick another, `--verifier-dir` loads trained checkpoints):
  isolated   policy sampling (one batched call of K·M), context encoding (image + l', B = 1), action encoding
             + scoring + selection (K·M candidates);
  pipeline   VerifiedPolicy.infer with the context encoded concurrently: total, critical-path verification
             cost (total - policy), and the share of the context encoding hidden behind the policy (overlap).
Prints medians over repeats and the ratio critical-path verification cost / policy sampling at K×M = 40, and
the action transformer's time with every position in its last layer (training) against the CLS position alone
(inference: only the CLS output is read).

    .venv/bin/python benchmarks/latency.py [--device cuda] [--repeats 10] [--verifier-preset base --ensemble 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch

from cover.data.windows import ActionStats
from cover.inference.selection import select_hierarchical
from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.policies.flow import POLICY_PRESETS, FlowPolicy
from cover.rephrase.boot import FixedRephrases
from cover.verifier import Verifier, VerifierConfig

GRIDS = [(1, 1), (4, 2), (4, 4), (8, 5)]  # (K, M): K·M = 1, 8, 16, 40 (8 × 5 is the paper's setting)
INSTRUCTION = "put the carrot on the plate"
REPHRASES = [  # the paper's 8 generated rephrases for this task (appendix table "rephrases"), 7 after l'_1
    "Place the carrot on the green dish.",
    "Set the orange vegetable on the small plate.",
    "Position the carrot upright on the platter.",
    "Stand the carrot on the green plate.",
    "Set the vegetable on the round dish.",
    "Position the carrot on the small platter.",
    "Balance the orange carrot on the green dish.",
]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


STATS = {"median": statistics.median, "min": min}  # min: the least-contended repeat, for shared machines


def timed(fn, device: torch.device, repeats: int, warmup: int, stat=statistics.median) -> float:
    """Wall time of fn() in ms, reduced over repeats by `stat` (median by default)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return stat(times)


def measure_grid(
    k: int,
    m: int,
    policy: FlowPolicy,
    verifier: Verifier,
    obs: dict,
    device: torch.device,
    repeats: int,
    warmup: int,
    stat=statistics.median,
) -> tuple[float, float, float, dict[str, float]]:
    """(isolated policy ms, context ms, actions+score+select ms, pipeline timings) for one K×M grid."""
    n, spec, pcfg = k * m, verifier.config.actions, policy.config
    images1 = torch.from_numpy(obs["observation/image"])[None]
    states1 = torch.from_numpy(obs["observation/state"])[None]
    prompts = [r for r in [INSTRUCTION, *REPHRASES][:k] for _ in range(m)]
    noise = torch.randn(n, pcfg.chunk_size, pcfg.action_dim)
    policy_ms = timed(
        lambda: policy.sample_chunks(
            images1.expand(n, -1, -1, -1), states1.expand(n, -1), prompts, noise=noise
        ),
        device,
        repeats,
        warmup,
        stat,
    )
    context_ms = timed(lambda: verifier.encode_context(images1, [INSTRUCTION]), device, repeats, warmup, stat)
    ctx = verifier.encode_context(images1, [INSTRUCTION])
    hist = torch.randn(n, spec.history, spec.dim, device=device)
    hmask = torch.ones(n, spec.history, dtype=torch.bool, device=device)
    chunks = torch.randn(n, spec.chunk, spec.dim, device=device)
    cmask = torch.ones(n, spec.chunk, dtype=torch.bool, device=device)

    def verify_actions() -> tuple[int, int]:
        a = verifier.encode_actions(hist, chunks, hmask, cmask)
        return select_hierarchical(verifier.score(ctx, a[None]).reshape(k, m).cpu())

    actions_ms = timed(verify_actions, device, repeats, warmup, stat)
    agent = VerifiedPolicy(
        policy,
        verifier,
        VerifyConfig(num_rephrases=k, num_samples=m),
        rephrase_source=FixedRephrases(REPHRASES),
    )
    agent.reset()
    steps = [agent.infer(obs)["timing"] for _ in range(warmup + repeats)][warmup:]
    agent.close()
    return (
        policy_ms,
        context_ms,
        actions_ms,
        {key: stat([t[key] for t in steps]) for key in steps[0]},
    )


def build_verifier(preset: str, members: int, folder: str) -> tuple[torch.nn.Module, str]:
    """The verifier to time: trained checkpoints, or random heads of the demo's (or the given) preset."""
    if folder:
        from cover.ensemble import load_verifier

        return load_verifier(folder), f"loaded from {folder}"
    from cover.ensemble import VerifierEnsemble
    from cover.eval.demo_config import FULL
    from cover.eval.stages.verifier import verifier_train_config
    from cover.verifier import VerifierHead

    deployed = verifier_train_config(FULL)
    config = VerifierConfig.preset(preset) if preset else deployed.verifier
    members = members or FULL.ensemble
    single = Verifier(config)
    if members == 1:
        return single, f"preset {preset or 'of the full demo'}, 1 member"
    heads = [single.head] + [
        VerifierHead(config, single.backbone.image_dim, single.backbone.text_dim) for _ in range(members - 1)
    ]
    name = f"preset {preset or 'of the full demo'}, ensemble of {members}"
    return VerifierEnsemble(single.backbone, heads, config), name


def readout_times(
    verifier: torch.nn.Module, n: int, device: torch.device, repeats: int, warmup: int, stat
) -> tuple[float, float]:
    """(ms, ms) of one head's action transformer over n windows: every position in the last layer (the training
    path) against the CLS position alone (what inference runs, `VerifierHead.encode_actions`)."""
    head = verifier.heads[0] if hasattr(verifier, "heads") else verifier.head
    spec, width = verifier.config.actions, verifier.config.width
    x = torch.randn(n, 1 + spec.history + spec.chunk, width, device=device)
    pad = torch.zeros(n, x.shape[1], dtype=torch.bool, device=device)
    every = timed(lambda: head.action_encoder(x, pad), device, repeats, warmup, stat)
    cls = timed(lambda: head.action_encoder(x, pad, keep=1), device, repeats, warmup, stat)
    return every, cls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--threads", type=int, default=0, help="torch intra-op threads of the caller (0 = default)"
    )
    parser.add_argument("--stat", choices=sorted(STATS), default="median", help="reduction over repeats")
    parser.add_argument("--image-size", type=int, default=128, help="side of the square RGB observation")
    parser.add_argument(
        "--verifier-preset", default="", help="cover.verifier preset ('' = the full demo's deployed head)"
    )
    parser.add_argument("--ensemble", type=int, default=0, help="ensemble members (0 = the full demo's)")
    parser.add_argument("--verifier-dir", default="", help="load a trained verifier / ensemble instead")
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    print(
        f"torch {torch.__version__}, device {device}, intra-op threads {torch.get_num_threads()}, "
        f"{platform.processor() or platform.machine()}"
    )
    if device.type == "cuda":
        print(f"cuda: {torch.cuda.get_device_name(device)}")
    if hasattr(os, "getloadavg"):  # shared CPUs: medians are only comparable at similar load
        print(f"load average at start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} logical CPUs")

    pcfg = POLICY_PRESETS["default"]
    policy = FlowPolicy(
        pcfg,
        ActionStats(np.zeros(pcfg.action_dim, np.float32), np.ones(pcfg.action_dim, np.float32)),
        ActionStats(np.zeros(pcfg.state_dim, np.float32), np.ones(pcfg.state_dim, np.float32)),
    ).to(device)
    verifier, described = build_verifier(args.verifier_preset, args.ensemble, args.verifier_dir)
    verifier = verifier.to(device).eval()
    spec = verifier.config.actions
    print(
        f"policy: FlowPolicy 'default' ({policy.num_parameters() / 1e6:.2f} M params, {pcfg.num_steps} flow steps); "
        f"verifier: {described} (width {verifier.config.width}, C={spec.history}, T={spec.chunk})"
    )

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (args.image_size, args.image_size, 3), dtype=np.uint8)
    state = rng.standard_normal(pcfg.state_dim).astype(np.float32)
    obs = {"observation/image": image, "observation/state": state, "prompt": INSTRUCTION}
    verifier.cache_texts([INSTRUCTION, *REPHRASES])
    policy.text.batch([INSTRUCTION, *REPHRASES])  # warm the policy's text cache (boot time, not per step)

    rows = []
    with torch.inference_mode():
        # One untimed pass at the largest batch first: allocator growth and kernel selection are one-off costs.
        warm = VerifiedPolicy(
            policy,
            verifier,
            VerifyConfig(num_rephrases=8, num_samples=5),
            rephrase_source=FixedRephrases(REPHRASES),
        )
        warm.reset()
        for _ in range(2):
            warm.infer(obs)
        warm.close()
        for k, m in GRIDS:
            rows.append(
                (
                    k,
                    m,
                    *measure_grid(
                        k, m, policy, verifier, obs, device, args.repeats, args.warmup, STATS[args.stat]
                    ),
                )
            )

        every_ms, cls_ms = readout_times(verifier, 40, device, args.repeats, args.warmup, STATS[args.stat])

    print()
    print(
        f"isolated {args.stat}s (ms)                        | pipeline {args.stat}s (ms), context concurrent with policy"
    )
    print(
        f"{'K×M':>7} {'policy':>9} {'context':>9} {'act+score':>10} | {'policy':>9} {'total':>9} "
        f"{'verify':>9} {'wait':>7} {'overlap':>8} {'verify/policy':>14}"
    )
    for k, m, p, c, a, med in rows:
        ratio = med["verify_ms"] / med["policy_ms"]
        print(
            f"{f'{k}×{m}':>7} {p:9.1f} {c:9.1f} {a:10.2f} | {med['policy_ms']:9.1f} {med['total_ms']:9.1f} "
            f"{med['verify_ms']:9.2f} {med['wait_ms']:7.2f} {med['overlap']:8.0%} {ratio:14.1%}"
        )
    if hasattr(os, "getloadavg"):
        print(f"load average at end: {os.getloadavg()[0]:.2f}")
    k, m, p, c, a, med = rows[-1]
    ratio = med["verify_ms"] / med["policy_ms"]
    print()
    print(
        f"K×M = {k * m}: critical-path verification {med['verify_ms']:.2f} ms / policy sampling "
        f"{med['policy_ms']:.1f} ms = {ratio:.1%} (goal <= 10 %); sequential context+actions would add "
        f"{c + a:.1f} ms = {(c + a) / p:.1%}"
    )
    print(
        f"action transformer at 40 windows: every position in the last layer {every_ms:.2f} ms, the CLS position "
        f"alone (inference) {cls_ms:.2f} ms = {cls_ms / every_ms:.2f}x"
    )


if __name__ == "__main__":
    main()
