"""Test-time scaling analysis (paper §3, Fig. 2): oracle action error vs candidates k and inference FLOPs.

For each held-out tuple (s, a*, I) the base policy proposes candidates by one of four strategies and the
best-of-k NRMSE to a* is recorded:
  repeated  k samples from π(a | s, I) with fresh flow noise (positive temperature);
  gaussian  `gaussian_fit` samples from π, a diagonal Gaussian fitted to them, k draws from it (RoboMonkey);
  rephrase  one sample for each of k rephrases l_1..l_k of I;
  hybrid    `hybrid_fanout` samples for each of ceil(k / fanout) rephrases.
Candidates are generated once at the largest k, ordered so that the first k are exactly what k buys; the
curves are nested prefixes. Each strategy gets a power law log e = log a + b log k (`fit_power_law`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cover.metrics import oracle_error_curve
from cover.policies.base import ChunkPolicy

STRATEGIES = ("repeated", "gaussian", "rephrase", "hybrid")


@dataclass(frozen=True)
class ScalingConfig:
    """What the scaling analysis samples."""

    num_tuples: int = 1000  # held-out (s, a*, I) tuples (paper §3: 1,000)
    ks: tuple[int, ...] = (1, 2, 4, 8, 16, 32)  # candidate counts on the curve
    gaussian_fit: int = 4  # policy samples the Gaussian is fitted to
    hybrid_fanout: int = 4  # samples per rephrase in the hybrid strategy
    batch_tuples: int = 8  # tuples per batched policy call
    seed: int = 0  # tuple selection and sampling noise

    def __post_init__(self) -> None:
        if not self.ks or min(self.ks) < 1 or list(self.ks) != sorted(set(self.ks)):
            raise ValueError(f"ks must be increasing positive integers, got {self.ks}")
        if self.gaussian_fit < 2 or self.hybrid_fanout < 1 or self.num_tuples < 1 or self.batch_tuples < 1:
            raise ValueError("gaussian_fit >= 2, hybrid_fanout >= 1, num_tuples >= 1 and batch_tuples >= 1 required")


QUICK = ScalingConfig(num_tuples=48, ks=(1, 2, 4, 8, 16))
FULL = ScalingConfig(num_tuples=200, ks=(1, 2, 4, 8, 16, 32))


def fit_power_law(k: Sequence[float], e: Sequence[float]) -> tuple[float, float]:
    """Least-squares fit of log e = log a + b log k; returns (a, b). Pure; paper Fig. 2 caption."""
    x, y = np.log(np.asarray(k, dtype=np.float64)), np.asarray(e, dtype=np.float64)
    if x.shape != y.shape or len(x) < 2:
        raise ValueError(f"fit_power_law needs >= 2 matching (k, e) points, got {len(x)} and {len(y)}")
    if np.any(y <= 0) or not np.all(np.isfinite(x)):
        raise ValueError("fit_power_law needs positive k and positive errors e")
    b, log_a = np.polyfit(x, np.log(y), 1)
    return float(math.exp(log_a)), float(b)


def policy_calls(strategy: str, k: int, cfg: ScalingConfig) -> int:
    """Policy samples (one forward pass each) the strategy spends to produce k candidates."""
    if strategy == "gaussian":
        return cfg.gaussian_fit  # the fit costs the same whatever k; Gaussian draws are free by comparison
    if strategy in ("repeated", "rephrase", "hybrid"):
        return k
    raise ValueError(f"unknown strategy {strategy!r}; choose from {STRATEGIES}")


def _sample(
    policy: ChunkPolicy, images: torch.Tensor, states: torch.Tensor, prompts: list[list[str]], gen: torch.Generator
) -> torch.Tensor:
    """One batched call: tuple b gets len(prompts[b]) candidates. images (B,H,W,3) -> (B, N, T, A)."""
    n = len(prompts[0])
    flat_img = images.repeat_interleave(n, 0)
    flat_state = states.repeat_interleave(n, 0)
    flat_prompts = [p for row in prompts for p in row]
    with torch.no_grad():
        out = policy.sample_chunks(flat_img, flat_state, flat_prompts, None, gen)
    return out.reshape(len(prompts), n, *out.shape[1:])


def generate_candidates(
    policy: ChunkPolicy,
    images: torch.Tensor,
    states: torch.Tensor,
    instructions: list[str],
    rephrases: list[list[str]],
    strategy: str,
    n: int,
    cfg: ScalingConfig,
    gen: torch.Generator,
) -> torch.Tensor:
    """(B, n, T, A) candidates for B tuples by `strategy`; rephrases[b] lists >= the rephrases it needs."""
    if strategy == "repeated":
        return _sample(policy, images, states, [[ins] * n for ins in instructions], gen)
    if strategy == "gaussian":
        fit = _sample(policy, images, states, [[ins] * cfg.gaussian_fit for ins in instructions], gen)
        mean, std = fit.mean(1, keepdim=True), fit.std(1, keepdim=True)
        eps = torch.randn((fit.shape[0], n, *fit.shape[2:]), generator=gen)
        return mean + std * eps
    if strategy in ("rephrase", "hybrid"):
        fan = 1 if strategy == "rephrase" else cfg.hybrid_fanout
        need = math.ceil(n / fan)
        prompts = []
        for ins, reps in zip(instructions, rephrases):
            pool = list(reps) or [ins]
            chosen = [pool[i % len(pool)] for i in range(need)]  # cycle when the bank is short; logged by caller
            prompts.append([r for r in chosen for _ in range(fan)][:n])  # rephrase-major: prefixes nest
        return _sample(policy, images, states, prompts, gen)
    raise ValueError(f"unknown strategy {strategy!r}; choose from {STRATEGIES}")


@dataclass
class ScalingResult:
    """Oracle NRMSE curves and their power-law fits, per strategy."""

    ks: list[int]
    errors: dict[str, list[float]]  # strategy -> mean best-of-k NRMSE per k
    flops: dict[str, list[float]]  # strategy -> inference FLOPs per k (policy forward FLOPs × calls)
    fits_k: dict[str, tuple[float, float]]  # strategy -> (a, b) for e vs k
    fits_flops: dict[str, tuple[float, float]]  # strategy -> (a, b) for e vs FLOPs (omitted when constant)
    num_tuples: int
    policy_flops_per_sample: float

    def to_dict(self) -> dict:
        return {
            "ks": self.ks,
            "errors": self.errors,
            "flops": self.flops,
            "fits_k": {s: {"a": a, "b": b} for s, (a, b) in self.fits_k.items()},
            "fits_flops": {s: {"a": a, "b": b} for s, (a, b) in self.fits_flops.items()},
            "num_tuples": self.num_tuples,
            "policy_flops_per_sample": self.policy_flops_per_sample,
        }


def run_scaling(
    policy: ChunkPolicy,
    images: np.ndarray,
    states: np.ndarray,
    targets: np.ndarray,
    target_mask: np.ndarray,
    instructions: list[str],
    rephrases: list[list[str]],
    scale: np.ndarray,
    policy_flops_per_sample: float,
    cfg: ScalingConfig,
    strategies: Sequence[str] = STRATEGIES,
    progress=None,
) -> ScalingResult:
    """Oracle NRMSE vs k for each strategy over the given tuples.

    images (N, H, W, 3) uint8, states (N, S), targets (N, T, A) ground-truth chunks a*, target_mask (N, T),
    instructions N user instructions I, rephrases N lists of rephrases of I, scale (A,) NRMSE ranges.
    `progress(n)` (optional) is called after each batch with the tuples done.
    """
    n = len(instructions)
    if not (len(images) == len(states) == len(targets) == len(rephrases) == n):
        raise ValueError("images, states, targets, instructions and rephrases must all hold one entry per tuple")
    kmax = max(cfg.ks)
    errors: dict[str, list[float]] = {}
    gen = torch.Generator().manual_seed(cfg.seed)
    per_strategy: dict[str, list[np.ndarray]] = {s: [] for s in strategies}
    for start in range(0, n, cfg.batch_tuples):
        sl = slice(start, min(n, start + cfg.batch_tuples))
        img = torch.from_numpy(np.ascontiguousarray(images[sl]))
        st = torch.from_numpy(np.ascontiguousarray(states[sl], dtype=np.float32))
        for s in strategies:
            cands = generate_candidates(policy, img, st, instructions[sl], rephrases[sl], s, kmax, cfg, gen)
            curve = oracle_error_curve(cands.numpy(), targets[sl], scale, cfg.ks, target_mask[sl])
            per_strategy[s].append(curve * (sl.stop - sl.start))
        if progress is not None:
            progress(sl.stop - sl.start)
    for s in strategies:
        errors[s] = (np.sum(per_strategy[s], axis=0) / n).tolist()
    flops = {s: [policy_flops_per_sample * policy_calls(s, k, cfg) for k in cfg.ks] for s in strategies}
    fits_k = {s: fit_power_law(cfg.ks, errors[s]) for s in strategies}
    fits_flops = {
        s: fit_power_law(flops[s], errors[s]) for s in strategies if len(set(flops[s])) > 1 and policy_flops_per_sample > 0
    }
    return ScalingResult(list(cfg.ks), errors, flops, fits_k, fits_flops, n, float(policy_flops_per_sample))


def plot_scaling(result: ScalingResult, path) -> None:
    """Two panels: oracle NRMSE vs k and vs inference FLOPs, log-log, with the fitted power laws."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cover.eval.report import save_figure

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s, errs in result.errors.items():
        a, b = result.fits_k[s]
        (line,) = axes[0].plot(result.ks, errs, "o", label=f"{s} (b={b:.3f})")
        kk = np.asarray(result.ks, dtype=float)
        axes[0].plot(kk, a * kk**b, "-", color=line.get_color(), alpha=0.6)
        axes[1].plot(result.flops[s], errs, "o-", color=line.get_color(), label=s)
    for ax, xl in zip(axes, ("candidates k", "inference FLOPs")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xl)
        ax.set_ylabel("oracle NRMSE (best of k)")
        ax.legend(fontsize=8)
    fig.suptitle(f"Test-time scaling ({result.num_tuples} held-out tuples)")
    save_figure(fig, path)
