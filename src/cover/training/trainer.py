"""Verifier training (paper §3.2, Alg. 1): rephrase augmentation, then contrastive learning on the head.

`train_verifier` trains E members (E = 1 unless an ensemble, §4.1) on one shared feature cache. Each step takes
a GLOBAL batch of (window, rephrase) pairs, shards it over ranks, embeds it (in GradCache micro-batches when
asked), scores every local row against the all-gathered batch with InfoNCE, averages gradients over ranks and
takes an AdamW step with warmup + cosine decay. Checkpoints every N steps make the run resumable bit for bit.

Output folder:
  train_config.json                         resolved config
  verifier/                                 the trained Verifier (E = 1) or VerifierEnsemble (E > 1)
  member-<e>/checkpoints/step-XXXXXXXX/     resumable checkpoints (cover.training.checkpoint)
  member-<e>/metrics.jsonl                  logged training metrics
  tensorboard/member-<e>/                   TensorBoard scalars
  result.json                               TrainResult.to_dict()
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cover.atomic import write_text_atomic
from cover.backbones import Backbone, build_backbone
from cover.data.augment import RephrasePairs, rephrase_pairs, validate_bank
from cover.data.features import TokenTable, feature_cache
from cover.data.windows import ActionStats, WindowDataset
from cover.ensemble import VerifierEnsemble
from cover.loss import batch_top1, info_nce, same_scene_ranking, sigmoid_loss
from cover.training import checkpoint as ckpt
from cover.training import distributed
from cover.training.config import TrainConfig
from cover.training.gradcache import grad_cache_step
from cover.training.grounding import grounding_loss, grounding_targets, patch_grid, template_rows
from cover.training.inputs import ActionTensors, ContextSource
from cover.training.negatives import MirrorPairs, NegativeBank, build_negative_bank, swapped_instructions
from cover.training.validate import heldout_top1
from cover.types import ActionSpec
from cover.verifier import Verifier, VerifierHead, checkpoint_meta, checkpoint_tensors, write_checkpoint

log = logging.getLogger(__name__)

# fields that may change between an interrupted run and its resumption without changing what is computed
_RESUMABLE_CHANGES = {
    "steps", "resume", "interrupt_at", "log_every", "val_every", "val_batch_size", "tensorboard",
    "wandb_project", "checkpoint_every", "keep_checkpoints", "cache", "device",
}  # fmt: skip


@dataclass(frozen=True)
class StepInfo:
    """Metrics of one optimizer step, handed to the `on_step` callback (e.g. a CLI progress bar)."""

    member: int  # ensemble member index
    step: int  # steps completed (1-based after the first step)
    steps: int  # total steps of this member
    loss: float  # mean over ranks
    top1_context_to_action: float  # in-batch (local) top-1, context -> action
    top1_action_to_context: float  # in-batch (local) top-1, action -> context
    logit_scale: float
    lr: float
    grad_norm: float


@dataclass
class MemberResult:
    seed: int
    steps: int
    final_loss: float
    val_top1: float | None
    checkpoint_dir: str


@dataclass
class TrainResult:
    """What `train_verifier` produced; `val_top1` is the held-out top-1 of the saved (ensembled) verifier."""

    out_dir: str
    verifier_dir: str
    val_top1: float | None
    val_pool: int | None
    chance: float | None  # 1 / val_pool
    members: list[MemberResult] = field(default_factory=list)
    train_pairs: int = 0
    val_windows: int = 0
    mirror_windows: int = 0  # training windows with at least one mirrored pair (NegativesConfig.mirror)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- schedule and optimizer ------------------------------------------------------------------------------------
def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to cfg.lr over warmup_steps, then cosine decay to lr * min_lr_ratio at cfg.steps."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def build_optimizer(params: list[tuple[str, torch.nn.Parameter]], cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over trainable parameters only; no decay on vectors (norms, biases) and scalars (logit scale)."""
    decay = [p for _, p in params if p.ndim >= 2]
    no_decay = [p for _, p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)


