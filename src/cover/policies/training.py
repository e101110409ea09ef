"""Training the embedded flow policy: the paper's π0 (template instructions) and "π0 (rephrase)" (§4.3).

"π0 (rephrase)" (appendix "Baselines") is trained on instruction-augmented data: here each sample's instruction
is drawn uniformly from its template's rephrases, the template included. Both variants see the same number of
samples, so their training FLOPs are equal; the paper's 16× cost of the augmented policy (appendix "Training
Computational Cost Analysis") comes from training on a 16× larger augmented dataset at equal epochs, which
`PolicyTrainResult.instruction_variants` lets the evaluation report alongside the measured FLOPs.

Compute is measured, not estimated: one full training step (forward + backward) runs under
`torch.utils.flop_counter.FlopCounterMode`; divided by the batch size it gives FLOPs per sample, times the
samples seen gives the run's total, plus the one-time forward of the frozen text tower over every distinct
instruction (its features are cached; no backward runs through it).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from cover.data.windows import ActionStats, WindowDataset
from cover.policies.flow import (
    POLICY_PRESETS,
    FlowPolicy,
    PolicyConfig,
    TextEncoder,
    flow_interpolate,
    pad_tokens,
    to_pixels,
)
from cover.threads import torch_threads

logger = logging.getLogger(__name__)

ProgressFn = Callable[[int, int, float], None]  # (step done, total steps, loss of that step)


@dataclass(frozen=True)
class PolicyTrainConfig:
    """One policy training run; the resolved config is written into the checkpoint's config.json."""

    policy: PolicyConfig = field(
        default_factory=PolicyConfig
    )  # architecture (A, T, S are taken from the data)
    steps: int = 600  # optimizer steps (the cosine schedule spans them)
    batch_size: int = 64  # windows per step
    noise_per_sample: int = 4  # (τ, ε) draws per window: the context is encoded once and shared by them
    lr: float = 1e-3  # AdamW peak learning rate
    weight_decay: float = 1e-4  # AdamW decoupled weight decay
    warmup_steps: int = 30  # linear warmup before the cosine decay
    min_lr_ratio: float = 0.05  # final learning rate as a fraction of the peak
    grad_clip: float = 1.0  # max global gradient norm
    aux_weight: float = 0.5  # weight of the aux-head regression loss (used when the policy has aux_head)
    # weight of the keypoint loss: when the data has privileged image keypoints (WindowDataset.keypoints, P
    # points) and the policy has >= P spatial-softmax keypoints, the first P are trained toward them
    # (`keypoint_loss`), so the instruction-modulated map learns where the named target and receiver are (0 = off)
    keypoint_weight: float = 1.0
    # weight of the goal loss: when the data has privileged world positions (WindowDataset.positions, P points)
    # and the policy has a goal head for P points, it regresses their offsets from the gripper (the first 3
    # state dimensions, the TCP position) in units of PolicyConfig.goal_scale_m (0 = off)
    goal_weight: float = 1.0
    # exponential moving average of the weights, saved instead of the raw ones (0 = off); at a high learning
    # rate the average sits nearer the optimum than the last iterate
    ema_decay: float = 0.0
    shift_pixels: int = 1  # random-shift augmentation (pixels at image_size); small: the camera is fixed, so
    # absolute image position is the target location (±1 px at 64 px is roughly ±1 cm of table)
    val_fraction: float = 0.1  # share of episodes held out for the action-MSE check
    val_max_windows: int = 512  # held-out windows scored (a fixed seeded subset)
    seed: int = 0  # data order, noise, augmentation and initialisation
    device: str = "cpu"  # torch device of the trainable net
    num_threads: int = 0  # torch CPU threads while training (restored after); 0 = leave torch's setting

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.noise_per_sample < 1:
            raise ValueError("steps, batch_size and noise_per_sample must be >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["policy"] = self.policy.to_dict()
        return d


TRAIN_PRESETS: dict[str, PolicyTrainConfig] = {
    # tests: seconds on one CPU core
    "tiny": PolicyTrainConfig(
        policy=POLICY_PRESETS["tiny"],
        steps=60,
        batch_size=16,
        noise_per_sample=2,
        warmup_steps=5,
        val_max_windows=64,
    ),
    # short demos: about a minute per policy
    "quick": PolicyTrainConfig(
        policy=POLICY_PRESETS["quick"], steps=400, batch_size=32, lr=2e-3
    ),
    # the demo: two of these (base + rephrase) on ~5-10k frames within the CPU budget of a 2-core machine
    # (CPU-bound, so smaller, more frequent steps at a higher rate learn more per second than batch 64 at 1e-3);
    # 1,800 steps is what 300 s of training reached on that machine (about 6 steps/s)
    "default": PolicyTrainConfig(
        policy=POLICY_PRESETS["default"],
        steps=1800,
        batch_size=32,
        lr=2e-3,
    ),
}


@dataclass
class PolicyTrainResult:
    """What a run produced and cost; also stored under "training" in the checkpoint's config.json."""

    out_dir: str  # checkpoint directory (config.json + model.safetensors)
    steps: int  # optimizer steps actually taken
    seconds: float  # wall-clock training time (excluding the held-out evaluation); measured, never a budget
    final_loss: float  # mean flow-matching loss over the last 10% of steps
    loss_curve: list[tuple[int, float]]  # (step, mean loss since the previous point)
    val_mse: float  # held-out action MSE in normalised units (predicting the mean scores ~1.0)
    val_mse_env: float  # the same in environment units
    val_windows: int  # held-out windows scored
    val_keypoint_error: float  # held-out keypoint distance in [-1, 1] image units (NaN: no keypoints or labels)
    val_goal_error_m: float  # held-out goal-head error in metres (NaN: no goal head or position labels)
    train_windows: int  # windows in the training split
    rephrase: bool  # trained with rephrase augmentation ("π0 (rephrase)")
    instruction_variants: float  # mean instructions per template seen in training (1.0 = templates only)
    num_parameters: int  # trainable parameters (frozen text tower excluded)
    flops_per_sample: float  # measured forward + backward FLOPs per training window
    samples_seen: int  # steps × batch_size
    one_time_flops: float  # frozen text-tower forward over every distinct instruction
    train_flops: float  # flops_per_sample × samples_seen + one_time_flops
    flops_method: str  # how the FLOPs were obtained

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["loss_curve"] = [list(p) for p in self.loss_curve]
        return d


def load_rephrase_bank(path: str | Path) -> dict[str, list[str]]:
    """Read a rephrase bank JSON {template: [rephrase, ...]} with a clear error on bad content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"rephrase bank {path} does not exist; build one with `cover data rephrase-bank`"
        )
    try:
        bank = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"rephrase bank {path} is not valid JSON ({e})") from e
    validate_rephrase_bank(bank)
    return bank


def validate_rephrase_bank(bank: Any) -> None:
    if not isinstance(bank, dict) or not all(
        isinstance(k, str) and isinstance(v, list) and all(isinstance(r, str) for r in v)
        for k, v in bank.items()
    ):
        raise ValueError("a rephrase bank must be a JSON object {template: [rephrase, ...]} of strings")


def instruction_pools(tasks: list[str], bank: dict[str, list[str]] | None) -> list[list[str]]:
    """Per task index, the instructions a sample may be trained with: the template, plus its rephrases."""
    if bank is None:
        return [[t] for t in tasks]
    validate_rephrase_bank(bank)
    covered = [t for t in tasks if bank.get(t)]
    if not covered:
        raise ValueError(
            f"the rephrase bank has no entry for any of the dataset's {len(tasks)} task templates "
            f"(e.g. {tasks[0]!r}); it was built for another dataset"
        )
    if len(covered) < len(tasks):
        logger.warning(
            "rephrase bank covers %d of %d templates; the rest train on the template only",
            len(covered),
            len(tasks),
        )
    return [list(dict.fromkeys([t, *(r.strip() for r in bank.get(t, []) if r.strip())])) for t in tasks]


def sample_flow_time(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n,) flow times τ emphasising the noisy end, as π0: 1 − (0.999·Beta(1.5, 1) + 0.001).

    Beta(α, 1) has CDF x^α, so U^(1/α) samples it with a plain uniform draw (and the caller's generator).
    """
    beta = torch.rand(n, generator=generator) ** (1.0 / 1.5)
    return 1.0 - (0.999 * beta + 0.001)


def flow_matching_loss(velocity: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked MSE between predicted and target velocities (N, T, A); mask (N, T) drops padded chunk steps."""
    weight = mask.to(velocity.dtype)[..., None]
    return ((velocity - target) ** 2 * weight).sum() / (weight.sum() * velocity.shape[-1]).clamp_min(1.0)


def random_shift(
    pixels: torch.Tensor, pad: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, S, S) -> (same shape, each image translated by up to ±pad pixels, edge-replicated as DrQ;
    (B, 2) the translation (x, y) in [-1, 1] image coordinates, to move keypoint labels with the content)."""
    b, _, s, _ = pixels.shape
    if pad <= 0:
        return pixels, torch.zeros(b, 2)
    padded = torch.nn.functional.pad(pixels, (pad, pad, pad, pad), mode="replicate")
    dy, dx = (torch.randint(0, 2 * pad + 1, (b,), generator=generator) for _ in range(2))
    offset = torch.stack([pad - dx, pad - dy], dim=1).float() * (2.0 / s)  # content at p moves to p + offset
    rows = (dy[:, None] + torch.arange(s)[None]).to(pixels.device)  # (B, S)
    cols = (dx[:, None] + torch.arange(s)[None]).to(pixels.device)
    batch = torch.arange(b, device=pixels.device)[:, None, None]
    shifted = padded.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)
    return shifted, offset


def keypoint_points(config: PolicyConfig, data: WindowDataset, weight: float) -> int:
    """How many of the policy's keypoints the keypoint loss supervises: the data's labelled points P when the
    data has labels, the weight is positive and the policy has >= P keypoints; else 0 (with a note why)."""
    if weight <= 0 or data.keypoints is None:
        return 0
    points = data.keypoints.shape[1] // 2
    if config.keypoints < points:
        logger.info(
            "the data labels %d image keypoints but the policy has %d; no keypoint loss (set "
            "PolicyConfig.keypoints >= %d to use them)",
            points,
            config.keypoints,
            points,
        )
        return 0
    return points


def goal_labels(config: PolicyConfig, data: WindowDataset, weight: float, metres: bool = False) -> np.ndarray | None:
    """(N, 3·P) goal-head targets: each labelled point's world position minus the gripper's (state[:, :3]), in
    units of `config.goal_scale_m` (or in metres); None when the goal loss is off, the data has no positions or the policy no goal head."""
    if weight <= 0 or data.positions is None or not config.goal_points:
        return None
    points = data.positions.shape[1] // 3
    if config.goal_points != points:
        raise ValueError(
            f"the policy's goal head predicts {config.goal_points} points but the data labels {points}; "
            f"set PolicyConfig.goal_points={points}"
        )
    if data.states.shape[1] < 3:
        raise ValueError("the goal loss needs the gripper position in the first 3 state dimensions")
    offsets = data.positions.reshape(len(data), points, 3) - data.states[:, None, :3]
    scale = 1.0 if metres else config.goal_scale_m
    return (offsets / scale).reshape(len(data), -1).astype(np.float32)


def keypoint_loss(
    predicted: torch.Tensor, logits: torch.Tensor, labels: torch.Tensor, sigma: float = 1.0
) -> torch.Tensor:
    """Keypoint loss on the first P spatial-softmax keypoints: predicted (B, P, 2) expected positions and their
    logits (B, P, h·w) over a square h×w map, labels (B, P, 2) in [-1, 1] image coordinates.

    Cross-entropy of the position softmax against a Gaussian (std `sigma` map cells) at the label, plus the
    squared distance of the expected position. The cross-entropy is what makes it learnable: from a uniform
    softmax the expected position barely moves under a regression loss, while every wrong cell is pushed down
    directly by the cross-entropy.
    """
    side = math.isqrt(logits.shape[-1])
    if side * side != logits.shape[-1]:
        raise ValueError(f"keypoint logits cover {logits.shape[-1]} positions, not a square map")
    centres = torch.linspace(-1 + 1 / side, 1 - 1 / side, side, device=labels.device)
    dx = (centres[None, None, :] - labels[..., :1]) ** 2  # (B, P, w)
    dy = (centres[None, None, :] - labels[..., 1:]) ** 2  # (B, P, h)
    cell = 2.0 / side
    target = -(dy[..., :, None] + dx[..., None, :]).flatten(2) / (2 * (sigma * cell) ** 2)  # (B, P, h·w) row-major
    cross_entropy = -(torch.softmax(target, -1) * torch.log_softmax(logits, -1)).sum(-1).mean()
    return cross_entropy + ((predicted - labels) ** 2).sum(-1).mean()


def lr_factor(progress: float, warmup: float, min_ratio: float) -> float:
    """Linear warmup over the first `warmup` fraction, then cosine decay to min_ratio; progress in [0, 1]."""
    if progress < warmup:
        return max(progress / warmup, 1e-3)
    t = min(1.0, (progress - warmup) / max(1e-8, 1.0 - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


@torch.no_grad()
def heldout_action_mse(
    policy: FlowPolicy, data: WindowDataset, max_windows: int, seed: int = 0, batch_size: int = 128
) -> tuple[float, float, int]:
    """One sampled chunk per held-out window (template instruction, seeded noise) vs the recorded chunk.

    Returns (MSE in normalised units, MSE in environment units, windows scored); padded steps are excluded.
    """
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(data), size=min(max_windows, len(data)), replace=False))
    gen = torch.Generator().manual_seed(seed)
    std = policy.action_stats.std.astype(np.float64)
    sq_norm = sq_env = count = 0.0
    for start in range(0, len(idx), batch_size):
        rows = idx[start : start + batch_size]
        pred = policy.sample_chunks(
            torch.from_numpy(data.images[rows]),
            torch.from_numpy(data.states[rows]),
            [data.instruction(i) for i in rows],
            generator=gen,
        ).numpy()
        err = (pred - data.chunks[rows]) * data.chunk_mask[rows][..., None]
        sq_env += float((err.astype(np.float64) ** 2).sum())
        sq_norm += float(((err / std) ** 2).sum())
        count += float(data.chunk_mask[rows].sum()) * data.action_dim
    count = max(count, 1.0)
    return sq_norm / count, sq_env / count, len(idx)


@torch.no_grad()
def heldout_label_errors(
    policy: FlowPolicy, data: WindowDataset, max_windows: int, seed: int = 0, batch_size: int = 256
) -> tuple[float, float]:
    """On held-out windows: (mean distance between the policy's first P keypoints and the labelled target /
    receiver image positions, in [-1, 1] image units where half the image width is 1.0; mean distance in
    metres between the goal head's offsets and the labelled ones). NaN where the data or policy lacks them."""
    points = keypoint_points(policy.config, data, 1.0)
    goals = goal_labels(policy.config, data, 1.0, metres=True)
    if len(data) == 0 or (not points and goals is None):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(data), size=min(max_windows, len(data)), replace=False))
    kp_errors, goal_errors = [], []
    for start in range(0, len(idx), batch_size):
        rows = idx[start : start + batch_size]
        ctx, index = policy.context(
            torch.from_numpy(data.images[rows]), torch.from_numpy(data.states[rows]), [data.instruction(i) for i in rows]
        )
        # repeated observations (e.g. a gripper-only step that leaves the frame unchanged) share one context row
        def per_row(x: torch.Tensor, index: torch.Tensor | None = index) -> torch.Tensor:
            return x if index is None else x[index]

        if points:
            assert ctx.keypoints is not None and data.keypoints is not None
            labels = torch.from_numpy(data.keypoints[rows]).view(len(rows), points, 2)
            kp_errors.append((per_row(ctx.keypoints)[:, :points].cpu() - labels).norm(dim=-1).flatten())
        if goals is not None:
            assert ctx.goals is not None
            predicted = per_row(ctx.goals).cpu().view(len(rows), -1, 3) * policy.config.goal_scale_m
            goal_errors.append((predicted - torch.from_numpy(goals[rows]).view(len(rows), -1, 3)).norm(dim=-1).flatten())
    mean = lambda parts: float(torch.cat(parts).mean()) if parts else math.nan  # noqa: E731
    return mean(kp_errors), mean(goal_errors)