# -- sampling ----------------------------------------------------------------------------------------------------
class PairSampler:
    """Global batches of pair indices: a fresh permutation per epoch, a pure function of (seed, step)."""

    def __init__(self, num_pairs: int, batch_size: int, seed: int) -> None:
        if batch_size > num_pairs:
            raise ValueError(
                f"batch_size {batch_size} exceeds the {num_pairs} training pairs (windows x rephrases); "
                "lower batch_size or add data / rephrases"
            )
        self.num_pairs, self.batch_size, self.seed = num_pairs, batch_size, seed
        self.per_epoch = num_pairs // batch_size  # drop the ragged tail: every batch has B pairs
        self._epoch, self._perm = -1, np.zeros(0, dtype=np.int64)

    def batch(self, step: int) -> np.ndarray:
        epoch, position = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            self._epoch, self._perm = (
                epoch,
                np.random.default_rng([self.seed, epoch]).permutation(self.num_pairs),
            )
        return self._perm[position * self.batch_size : (position + 1) * self.batch_size]


# -- one member's training state ---------------------------------------------------------------------------------
@dataclass
class _Member:
    index: int
    seed: int
    head: VerifierHead
    logit_bias: torch.nn.Parameter | None  # sigmoid loss only
    optimizer: torch.optim.AdamW
    params: list[tuple[str, torch.nn.Parameter]]
    step: int = 0
    last_loss: float = float("nan")

    def trainable(self) -> list[torch.nn.Parameter]:
        return [p for _, p in self.params]


def _new_member(
    index: int, cfg: TrainConfig, backbone: Backbone, train: WindowDataset, device: torch.device, image_dim: int
) -> _Member:
    seed = cfg.seed + index
    torch.manual_seed(seed)  # member init depends on its seed only
    head = VerifierHead(cfg.verifier, image_dim, backbone.text_dim)
    head.set_action_stats(train.action_stats())
    if cfg.verifier.state_dim:
        head.set_state_stats(ActionStats.from_actions(train.states))
    head.to(device).train()
    params = [(f"head.{n}", p) for n, p in head.named_parameters()]
    if cfg.mode == "end_to_end":
        params += [(f"backbone.{n}", p) for n, p in backbone.named_parameters() if p.requires_grad]
    bias = None
    if cfg.loss == "sigmoid":
        bias = torch.nn.Parameter(torch.tensor(cfg.sigmoid_bias_init, device=device))
        params.append(("loss.logit_bias", bias))
    return _Member(index, seed, head, bias, build_optimizer(params, cfg), params)


def _comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in json.loads(json.dumps(cfg, default=str)).items() if k not in _RESUMABLE_CHANGES}


def _save(member: _Member, cfg: TrainConfig, backbone: Backbone, root: Path) -> Path:
    opt_tensors, opt_meta = ckpt.optimizer_state(member.optimizer)
    tensors = {**opt_tensors, **ckpt.rng_state()}
    if member.logit_bias is not None:
        tensors["loss.logit_bias"] = member.logit_bias.detach()
    meta = {
        "optimizer": opt_meta,
        "config": cfg.to_dict(),
        "seed": member.seed,
        "last_loss": member.last_loss,
    }
    model = Verifier(cfg.verifier, backbone, member.head)
    return ckpt.save_checkpoint(
        root, model, ckpt.TrainerState(member.step, tensors, meta), cfg.keep_checkpoints
    )


def _restore(
    member: _Member, folder: Path, cfg: TrainConfig, backbone: Backbone, device: torch.device
) -> None:
    """Load weights (head, and a trained image tower), optimizer, RNG and loss parameters from `folder`."""
    state = ckpt.load_trainer_state(folder)
    saved, now = _comparable(state.meta.get("config", {})), _comparable(cfg.to_dict())
    changed = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if changed:
        raise ckpt.ResumeError(
            f"{folder} was written with a different {', '.join(changed)}; resuming would mix two runs. "
            "Use a new output folder, or resume=False to start over"
        )
    loaded = Verifier.from_pretrained(
        folder, backbone=backbone, device=device
    )  # restores a trained tower in place
    member.head.load_state_dict(loaded.head.state_dict())
    ckpt.load_optimizer_state(member.optimizer, state.tensors, state.meta["optimizer"])
    if member.logit_bias is not None:
        member.logit_bias.data.copy_(state.tensors["loss.logit_bias"].to(device))
    ckpt.set_rng_state(state.tensors)
    member.step, member.last_loss = state.step, float(state.meta.get("last_loss", float("nan")))
    log.info("member %d resumed from %s (step %d)", member.index, folder, member.step)