def train_policy(
    cfg: PolicyTrainConfig,
    data: WindowDataset,
    out_dir: str | Path,
    rephrase_bank: dict[str, list[str]] | None = None,
    text_encoder: TextEncoder | None = None,
    progress: ProgressFn | None = None,
) -> PolicyTrainResult:
    """Train a FlowPolicy on `data` (optionally with rephrase augmentation) and save it to `out_dir`."""
    if len(data) == 0:
        raise ValueError("cannot train a policy on an empty WindowDataset")
    if data.states.ndim != 2:
        raise ValueError(f"WindowDataset.states must be (N, S), got {data.states.shape}")
    # on a shared CPU, fewer intra-op threads than cores avoids oversubscription stalls (0 = the caller's count)
    with torch_threads(cfg.num_threads):
        return _train(cfg, data, Path(out_dir), rephrase_bank, text_encoder, progress)


def _train(
    cfg: PolicyTrainConfig,
    data: WindowDataset,
    out_dir: Path,
    rephrase_bank: dict[str, list[str]] | None,
    text_encoder: TextEncoder | None,
    progress: ProgressFn | None,
) -> PolicyTrainResult:
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    train, val = data.split_by_episode(cfg.val_fraction, seed=cfg.seed)

    config = cfg.policy.replace(
        action_dim=data.action_dim, chunk_size=int(data.chunks.shape[1]), state_dim=int(data.states.shape[1])
    )
    action_stats = ActionStats.from_actions(train.chunks, train.chunk_mask)
    state_stats = ActionStats.from_actions(train.states)
    policy = FlowPolicy(config, action_stats, state_stats, text_encoder=text_encoder).to(cfg.device)
    net, dev = policy.net, policy.device

    # every instruction a sample can be trained with, encoded once by the frozen tower (features cached)
    pools = instruction_pools(train.tasks, rephrase_bank)
    strings = list(dict.fromkeys(s for pool in pools for s in pool))
    string_id = {s: i for i, s in enumerate(strings)}
    with FlopCounterMode(display=False) as counter:
        feats = policy.text.features(strings)
    text_flops = float(counter.get_total_flops())
    bank_tokens, bank_mask = pad_tokens(feats, dev)  # (U, L, Dt), (U, L)
    pool_ids = [torch.tensor([string_id[s] for s in pool]) for pool in pools]
    pool_size = torch.tensor([len(p) for p in pool_ids])
    pool_table = torch.nn.utils.rnn.pad_sequence(pool_ids, batch_first=True)  # (tasks, max pool)

    optim = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    a_mean, a_std = torch.from_numpy(action_stats.mean), torch.from_numpy(action_stats.std)
    r = cfg.noise_per_sample
    labelled = keypoint_points(config, train, cfg.keypoint_weight)
    goal_targets = goal_labels(config, train, cfg.goal_weight)
    if (config.keypoints and train.keypoints is None) or (config.goal_points and train.positions is None):
        logger.warning(
            "the policy has keypoint / goal heads but the data has no %s labels (LeRobot features %s); they "
            "train through the flow loss alone. `cover data generate` records them",
            "keypoint" if train.keypoints is None else "position",
            "observation.keypoints / observation.environment_state",
        )

    def step_loss(rows: np.ndarray) -> torch.Tensor:
        images = torch.from_numpy(train.images[rows])
        pixels, offset = random_shift(to_pixels(images, config.image_size), cfg.shift_pixels, gen)
        pixels = pixels.to(dev)
        raw_states = torch.from_numpy(train.states[rows]).to(dev)
        states = policy.normalize_states(raw_states)
        task = torch.from_numpy(train.task_index[rows])
        choice = (torch.rand(len(rows), generator=gen) * pool_size[task]).long()  # uniform within the pool
        sid = pool_table[task, choice].to(dev)
        gripper = raw_states[:, :3] if config.goal_points else None
        ctx = net.encode_context(pixels, states, bank_tokens[sid], bank_mask[sid], gripper=gripper)
        chunks = ((torch.from_numpy(train.chunks[rows]) - a_mean) / a_std).to(dev)
        mask = torch.from_numpy(train.chunk_mask[rows]).to(dev)
        index = torch.arange(len(rows), device=dev).repeat_interleave(r)  # r noise draws share one context
        noise = torch.randn(len(index), *chunks.shape[1:], generator=gen).to(dev)
        tau = sample_flow_time(len(index), gen).to(dev)
        x, target = flow_interpolate(chunks[index], noise, tau)
        loss = flow_matching_loss(net.velocity(x, tau, ctx, index), target, mask[index])
        if config.aux_head and cfg.aux_weight > 0:
            loss = loss + cfg.aux_weight * flow_matching_loss(net.aux_chunks(ctx), chunks, mask)
        if labelled:
            assert ctx.keypoints is not None and ctx.keypoint_logits is not None and train.keypoints is not None
            labels = torch.from_numpy(train.keypoints[rows]).view(len(rows), labelled, 2) + offset[:, None]
            loss = loss + cfg.keypoint_weight * keypoint_loss(
                ctx.keypoints[:, :labelled], ctx.keypoint_logits[:, :labelled], labels.to(dev)
            )
        if goal_targets is not None:
            assert ctx.goals is not None
            goal_loss = ((ctx.goals - torch.from_numpy(goal_targets[rows]).to(dev)) ** 2).mean()
            loss = loss + cfg.goal_weight * goal_loss
        return loss

    params = [p for p in net.parameters() if p.requires_grad]
    ema = [p.detach().clone() for p in params] if cfg.ema_decay > 0 else None
    net.train()
    losses: list[float] = []
    curve: list[tuple[int, float]] = []
    flops_per_sample = 0.0
    log_every = max(1, cfg.steps // 50)
    warmup = cfg.warmup_steps / cfg.steps
    start = time.perf_counter()
    # a fixed number of steps, never a wall-clock budget: the same seed gives the same weights on any machine
    # speed; the time is only estimated (logged after the first steps) and measured
    estimate_at = min(cfg.steps, 20)
    step = 0
    for step in range(1, cfg.steps + 1):
        frac = (step - 1) / cfg.steps
        for group in optim.param_groups:
            group["lr"] = cfg.lr * lr_factor(frac, warmup, cfg.min_lr_ratio)
        rows = rng.integers(0, len(train), size=cfg.batch_size)
        if step == 1:
            with FlopCounterMode(display=False) as counter:  # forward + backward of one real step
                loss = step_loss(rows)
                loss.backward()
            flops_per_sample = counter.get_total_flops() / cfg.batch_size
        else:
            loss = step_loss(rows)
            loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        optim.step()
        optim.zero_grad(set_to_none=True)
        if ema is not None:
            # warm-started decay (as timm's ModelEmaV2 ramp): early averages do not drag in the random init
            decay = min(cfg.ema_decay, (1 + step) / (10 + step))
            with torch.no_grad():
                torch._foreach_lerp_(ema, [p.detach() for p in params], 1.0 - decay)
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(
                f"policy training diverged at step {step} (loss {value}); lower lr (now {cfg.lr})"
            )
        losses.append(value)
        if step % log_every == 0 or step == cfg.steps:
            curve.append((step, float(np.mean(losses[-log_every:]))))
        if step == estimate_at:
            per_step = (time.perf_counter() - start) / step
            logger.info("policy training: %d steps, about %.0f s at %.2f s/step", cfg.steps, per_step * cfg.steps, per_step)
        if progress is not None:
            progress(step, cfg.steps, value)
    seconds = time.perf_counter() - start
    if ema is not None:
        with torch.no_grad():
            for p, e in zip(params, ema):
                p.copy_(e)
    net.eval()

    val_mse, val_mse_env, n_val = heldout_action_mse(policy, val, cfg.val_max_windows, seed=cfg.seed)
    val_kp, val_goal = heldout_label_errors(policy, val, cfg.val_max_windows, seed=cfg.seed)
    tail = losses[-max(1, len(losses) // 10) :] if losses else [float("nan")]
    samples = step * cfg.batch_size
    result = PolicyTrainResult(
        out_dir=str(out_dir),
        steps=step,
        seconds=seconds,
        final_loss=float(np.mean(tail)),
        loss_curve=curve,
        val_mse=val_mse,
        val_mse_env=val_mse_env,
        val_windows=n_val,
        val_keypoint_error=val_kp,
        val_goal_error_m=val_goal,
        train_windows=len(train),
        rephrase=rephrase_bank is not None,
        instruction_variants=float(np.mean([len(p) for p in pools])),
        num_parameters=policy.num_parameters(),
        flops_per_sample=float(flops_per_sample),
        samples_seen=samples,
        one_time_flops=text_flops,
        train_flops=float(flops_per_sample) * samples + text_flops,
        flops_method=(
            "measured: one forward+backward step under torch FlopCounterMode / batch size, × samples seen; "
            "plus the frozen text tower's forward over each distinct instruction once"
        ),
    )
    policy.save_pretrained(out_dir, extra={"training": result.to_dict(), "train_config": cfg.to_dict()})
    logger.info(
        "trained policy in %.0f s (%d steps): final loss %.4f, held-out MSE %.4f (normalised), saved to %s",
        seconds,
        step,
        result.final_loss,
        val_mse,
        out_dir,
    )
    return result