# -- logging sinks -----------------------------------------------------------------------------------------------
class _Sinks:
    """metrics.jsonl, TensorBoard and (optionally) W&B on the main rank; no-ops elsewhere."""

    def __init__(self, cfg: TrainConfig, out: Path, member: int, active: bool, fresh: bool = True) -> None:
        """fresh: the member starts at step 0, so an old metrics.jsonl (a previous run into the same folder) is
        replaced; a resumed member appends to its own."""
        self.active = active
        self.jsonl = out / f"member-{member}" / "metrics.jsonl"
        self.tb = self.wandb = None
        if not active:
            return
        self.jsonl.parent.mkdir(parents=True, exist_ok=True)
        if fresh:
            self.jsonl.unlink(missing_ok=True)
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tensorboard" / f"member-{member}"))
            except ImportError:
                log.warning(
                    "TensorBoard logging is off: install the `tensorboard` extra (pip install 'cover[tensorboard]')"
                )
        if cfg.wandb_project:
            try:
                import wandb
            except ImportError as e:
                raise ImportError(
                    "wandb_project is set but wandb is missing: pip install 'cover[wandb]'"
                ) from e
            self.wandb = wandb.init(
                project=cfg.wandb_project, config=cfg.to_dict(), name=f"{out.name}-m{member}"
            )

    def write(self, step: int, values: dict[str, float]) -> None:
        if not self.active:
            return
        with open(self.jsonl, "a") as fh:
            fh.write(json.dumps({"step": step, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def _write_json(path: Path, payload: dict[str, Any]) -> None:
    write_text_atomic(path, json.dumps(payload, indent=2, default=str))


# -- the run -------------------------------------------------------------------------------------------------
@dataclass
class NegativeTensors:
    """A `NegativeBank` on the training device."""

    chunks: torch.Tensor  # (N, Q, T, A)
    chunk_mask: torch.Tensor  # (N, Q, T)
    valid: torch.Tensor  # (N, Q)
    distance: torch.Tensor  # (N, Q) to the true chunk, for the ranking term
    rankable: torch.Tensor  # (N, Q)

    @classmethod
    def of(cls, bank: NegativeBank, device: torch.device) -> NegativeTensors:
        return cls(
            torch.from_numpy(bank.chunks).float().to(device),
            torch.from_numpy(bank.chunk_mask).bool().to(device),
            torch.from_numpy(bank.valid).bool().to(device),
            torch.from_numpy(bank.distance).float().to(device),
            torch.from_numpy(bank.rankable).bool().to(device),
        )


@dataclass
class _Run:
    """Everything shared by the members of one `train_verifier` call."""

    cfg: TrainConfig
    out: Path
    world: distributed.World
    device: torch.device
    backbone: Backbone
    pairs: RephrasePairs
    train_source: ContextSource
    train_actions: ActionTensors
    val_source: ContextSource | None
    val_actions: ActionTensors | None
    on_step: Callable[[StepInfo], None] | None
    negatives: NegativeTensors | None = None
    image_dim: int = 0  # the head's image-token width: the backbone's, or the privileged tokens'
    privileged: bool = False  # image tokens are object labels (a diagnostic head, never checkpointed for resume)
    # NegativesConfig.instruction: per training window, the instruction naming another object of its scene (its
    # own template where there is none) and whether it is a negative (`swapped_instructions`)
    swapped: list[str] | None = None
    swapped_valid: torch.Tensor | None = None
    # NegativesConfig.mirror: the mirrored pairs and every window's counterfactual chunks (N, NC, T, A) on the
    # device; a batch row with index >= len(pairs) is mirror `index - len(pairs)` (`MirrorPairs.decode`)
    mirror: MirrorPairs | None = None
    mirror_chunks: torch.Tensor | None = None
    # TrainConfig.grounding: every window's scene labels (N, O, 6) and the (target, receiver) rows its template
    # names (N, 2), on the device (`cover.training.grounding`)
    ground_objects: torch.Tensor | None = None
    ground_named: torch.Tensor | None = None
    mirror_objects: torch.Tensor | None = None  # (N, NC, 2) the rows each counterfactual's task names

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        cfg = self.cfg
        bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and self.device.type == "cuda")
        if not bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def embed(self, head: VerifierHead, pair_index: np.ndarray) -> tuple[torch.Tensor, ...]:
        """Pairs (b,) -> (context (b, D), actions (b, D)[, extra negatives (b, Q, D)][, grounding loss per row
        (b,)][, swapped-instruction contexts (b, 1, D)]) float32; grad follows the ambient grad mode."""
        parts = self._embed(head, pair_index)
        if self.swapped is None:
            return parts
        windows, _, _ = self.rows(pair_index)
        with self.autocast():
            swapped = head.fuse(*self.train_source.context(windows, [self.swapped[w] for w in windows]))
        return (*parts, swapped.float()[:, None])

    def rows(self, pair_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Batch rows -> (windows, counterfactual slot or -1, instruction texts): a rephrase pair (index <
        len(pairs)) or a mirrored pair (`MirrorPairs`, the index past them)."""
        pair_index = np.asarray(pair_index, np.int64)
        n = len(self.pairs)
        is_pair = pair_index < n
        windows = np.empty(len(pair_index), np.int64)
        slots = np.full(len(pair_index), -1, np.int64)
        texts: list[str] = [""] * len(pair_index)
        own = pair_index[is_pair]
        windows[is_pair] = self.pairs.window[own]
        for i, t in zip(np.flatnonzero(is_pair), self.pairs.text[own]):
            texts[i] = self.pairs.texts[t]
        if not is_pair.all():
            if self.mirror is None:
                raise IndexError(f"pair index {int(pair_index.max())} >= {n} pairs and no mirrored pairs")
            at = np.flatnonzero(~is_pair)
            w, c, mirrored = self.mirror.decode(pair_index[at] - n)
            windows[at], slots[at] = w, c
            for i, t in zip(at, mirrored):
                texts[i] = t
        return windows, slots, texts

    def row_ids(self, windows: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """(B,) ids for InfoNCE's false-negative mask, from `rows`' windows and slots: the window for a rephrase
        pair (two phrasings of one window are not each other's negatives), past every window for a mirror, one
        id per (window, c)."""
        n = len(self.train_source.data)
        nc = self.mirror.slots if self.mirror is not None else 1
        return np.where(slots < 0, windows, n + windows * nc + np.maximum(slots, 0))

    def _embed(self, head: VerifierHead, pair_index: np.ndarray) -> tuple[torch.Tensor, ...]:
        windows, slots, texts = self.rows(pair_index)
        rows = torch.from_numpy(windows).to(self.device)
        with self.autocast():
            inputs = self.train_source.context(windows, texts)
            if self.ground_objects is None:
                context, ground = head.fuse(*inputs), None
            else:
                context, attention = head.fuse_attending(*inputs)
                ground = self._grounding(attention.float(), rows, slots)
            histories, chunks, history_mask, chunk_mask = self.train_actions.rows(rows)
            mirrored = np.flatnonzero(slots >= 0)
            if len(mirrored):  # the counterfactual chunk is the positive; the window's history and chunk mask stay
                assert self.mirror_chunks is not None
                at = torch.from_numpy(mirrored).to(self.device)
                chunks = chunks.clone()
                chunks[at] = self.mirror_chunks[rows[at], torch.from_numpy(slots[mirrored]).to(self.device)]
            if self.cfg.history_dropout > 0:
                # the ambient RNG, whose state GradCache replays, so both passes mask the same rows
                keep = torch.rand(len(rows), device=self.device) >= self.cfg.history_dropout
                history_mask = history_mask & keep[:, None]
                histories = histories * keep[:, None, None]
            actions = head.encode_actions(histories, chunks, history_mask, chunk_mask)
            tail = () if ground is None else (ground,)
            if self.negatives is None:
                return context.float(), actions.float(), *tail
            # each extra chunk is scored with its own row's history: same scene, same past, wrong future
            neg = self.negatives
            q = neg.chunks.shape[1]
            extra = head.encode_actions(
                histories.repeat_interleave(q, 0),
                neg.chunks[rows].flatten(0, 1),
                history_mask.repeat_interleave(q, 0),
                neg.chunk_mask[rows].flatten(0, 1),
            ).reshape(len(rows), q, -1)
        return context.float(), actions.float(), extra.float(), *tail

    def _grounding(self, attention: torch.Tensor, rows: torch.Tensor, slots: np.ndarray) -> torch.Tensor:
        """Per batch row, the grounding loss of the first fusion layer's attention (B, P): at the objects of the
        row's template, or of its counterfactual's task for a mirrored row."""
        assert self.ground_objects is not None and self.ground_named is not None
        named = self.ground_named[rows]
        mirrored = np.flatnonzero(slots >= 0)
        if len(mirrored):
            assert self.mirror_objects is not None
            at = torch.from_numpy(mirrored).to(self.device)
            named = named.clone()
            named[at] = self.mirror_objects[rows[at], torch.from_numpy(slots[mirrored]).to(self.device)]
        target, valid = grounding_targets(self.ground_objects[rows], named, patch_grid(attention.shape[1]),
                                          self.cfg.grounding_sigma)
        return grounding_loss(attention, target, valid)

    def step(self, member: _Member, sampler: PairSampler) -> StepInfo:
        cfg, world = self.cfg, self.world
        global_batch = sampler.batch(member.step)
        local = global_batch.reshape(world.size, -1)[world.rank]  # this rank's contiguous shard
        if self.mirror is not None:  # the same count on every rank, so the gathered batches line up
            rng = np.random.default_rng([member.seed, member.step, world.rank, 13])
            count = round(cfg.negatives.mirror * len(local))
            local = np.concatenate([local, len(self.pairs) + self.mirror.draw(self.pairs.window[local], count, rng)])
        windows, slots, _ = self.rows(local)
        window_rows = torch.from_numpy(windows).to(self.device)
        window_ids = torch.from_numpy(self.row_ids(windows, slots)).to(self.device)
        own = torch.from_numpy(slots < 0).to(self.device)  # a mirror's row has its window's extras masked out
        size = cfg.micro_batch_size if 0 < cfg.micro_batch_size < len(local) else len(local)
        micro = [local[i : i + size] for i in range(0, len(local), size)]

        extra_mask = distance = rankable = context_mask = None
        neg_cfg = cfg.negatives
        if self.negatives is not None:
            extra_mask = self.negatives.valid[window_rows] & own[:, None]
            distance = self.negatives.distance[window_rows]
            rankable = self.negatives.rankable[window_rows] & own[:, None]
        if self.swapped_valid is not None:
            context_mask = (self.swapped_valid[window_rows] & own)[:, None]

        def loss_fn(context: torch.Tensor, actions: torch.Tensor, *parts: torch.Tensor) -> torch.Tensor:
            rest = list(parts)  # embed's order: [extra negatives][, grounding][, swapped contexts]
            swapped = rest.pop() if self.swapped is not None else None
            ground = rest.pop() if self.ground_objects is not None else None
            extra = rest.pop() if self.negatives is not None else None
            scale = member.head.logit_scale()
            if member.logit_bias is not None:
                loss = sigmoid_loss(context, actions, scale, member.logit_bias, window_ids=window_ids)
            else:
                loss = info_nce(context, actions, scale, window_ids=window_ids, extra_actions=extra,
                                extra_mask=extra_mask, extra_contexts=swapped, extra_context_mask=context_mask)
            if extra is not None and neg_cfg.rank_weight > 0:
                loss = loss + neg_cfg.rank_weight * same_scene_ranking(
                    context, actions, extra, scale, distance, rankable, neg_cfg.rank_temperature,
                    include_true=neg_cfg.rank_true,
                )
            if ground is not None:
                loss = loss + cfg.grounding * ground.mean()
            return loss

        member.optimizer.zero_grad(set_to_none=True)
        loss, context, actions, *_ = grad_cache_step(
            lambda idx: self.embed(member.head, idx), micro, loss_fn, self.device
        )
        trainable = member.trainable()
        distributed.average_gradients(trainable, world)
        clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
        grad_norm = float(torch.nn.utils.clip_grad_norm_(trainable, clip))
        lr = lr_at(member.step, cfg)
        for group in member.optimizer.param_groups:
            group["lr"] = lr
        member.optimizer.step()
        member.step += 1
        member.last_loss = distributed.all_mean(float(loss), world, self.device)
        same = window_ids[:, None] == window_ids[None, :]
        f2a, a2f = batch_top1(context, actions, same)
        return StepInfo(
            member.index, member.step, cfg.steps, member.last_loss, f2a, a2f,
            float(member.head.logit_scale().detach()), lr, grad_norm,
        )  # fmt: skip

    def validate(self, heads: list[VerifierHead]) -> tuple[float, int] | None:
        if self.val_source is None or self.val_actions is None or not self.world.is_main:
            return None
        mode = self.backbone.training
        self.backbone.eval()
        try:
            return heldout_top1(
                heads,
                self.val_source,
                self.val_actions,
                self.cfg.val_pool,
                self.cfg.seed,
                self.cfg.val_batch_size,
                self.cfg.ensemble_combine,
            )
        finally:
            self.backbone.train(mode)

    def checkpoint_root(self, member: int) -> Path:
        return self.out / f"member-{member}" / "checkpoints"

    def fresh_member(self, index: int) -> _Member:
        member = _new_member(index, self.cfg, self.backbone, self.train_source.data, self.device, self.image_dim)
        distributed.broadcast_parameters(member.trainable(), self.world)
        return member

    def save(self, member: _Member) -> None:
        if self.privileged:  # a diagnostic head: saved once at the end, by save_privileged
            return
        if self.world.is_main:
            _save(member, self.cfg, self.backbone, self.checkpoint_root(member.index))
        distributed.barrier(self.world)

    def train_member(self, index: int) -> tuple[_Member, MemberResult]:
        cfg = self.cfg
        member = self.fresh_member(index)
        latest = ckpt.latest_checkpoint(self.checkpoint_root(index)) if cfg.resume else None
        if latest is not None:
            _restore(member, latest, cfg, self.backbone, self.device)
        sampler = PairSampler(len(self.pairs), cfg.batch_size, member.seed)
        sinks = _Sinks(cfg, self.out, index, self.world.is_main, fresh=member.step == 0)
        try:
            while member.step < cfg.steps:
                info = self.step(member, sampler)
                if self.on_step is not None and self.world.is_main:
                    self.on_step(info)
                if info.step % cfg.log_every == 0 or info.step == cfg.steps:
                    values = {
                        k: v
                        for k, v in dataclasses.asdict(info).items()
                        if k not in ("member", "step", "steps")
                    }
                    sinks.write(info.step, values)
                    (log.info if self.world.is_main else log.debug)(
                        "member %d step %d/%d loss %.4f top1 %.3f/%.3f scale %.2f",
                        index, info.step, cfg.steps, info.loss, info.top1_context_to_action,
                        info.top1_action_to_context, info.logit_scale,
                    )  # fmt: skip
                if cfg.val_every and info.step % cfg.val_every == 0 and info.step < cfg.steps:
                    val = self.validate([member.head])
                    if val is not None:
                        sinks.write(info.step, {"val_top1": val[0]})
                saved = (
                    cfg.checkpoint_every and info.step % cfg.checkpoint_every == 0
                ) or info.step == cfg.steps
                if saved:
                    self.save(member)
                if info.step == cfg.interrupt_at:
                    # debug: forget everything held in memory and continue from what was written to disk
                    if not saved:
                        self.save(member)
                    member = self.fresh_member(index)
                    folder = ckpt.step_dir(self.checkpoint_root(index), info.step)
                    _restore(member, folder, cfg, self.backbone, self.device)
            val = self.validate([member.head])
            if val is not None:
                sinks.write(member.step, {"val_top1": val[0]})
        finally:
            sinks.close()
        result = MemberResult(
            member.seed, member.step, member.last_loss, None if val is None else val[0],
            str(self.checkpoint_root(index)),
        )  # fmt: skip
        return member, result


def save_privileged(directory: Path, cfg: TrainConfig, backbone: Backbone, heads: list[VerifierHead]) -> Path:
    """A privileged verifier's heads (type "privileged"; loaded by `cover.eval.privileged`, never served)."""
    meta = checkpoint_meta("privileged", cfg.verifier, backbone, members=len(heads))
    meta["image_dim"] = heads[0].image_dim
    meta["combine"] = cfg.ensemble_combine
    return write_checkpoint(directory, meta, checkpoint_tensors(backbone, {f"members.{i}.": h for i, h in enumerate(heads)}))


def _grounding_labels(
    train: WindowDataset, mirror: MirrorPairs | None, image_tokens: Any, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """TrainConfig.grounding's labels on the device: scene labels, the rows each template names, and those of
    each counterfactual's task (for mirrored rows); errors that name what is missing."""
    if image_tokens is not None:
        raise ValueError("grounding supervises the attention over image patches; the privileged head reads object "
                         "labels instead: set TrainConfig.grounding to 0")
    if train.objects is None:
        raise ValueError("grounding needs the privileged scene labels (LeRobot feature observation.objects): "
                         "generate the data with `cover data generate --scene-labels`, or set grounding to 0")
    named = template_rows(train)
    known = int((named[:, 0] >= 0).sum())
    if not known:
        raise ValueError("grounding: no training window's instruction is a template of the object catalogue, so "
                         "none names an object row; set TrainConfig.grounding to 0")
    log.info("grounding: %d of %d windows name catalogue objects", known, len(train))
    mirror_objects = None
    if mirror is not None:
        if train.counterfactual_objects is None:
            raise ValueError("grounding mirrored rows needs action.counterfactual_objects: regenerate the data with "
                             "`cover data generate`, or set grounding or NegativesConfig.mirror to 0")
        mirror_objects = torch.from_numpy(train.counterfactual_objects).long().to(device)
    return (torch.from_numpy(np.ascontiguousarray(train.objects)).float().to(device),
            torch.from_numpy(named).to(device), mirror_objects)


def _resolve_actions(cfg: TrainConfig, data: WindowDataset) -> TrainConfig:
    """The data decides the action layout (A, C, T); the head is built for it. A head that reads the proprio
    state must be told its size S (`VerifierConfig.state_dim`), which has to be the data's."""
    s = cfg.verifier.state_dim
    if s and (data.states.ndim != 2 or data.states.shape[1] != s):
        raise ValueError(
            f"VerifierConfig.state_dim={s} but the data's proprio states are {tuple(data.states.shape[1:])}; set "
            f"state_dim to {data.states.shape[-1]} (`cover train verifier --proprio` reads it from the data)"
        )
    spec = ActionSpec(dim=data.action_dim, history=data.histories.shape[1], chunk=data.chunks.shape[1])
    if spec == cfg.verifier.actions:
        return cfg
    log.info("action layout from the data: %s (config had %s)", spec, cfg.verifier.actions)
    return dataclasses.replace(cfg, verifier=dataclasses.replace(cfg.verifier, actions=spec))


def _device(cfg: TrainConfig, world: distributed.World) -> torch.device:
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise RuntimeError("device='cuda' but no CUDA device is visible; use device='cpu'")
        return torch.device("cuda", world.local_rank)
    return torch.device("cpu")


@contextlib.contextmanager
def _main_first(world: distributed.World) -> Iterator[None]:
    """The main rank runs the block first (e.g. builds a cache); the others follow and find it built."""
    if not world.is_main:
        distributed.barrier(world)
    yield
    if world.is_main:
        distributed.barrier(world)


def train_verifier(
    cfg: TrainConfig,
    train: WindowDataset,
    val: WindowDataset | None,
    bank: dict[str, list[str]] | None,
    out_dir: str | Path,
    on_step: Callable[[StepInfo], None] | None = None,
    policy_samples: np.ndarray | None = None,
    image_tokens: tuple[TokenTable, TokenTable | None] | None = None,
) -> TrainResult:
    """Train a verifier (or an E-member ensemble) and save it under `out_dir/verifier`.

    train / val: windows split by episode or template (`WindowDataset.split_by_episode` / `split_by_template`);
    bank: {template: [rephrases]} or None (templates only); policy_samples: (N, S, T, A) base-policy chunks at
    the training windows, for `cfg.negatives.policy` (`cover.training.negatives.sample_policy_chunks`). Runs as
    one process or under torchrun (every rank calls this with the same arguments). Returns the held-out top-1
    retrieval of the saved verifier when `val` is given.

    image_tokens: (train, val) tables that replace the image tower's features — the *privileged* diagnostic
    (`cover.eval.privileged`: true object positions instead of pixels); the head is then saved with its own
    image width and cannot be deployed on pixels.
    """
    if cfg.ensemble > 1 and cfg.mode == "end_to_end":
        raise ValueError(
            "ensemble members share one frozen backbone pass; end_to_end mode trains one per member"
        )
    if val is not None:
        shared = sorted(set(np.unique(val.episode).tolist()) & set(np.unique(train.episode).tolist()))
        if shared:
            raise ValueError(
                f"train and val share {len(shared)} episode(s) (e.g. {shared[0]}): validation would score windows "
                "whose neighbours were trained on; split with WindowDataset.split_by_episode or split_by_template"
            )
    cfg = _resolve_actions(cfg, train)
    bank = validate_bank(bank) if bank is not None else None
    out = Path(out_dir)
    world = distributed.setup(cfg.device)
    try:
        if cfg.batch_size % world.size:
            raise ValueError(f"batch_size {cfg.batch_size} must divide evenly over {world.size} processes")
        device = _device(cfg, world)
        if world.is_main:
            _write_json(out / "train_config.json", cfg.to_dict())
        torch.manual_seed(cfg.seed)
        backbone = build_backbone(cfg.verifier.backbone).to(device)
        pairs = rephrase_pairs(train, bank, cfg.max_rephrases)
        val_texts = [] if val is None else [val.instruction(i) for i in range(len(val))]
        texts = list(dict.fromkeys(pairs.texts + val_texts))
        swapped = swapped_valid = None
        if cfg.negatives.instruction:
            if cfg.loss != "info_nce":
                raise ValueError(f"NegativesConfig.instruction adds contexts to InfoNCE's denominator; loss {cfg.loss!r} has none")
            named = swapped_instructions(train, cfg.negatives.seed)
            swapped = [s if s is not None else train.instruction(i) for i, s in enumerate(named)]
            swapped_valid = torch.tensor([s is not None for s in named], device=device)
            texts = list(dict.fromkeys(texts + [s for s in named if s is not None]))
            log.info("swapped-instruction contexts: %d of %d windows", int(swapped_valid.sum()), len(named))
        mirror = mirror_chunks = None
        if cfg.negatives.mirror > 0:
            mirror = MirrorPairs.of(train, bank, cfg.max_rephrases, train.action_stats(), cfg.negatives.duplicate_threshold)
            assert train.counterfactuals is not None
            mirror_chunks = torch.from_numpy(train.counterfactuals).float().to(device)
            texts = list(dict.fromkeys(texts + mirror.texts()))
            log.info("mirrored pairs: %d of %d windows have one (%d templates); %.0f%% of each batch",
                     int(mirror.valid().any(1).sum()), len(train), len(mirror.sets), 100 * cfg.negatives.mirror)
        ground_objects = ground_named = mirror_objects = None
        if cfg.grounding > 0:
            ground_objects, ground_named, mirror_objects = _grounding_labels(train, mirror, image_tokens, device)
        train_cache = val_cache = None
        if image_tokens is not None and cfg.mode != "cached":
            raise ValueError(f"privileged image tokens replace cached features; use mode='cached', not {cfg.mode!r}")
        pixels = cfg.mode == "cached" and image_tokens is None
        with _main_first(world):
            if cfg.mode != "online":
                train_cache = feature_cache(backbone, train.images if pixels else None, texts, cfg.cache)
                if val is not None:
                    val_cache = feature_cache(backbone, val.images if pixels else None, texts, cfg.cache)
        if image_tokens is not None:
            assert train_cache is not None
            train_cache.images = image_tokens[0]
            if val_cache is not None:
                val_cache.images = image_tokens[1]
        online = backbone if cfg.mode != "cached" else None
        negatives = build_negative_bank(train, cfg.negatives, train.action_stats(), policy_samples)
        if negatives is not None:
            log.info("same-scene negatives per row: %d slots, valid share %s", negatives.chunks.shape[1], negatives.share())
        run = _Run(
            cfg, out, world, device, backbone, pairs,
            ContextSource(train, device, online, train_cache), ActionTensors.of(train, device),
            None if val is None else ContextSource(val, device, online, val_cache),
            None if val is None else ActionTensors.of(val, device),
            on_step,
            None if negatives is None else NegativeTensors.of(negatives, device),
            backbone.image_dim if image_tokens is None else int(image_tokens[0].tokens.shape[-1]),
            image_tokens is not None,
            swapped,
            swapped_valid,
            mirror,
            mirror_chunks,
            ground_objects,
            ground_named,
            mirror_objects,
        )  # fmt: skip
        log.info(
            "training on %d pairs (%d windows x rephrases), %d process(es)",
            len(pairs),
            len(train),
            world.size,
        )
        members, results = [], []
        for index in range(cfg.ensemble):
            member, result = run.train_member(index)
            members.append(member)
            results.append(result)
        heads = [m.head for m in members]
        final = run.validate(heads)
        verifier_dir = out / "verifier"
        if world.is_main and image_tokens is not None:
            save_privileged(verifier_dir, cfg, backbone, heads)
        elif world.is_main:
            model: Verifier | VerifierEnsemble
            if len(heads) == 1:
                model = Verifier(cfg.verifier, backbone, heads[0])
            else:
                model = VerifierEnsemble(backbone, heads, cfg.verifier, cfg.ensemble_combine)
            model.save_pretrained(verifier_dir)
        result = TrainResult(
            out_dir=str(out),
            verifier_dir=str(verifier_dir),
            val_top1=None if final is None else final[0],
            val_pool=None if final is None else final[1],
            chance=None if final is None else 1.0 / final[1],
            members=results,
            train_pairs=len(pairs),
            val_windows=0 if val is None else len(val),
            mirror_windows=0 if mirror is None else int(mirror.valid().any(1).sum()),
        )
        if world.is_main:
            _write_json(out / "result.json", result.to_dict())
        distributed.barrier(world)
        return result
    finally:
        distributed.teardown(world)


__all__ = ["PairSampler", "StepInfo", "TrainResult", "build_optimizer", "lr_at", "train_verifier"]
