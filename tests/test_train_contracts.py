"""Trainer contracts: metrics sinks line by line, what saves leave on disk, device resolution, and input tensors."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from cover.data.augment import rephrase_pairs
from cover.data.features import FeatureCache, TokenTable
from cover.data.synthetic import SyntheticConfig, make_synthetic, rephrase_bank
from cover.data.windows import WindowDataset
from cover.training import checkpoint as ckpt
from cover.training import distributed, trainer
from cover.training.config import TrainConfig
from cover.training.inputs import ActionTensors, ContextSource
from cover.training.negatives import NegativeBank
from cover.training.trainer import PairSampler, save_privileged, train_verifier
from cover.types import ActionSpec
from cover.verifier import CheckpointError, Verifier, VerifierHead, read_checkpoint
from test_train_wiring import _cfg
from tiny_backbone import TinyBackbone, tiny_backbones

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# a device other than the CPU that needs no accelerator: tensors placed there show where they went
META = torch.device("meta")
TRAIN_KEYS = ["loss", "top1_context_to_action", "top1_action_to_context", "logit_scale", "lr", "grad_norm"]


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _naive_lr(step: int, cfg: TrainConfig) -> float:
    """Warmup to lr over warmup_steps (step is 0-based), then cosine to lr * min_lr_ratio at cfg.steps."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    low = cfg.lr * cfg.min_lr_ratio
    return low + (cfg.lr - low) * (1 + math.cos(math.pi * t)) / 2


def _hand_windows(n: int = 4, history: int = 2, chunk: int = 3, dim: int = 2) -> WindowDataset:
    """n windows whose every value says where it came from: histories[i, c, a] = 100 i + 10 c + a (float64)."""
    i, c, a = np.meshgrid(np.arange(n), np.arange(history), np.arange(dim), indexing="ij")
    histories = (100.0 * i + 10.0 * c + a).astype(np.float64)
    i, t, a = np.meshgrid(np.arange(n), np.arange(chunk), np.arange(dim), indexing="ij")
    chunks = (-100.0 * i - 10.0 * t - a).astype(np.float64)
    images = (np.arange(n * 2 * 2 * 3) % 251).astype(np.uint8).reshape(n, 2, 2, 3)
    history_mask = np.arange(history)[None, :] >= (np.arange(n) % (history + 1))[:, None]
    chunk_mask = np.arange(chunk)[None, :] < (chunk - np.arange(n) % chunk)[:, None]
    return WindowDataset(
        images=images, states=np.arange(3 * n, dtype=np.float32).reshape(n, 3), histories=histories, history_mask=history_mask,
        chunks=chunks, chunk_mask=chunk_mask, task_index=np.zeros(n, np.int64), episode=np.arange(n),
        timestep=np.zeros(n, np.int64), tasks=["push the block"],
    )  # fmt: skip


# -- device and action layout ------------------------------------------------------------------------------------
def test_device_resolution_follows_the_config_and_the_local_rank(monkeypatch):
    world = distributed.World(rank=1, size=2, local_rank=1)
    for visible in (False, True):
        monkeypatch.setattr(torch.cuda, "is_available", lambda visible=visible: visible)
        assert trainer._device(TrainConfig(device="cpu"), world) == torch.device("cpu")
        expected = torch.device("cuda", 1) if visible else torch.device("cpu")
        assert trainer._device(TrainConfig(device="auto"), world) == expected
    assert trainer._device(TrainConfig(device="cuda"), world) == torch.device("cuda", 1)
    assert trainer._device(TrainConfig(device="cuda"), distributed.World()) == torch.device("cuda", 0)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RuntimeError, match="no CUDA device"):
        trainer._device(TrainConfig(device="cuda"), world)


def test_the_action_layout_is_taken_from_the_data(tmp_path):
    data = _hand_windows(history=2, chunk=3, dim=5)
    cfg = TrainConfig.preset("debug")
    assert cfg.verifier.actions != ActionSpec(dim=5, history=2, chunk=3)
    resolved = trainer._resolve_actions(cfg, data)
    assert resolved.verifier.actions == ActionSpec(dim=5, history=2, chunk=3)
    unchanged = dataclasses.replace(resolved.verifier, actions=cfg.verifier.actions)
    assert unchanged == cfg.verifier  # only the layout changed
    assert trainer._resolve_actions(resolved, data) is resolved  # already matching: the config as given
    # end to end: a run on windows of 3 past and 2 future steps saves a verifier built for that layout
    synthetic = make_synthetic(
        SyntheticConfig(episodes=4, episode_length=8, image_size=32, history=3, chunk=2)
    )
    with tiny_backbones():
        result = train_verifier(_cfg(tmp_path, steps=1), synthetic, None, None, tmp_path / "run")
        saved = Verifier.from_pretrained(result.verifier_dir)
    assert saved.config.actions == ActionSpec(dim=synthetic.action_dim, history=3, chunk=2)


# -- the tensors the head gets ---------------------------------------------------------------------------------
def test_action_tensors_hold_the_dataset_windows_as_float_and_bool():
    data = _hand_windows()
    actions = ActionTensors.of(data, torch.device("cpu"))
    torch.testing.assert_close(
        actions.histories, torch.tensor(data.histories, dtype=torch.float32), rtol=0, atol=0
    )
    torch.testing.assert_close(actions.chunks, torch.tensor(data.chunks, dtype=torch.float32), rtol=0, atol=0)
    assert actions.history_mask.dtype == torch.bool and actions.chunk_mask.dtype == torch.bool
    assert actions.history_mask.tolist() == data.history_mask.tolist()
    assert actions.chunk_mask.tolist() == data.chunk_mask.tolist()
    histories, chunks, history_mask, chunk_mask = actions.rows(torch.tensor([2, 0]))  # encode_actions' order
    assert histories[0, 1, 1].item() == 211.0 and histories[1, 0, 0].item() == 0.0
    assert chunks[0, 2, 1].item() == -221.0
    assert history_mask.tolist() == data.history_mask[[2, 0]].tolist()
    assert chunk_mask.tolist() == data.chunk_mask[[2, 0]].tolist()


def test_action_tensors_move_every_field_to_the_training_device():
    on_device = ActionTensors.of(_hand_windows(), META)
    fields = dataclasses.asdict(on_device)
    assert {k: v.device for k, v in fields.items()} == {k: META for k in fields}
    assert on_device.histories.dtype == torch.float32 and on_device.chunk_mask.dtype == torch.bool


def _hand_cache(n: int, with_images: bool = True) -> FeatureCache:
    """Image row i holds tokens i + [0, 0.5, ...]; text row r holds -(r + 1); masks say how many tokens are real."""
    image_tokens = (np.arange(n)[:, None, None] + 0.5 * np.arange(6).reshape(1, 2, 3)).astype(np.float16)
    image_mask = np.array([[True, i % 2 == 0] for i in range(n)])
    text_tokens = -(np.arange(3)[:, None, None] + 1 + np.zeros((1, 2, 4))).astype(np.float16)
    text_mask = np.array([[True, False], [True, True], [True, False]])
    return FeatureCache(
        images=TokenTable(image_tokens, image_mask, Path("img")) if with_images else None,
        texts=TokenTable(text_tokens, text_mask, Path("txt")),
        text_index={"go left": 0, "pick it up": 1, "stop": 2},
    )


class RecordingBackbone:
    """The towers' interface: records what it is given, returns tokens that name the frame or string it saw."""

    def __init__(self) -> None:
        self.frames: list[torch.Tensor] = []
        self.texts: list[list[str]] = []

    def encode_images(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.frames.append(frames)
        tokens = frames.float().flatten(1)[:, None, :]  # (B, 1, 12)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=frames.device)

    def encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        self.texts.append(list(texts))
        tokens = torch.tensor([[[float(len(t))]] for t in texts])
        return tokens, torch.ones(len(texts), 1, dtype=torch.bool)


def test_context_source_gathers_cached_rows_and_instructions():
    data = _hand_windows()
    cache = _hand_cache(len(data))
    image, image_mask, text, text_mask, states = ContextSource(data, torch.device("cpu"), None, cache).context(
        np.array([3, 1, 3]), ["stop", "go left", "pick it up"]
    )
    torch.testing.assert_close(states, torch.from_numpy(data.states[[3, 1, 3]]), rtol=0, atol=0)
    offsets = 0.5 * torch.arange(6.0).reshape(1, 2, 3)
    expected_image = torch.tensor([3.0, 1.0, 3.0])[:, None, None] + offsets
    torch.testing.assert_close(image, expected_image, rtol=0, atol=0)
    assert image_mask.tolist() == [[True, False], [True, False], [True, False]]
    torch.testing.assert_close(
        text, -torch.tensor([3.0, 1.0, 2.0])[:, None, None].expand(3, 2, 4), rtol=0, atol=0
    )
    assert text_mask.tolist() == [[True, False], [True, False], [True, True]]
    assert image.dtype == text.dtype == torch.float32 and image_mask.dtype == text_mask.dtype == torch.bool
    with pytest.raises(KeyError, match="not in the text cache"):
        ContextSource(data, torch.device("cpu"), None, cache).context(np.array([0]), ["jump"])
    with pytest.raises(ValueError, match="needs a feature cache, a backbone"):
        ContextSource(data, torch.device("cpu"))


def test_context_source_encodes_frames_and_strings_with_the_backbone():
    data = _hand_windows()
    backbone = RecordingBackbone()
    rows = np.array([2, 0])
    image, image_mask, text, text_mask, _ = ContextSource(data, torch.device("cpu"), backbone, None).context(
        rows, ["stop", "go left"]
    )
    assert len(backbone.frames) == 1 and backbone.frames[0].dtype == torch.uint8
    assert torch.equal(backbone.frames[0], torch.from_numpy(data.images[rows]))  # the rows' frames, as stored
    torch.testing.assert_close(image, torch.from_numpy(data.images[rows]).float().reshape(2, 1, 12))
    assert backbone.texts == [["stop", "go left"]] and text[:, 0, 0].tolist() == [4.0, 7.0]
    # frames from the tower, instructions from the cache (end-to-end mode)
    backbone = RecordingBackbone()
    mixed = ContextSource(data, torch.device("cpu"), backbone, _hand_cache(len(data), with_images=False))
    _, _, text, text_mask, _ = mixed.context(rows, ["pick it up", "stop"])
    assert len(backbone.frames) == 1 and backbone.texts == []
    assert text[:, 0, 0].tolist() == [-2.0, -3.0] and text_mask.tolist() == [[True, True], [True, False]]


def test_context_source_returns_every_input_on_its_device():
    data = _hand_windows()
    rows, texts = np.array([1, 2]), ["stop", "go left"]
    cached = ContextSource(data, META, None, _hand_cache(len(data))).context(rows, texts)
    assert [t.device for t in cached] == [META] * 5
    backbone = RecordingBackbone()
    mixed = ContextSource(data, META, backbone, _hand_cache(len(data), with_images=False)).context(
        rows, texts
    )
    assert backbone.frames[0].device == META  # the frames go to the device before the tower sees them
    assert [t.device for t in mixed] == [META] * 5


# -- one training step -----------------------------------------------------------------------------------------
def _naive_sigmoid(
    ctx: torch.Tensor, act: torch.Tensor, scale: float, bias: float, windows: np.ndarray
) -> float:
    """SigLIP pair by pair: label +1 for the same window (its rephrases included), -1 otherwise; sum / B."""
    total = 0.0
    for i in range(len(ctx)):
        for j in range(len(act)):
            label = 1.0 if windows[i] == windows[j] else -1.0
            z = label * (scale * float(ctx[i] @ act[j]) + bias)
            total += math.log1p(math.exp(-z))
    return total / len(ctx)


def _naive_top1(ctx: torch.Tensor, act: torch.Tensor, windows: np.ndarray) -> tuple[float, float]:
    """Row i's best action (and action j's best context) is a hit when it belongs to the same window."""
    n = len(ctx)
    sims = [[float(ctx[i] @ act[j]) for j in range(n)] for i in range(n)]
    f2a = sum(windows[max(range(n), key=lambda j: sims[i][j])] == windows[i] for i in range(n)) / n
    a2f = sum(windows[max(range(n), key=lambda i: sims[i][j])] == windows[j] for j in range(n)) / n
    return f2a, a2f


@pytest.mark.parametrize("loss", ["info_nce", "sigmoid"])
def test_step_metrics_match_a_naive_loss_and_top1_of_the_batch(tmp_path, tiny_split, monkeypatch, loss):
    train, _ = tiny_split
    bank = rephrase_bank()
    seen: list[dict] = []
    name = "sigmoid_loss" if loss == "sigmoid" else "info_nce"
    real = getattr(trainer, name)

    def spy(context, actions, scale, *args, **kwargs):
        bias = float(torch.as_tensor(args[0]).detach()) if args else 0.0
        seen.append({"ctx": context.detach().clone(), "act": actions.detach().clone(),
                     "scale": float(torch.as_tensor(scale).detach()), "bias": bias})  # fmt: skip
        return real(context, actions, scale, *args, **kwargs)

    monkeypatch.setattr(trainer, name, spy)
    infos: list[trainer.StepInfo] = []
    cfg = _cfg(tmp_path, loss=loss)
    with tiny_backbones():
        train_verifier(cfg, train, None, bank, tmp_path / "run", on_step=infos.append)
    assert len(seen) == len(infos) == cfg.steps
    pairs = rephrase_pairs(train, bank, cfg.max_rephrases)
    sampler = PairSampler(len(pairs), cfg.batch_size, cfg.seed)
    for step, (record, info) in enumerate(zip(seen, infos)):
        windows = pairs.window[sampler.batch(step)]
        assert len(np.unique(windows)) < len(windows), "the batch must hold two rephrases of one window"
        if loss == "sigmoid":
            expected = _naive_sigmoid(record["ctx"], record["act"], record["scale"], record["bias"], windows)
            assert info.loss == pytest.approx(expected, rel=1e-5)
            unmasked = _naive_sigmoid(
                record["ctx"], record["act"], record["scale"], record["bias"], np.arange(len(windows))
            )
            assert abs(unmasked - expected) > 1e-3  # rephrases as negatives would change the number
        f2a, a2f = _naive_top1(record["ctx"], record["act"], windows)
        assert isinstance(info.top1_context_to_action, float) and isinstance(
            info.top1_action_to_context, float
        )
        assert (info.top1_context_to_action, info.top1_action_to_context) == pytest.approx((f2a, a2f))
        assert (info.member, info.step, info.steps) == (0, step + 1, cfg.steps)
        assert info.lr == pytest.approx(_naive_lr(step, cfg))


def test_micro_batch_size_splits_each_local_batch(tmp_path, tiny_split, monkeypatch):
    train, _ = tiny_split
    sizes: list[list[int]] = []

    class Enough(Exception):
        pass

    def spy(embed, micro, loss_fn, device=None):
        sizes.append([len(m) for m in micro])
        raise Enough

    monkeypatch.setattr(trainer, "grad_cache_step", spy)
    expected = {0: [16], 1: [1] * 16, 5: [5, 5, 5, 1], 15: [15, 1], 16: [16], 40: [16]}
    with tiny_backbones():
        for micro_batch_size in expected:
            with pytest.raises(Enough):
                train_verifier(
                    _cfg(tmp_path, micro_batch_size=micro_batch_size), train, None, None, tmp_path / "run"
                )
    assert dict(zip(expected, sizes)) == expected


def test_the_step_loss_is_averaged_over_ranks_on_the_training_device(tmp_path, tiny_split, monkeypatch):
    train, _ = tiny_split
    devices: list[object] = []
    real = distributed.all_mean

    def spy(value, world, *args, **kwargs):
        devices.append(args[0] if args else kwargs.get("device", "not given"))
        return real(value, world, *args, **kwargs)

    # under NCCL a reduction works on CUDA tensors only: the trainer must name its device, not rely on the default
    monkeypatch.setattr(distributed, "all_mean", spy)
    with tiny_backbones():
        train_verifier(_cfg(tmp_path), train, None, None, tmp_path / "run")
    assert devices == [torch.device("cpu")] * 2


# -- what a run writes -----------------------------------------------------------------------------------------
def test_metrics_jsonl_holds_each_logged_step_then_its_validation(tmp_path, tiny_split):
    train, val = tiny_split
    infos: list[trainer.StepInfo] = []
    cfg = _cfg(tmp_path, steps=5, log_every=2, val_every=2)
    with tiny_backbones():
        result = train_verifier(cfg, train, val, None, tmp_path / "run", on_step=infos.append)
    lines = _lines(tmp_path / "run" / "member-0" / "metrics.jsonl")
    # log_every 2: steps 2, 4 and the last; val_every 2: after steps 2 and 4, then the final validation
    assert [(line["step"], sorted(line)) for line in lines] == [
        (2, sorted(["step", *TRAIN_KEYS])), (2, ["step", "val_top1"]),
        (4, sorted(["step", *TRAIN_KEYS])), (4, ["step", "val_top1"]),
        (5, sorted(["step", *TRAIN_KEYS])), (5, ["step", "val_top1"]),
    ]  # fmt: skip
    for line in lines:
        if "loss" in line:
            info = infos[line["step"] - 1]
            assert line == {"step": info.step, "loss": info.loss, "top1_context_to_action": info.top1_context_to_action,
                            "top1_action_to_context": info.top1_action_to_context, "logit_scale": info.logit_scale,
                            "lr": info.lr, "grad_norm": info.grad_norm}  # fmt: skip
            assert all(isinstance(line[k], float) for k in TRAIN_KEYS)
            assert (
                0.0 <= line["top1_context_to_action"] <= 1.0 and 0.0 <= line["top1_action_to_context"] <= 1.0
            )
            assert line["lr"] == pytest.approx(_naive_lr(line["step"] - 1, cfg))
        else:
            assert 0.0 <= line["val_top1"] <= 1.0
    assert lines[-1]["val_top1"] == result.members[0].val_top1


def test_result_counts_the_training_pairs_and_validation_windows(tmp_path, tiny_split):
    train, val = tiny_split
    bank = rephrase_bank()
    # every window under its template and each distinct rephrase of it
    per_window = [len({train.instruction(i), *bank[train.instruction(i)]}) for i in range(len(train))]
    with tiny_backbones():
        result = train_verifier(_cfg(tmp_path, steps=1), train, val, bank, tmp_path / "run")
        alone = train_verifier(_cfg(tmp_path, steps=1), train, None, None, tmp_path / "alone")
    assert (result.train_pairs, result.val_windows) == (sum(per_window), len(val))
    assert result.val_pool == 8 and result.chance == pytest.approx(1 / 8) and result.val_top1 is not None
    on_disk = json.loads((tmp_path / "run" / "result.json").read_text())
    assert (on_disk["train_pairs"], on_disk["val_windows"]) == (sum(per_window), len(val))
    assert (alone.train_pairs, alone.val_windows, alone.val_top1) == (len(train), 0, None)
    assert json.loads((tmp_path / "alone" / "result.json").read_text())["val_windows"] == 0


def test_online_mode_runs_the_towers_and_writes_no_feature_cache(tmp_path, tiny_split):
    train, val = tiny_split
    with tiny_backbones():
        result = train_verifier(_cfg(tmp_path, mode="online"), train, val, None, tmp_path / "run")
    cache = tmp_path / "cache"
    assert not cache.exists() or not any(cache.iterdir())
    assert result.val_top1 is not None and len(result.members) == 1
    assert (Path(result.verifier_dir) / "model.safetensors").is_file()


def test_every_training_log_record_renders(tmp_path, tiny_split, caplog):
    train, _ = tiny_split
    caplog.set_level(logging.INFO, logger="cover.training")
    with tiny_backbones():
        train_verifier(_cfg(tmp_path, steps=3), train, None, None, tmp_path / "run")
    messages = [r.getMessage() for r in caplog.records]  # a record whose arguments do not fit raises here
    for step in (1, 2, 3):
        assert any(f"member 0 step {step}/3 " in m for m in messages), messages


def test_checkpoints_record_seed_and_last_loss_and_a_finished_run_resumes_to_them(tmp_path, tiny_split):
    train, _ = tiny_split
    losses: dict[int, list[float]] = {0: [], 1: []}
    cfg = _cfg(tmp_path, steps=3, ensemble=2, checkpoint_every=1, keep_checkpoints=2)
    with tiny_backbones():
        first = train_verifier(
            cfg, train, None, None, tmp_path / "run", on_step=lambda i: losses[i.member].append(i.loss)
        )
        for member in (0, 1):
            root = tmp_path / "run" / f"member-{member}" / "checkpoints"
            assert [p.name for p in ckpt.list_checkpoints(root)] == ["step-00000002", "step-00000003"]
            state = ckpt.load_trainer_state(root / "step-00000003")
            assert state.step == 3 and state.meta["seed"] == member
            assert state.meta["last_loss"] == losses[member][-1] == first.members[member].final_loss
            assert (
                json.loads((root / "step-00000003" / ckpt.STATE_JSON).read_text())["last_loss"]
                == losses[member][-1]
            )
        again = train_verifier(
            cfg, train, None, None, tmp_path / "run", on_step=lambda i: losses[i.member].append(i.loss)
        )
    assert [len(v) for v in losses.values()] == [3, 3]  # nothing left to train
    assert [m.final_loss for m in again.members] == [losses[0][-1], losses[1][-1]]


def test_an_end_to_end_checkpoint_carries_the_trained_image_tower(tmp_path, tiny_split):
    train, _ = tiny_split
    cfg = _cfg(tmp_path, steps=2, mode="end_to_end")
    with tiny_backbones():
        train_verifier(cfg, train, None, None, tmp_path / "run")
        fresh = TinyBackbone(cfg.verifier.backbone).image_tower.state_dict()
    folder = ckpt.latest_checkpoint(tmp_path / "run" / "member-0" / "checkpoints")
    assert folder is not None and folder.name == "step-00000002"
    saved = load_file(str(folder / "model.safetensors"))
    final = load_file(str(tmp_path / "run" / "verifier" / "model.safetensors"))
    tower = {k: v for k, v in saved.items() if k.startswith("backbone.image_tower.")}
    assert set(tower) == {"backbone.image_tower." + k for k in fresh}
    for k, v in tower.items():
        torch.testing.assert_close(
            v, final[k], rtol=0, atol=0, msg=k
        )  # the checkpoint holds the trained tower
    init = [torch.equal(v, fresh[k.removeprefix("backbone.image_tower.")]) for k, v in tower.items()]
    assert not all(init)  # ... not the one it started from


def test_save_privileged_writes_every_head_under_a_privileged_checkpoint(tmp_path):
    from cover.eval.privileged import PrivilegedVerifier

    cfg = TrainConfig.preset("debug", ensemble_combine="scores")
    backbone = TinyBackbone(cfg.verifier.backbone).freeze()
    heads = []
    for seed in (3, 4):
        torch.manual_seed(seed)
        heads.append(VerifierHead(cfg.verifier, 9, backbone.text_dim))
    directory = save_privileged(tmp_path / "priv", cfg, backbone, heads)
    assert directory == tmp_path / "priv"
    assert sorted(p.name for p in directory.iterdir()) == ["config.json", "model.safetensors"]
    meta, tensors = read_checkpoint(directory, expected_type="privileged")
    assert (meta["type"], meta["members"], meta["image_dim"], meta["combine"]) == (
        "privileged",
        2,
        9,
        "scores",
    )
    assert meta["backbone_cache_key"] == backbone.cache_key and meta["config"] == cfg.verifier
    expected = {f"members.{i}.{k}": v for i, h in enumerate(heads) for k, v in h.state_dict().items()}
    assert set(tensors) == set(expected)  # the heads only: a frozen tower is not copied
    for k, v in expected.items():
        torch.testing.assert_close(tensors[k], v, rtol=0, atol=0, msg=k)
    loaded = PrivilegedVerifier(directory, [], backbone=backbone)
    assert loaded.combine == "scores" and len(loaded.heads) == 2
    assert torch.equal(
        loaded.heads[1].state_dict()["action_out.weight"], heads[1].state_dict()["action_out.weight"]
    )
    with pytest.raises(CheckpointError, match="privileged"):
        Verifier.from_pretrained(directory, backbone=backbone)  # never served as a verifier


# -- the sinks -------------------------------------------------------------------------------------------------
class FakeWandb(types.ModuleType):
    """The part of `wandb` the sinks use: init -> a run that records log() and finish()."""

    def __init__(self) -> None:
        super().__init__("wandb")
        self.inits: list[dict] = []
        self.logged: list[tuple[dict, int]] = []
        self.finished = 0

    def init(self, **kwargs):
        self.inits.append(kwargs)
        return self

    def log(self, values, step=None):
        self.logged.append((dict(values), step))

    def finish(self):
        self.finished += 1


def _tensorboard_scalars(folder: Path) -> list[tuple[str, int, float]]:
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    out = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            for value in event.summary.value:  # the loader turns simple_value scalars into 0-d tensors
                number = value.tensor.float_val[0] if value.HasField("tensor") else value.simple_value
                out.append((value.tag, int(event.step), round(float(number), 6)))
    return out


def test_sinks_write_the_same_values_to_jsonl_tensorboard_and_wandb(tmp_path, monkeypatch):
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    cfg = TrainConfig.preset("debug", tensorboard=True, wandb_project="proj")
    out = tmp_path / "not" / "yet" / "run"  # no folder exists yet
    sinks = trainer._Sinks(cfg, out, 1, active=True)
    sinks.write(3, {"loss": 0.5, "lr": 0.25})
    sinks.write(7, {"val_top1": 0.125})
    sinks.close()
    assert _lines(out / "member-1" / "metrics.jsonl") == [
        {"step": 3, "loss": 0.5, "lr": 0.25},
        {"step": 7, "val_top1": 0.125},
    ]
    assert sorted(_tensorboard_scalars(out / "tensorboard" / "member-1")) == [
        ("loss", 3, 0.5),
        ("lr", 3, 0.25),
        ("val_top1", 7, 0.125),
    ]
    assert fake.logged == [({"loss": 0.5, "lr": 0.25}, 3), ({"val_top1": 0.125}, 7)]
    assert (
        fake.inits == [{"project": "proj", "config": cfg.to_dict(), "name": "run-m1"}] and fake.finished == 1
    )
    # off the main rank: nothing is written, nothing is started
    idle = trainer._Sinks(cfg, tmp_path / "other", 0, active=False)
    idle.write(1, {"loss": 1.0})
    idle.close()
    assert not (tmp_path / "other").exists() and len(fake.inits) == 1 and fake.finished == 1


# -- what train_verifier writes and returns (ensembles, privileged tokens, every sink) ---------------------------
def test_write_json_creates_missing_folders_and_leaves_only_the_file(tmp_path):
    target = tmp_path / "a" / "b" / "c" / "out.json"  # three folders that do not exist yet
    trainer._write_json(target, {"name": "run", "sizes": [1, 2], "where": Path("x") / "y"})
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "a", "a/b", "a/b/c", "a/b/c/out.json",
    ]  # fmt: skip
    # two-space indent, non-JSON values (a Path) as their str
    assert target.read_text() == '{\n  "name": "run",\n  "sizes": [\n    1,\n    2\n  ],\n  "where": "x/y"\n}'
    trainer._write_json(target, {"name": "again"})  # an existing file is replaced whole, not appended to
    assert json.loads(target.read_text()) == {"name": "again"}
    assert [p.name for p in target.parent.iterdir()] == ["out.json"]  # no temporary file left beside it
    circular: list = []
    circular.append(circular)
    with pytest.raises(ValueError, match="Circular"):
        trainer._write_json(target, {"bad": circular})
    assert json.loads(target.read_text()) == {"name": "again"}  # a failed write leaves the old file intact


def test_a_run_into_a_folder_several_levels_deep_writes_its_config_and_result(tmp_path, tiny_split):
    train, _ = tiny_split
    out = tmp_path / "runs" / "2024" / "exp" / "run"  # none of these folders exists yet
    cfg = _cfg(tmp_path, steps=1)
    with tiny_backbones():
        result = train_verifier(cfg, train, None, None, out)
    assert json.loads((out / "train_config.json").read_text()) == json.loads(
        json.dumps(cfg.to_dict(), default=str)
    )
    assert json.loads((out / "result.json").read_text()) == json.loads(json.dumps(result.to_dict()))
    assert result.out_dir == str(out) and result.verifier_dir == str(out / "verifier")


@pytest.mark.parametrize("combine", ["embeddings", "scores"])
def test_an_ensemble_is_saved_with_its_combine_rule_and_every_members_final_head(
    tmp_path, tiny_split, combine
):
    from cover.ensemble import VerifierEnsemble, load_verifier

    train, _ = tiny_split
    cfg = _cfg(tmp_path, steps=1, ensemble=2, ensemble_combine=combine)
    with tiny_backbones():
        result = train_verifier(cfg, train, None, None, tmp_path / "run")
        saved = load_verifier(result.verifier_dir)
        finals = [
            Verifier.from_pretrained(ckpt.latest_checkpoint(Path(m.checkpoint_dir))) for m in result.members
        ]
    assert json.loads((Path(result.verifier_dir) / "config.json").read_text())["combine"] == combine
    assert isinstance(saved, VerifierEnsemble) and saved.combine == combine and len(saved) == 2
    for head, final in zip(saved.heads, finals):
        expected = final.head.state_dict()
        for k, v in head.state_dict().items():
            torch.testing.assert_close(v, expected[k], rtol=0, atol=0, msg=k)
    # "scores" keeps each member's embedding side by side; "embeddings" averages them into one
    histories = torch.zeros(3, cfg.verifier.actions.history, cfg.verifier.actions.dim)
    chunks = torch.ones(3, cfg.verifier.actions.chunk, cfg.verifier.actions.dim)
    with torch.no_grad():
        width = saved.encode_actions(histories, chunks).shape[-1]
    assert width == (2 if combine == "scores" else 1) * cfg.verifier.embed_dim


def _token_table(n: int, tokens: int, width: int, seed: int) -> TokenTable:
    rng = np.random.default_rng(seed)
    mask = np.arange(tokens)[None, :] <= (np.arange(n) % tokens)[:, None]  # 1 .. P real tokens, first kept
    return TokenTable(rng.normal(size=(n, tokens, width)).astype(np.float32), mask, Path(f"priv-{seed}"))


def test_privileged_tokens_train_heads_of_their_own_width_saved_once_as_privileged(tmp_path, tiny_split):
    train, val = tiny_split
    width = 7  # not the backbone's image width (32): the heads must be built for the tokens
    tokens = (_token_table(len(train), 3, width, 1), _token_table(len(val), 3, width, 2))
    cfg = _cfg(tmp_path, steps=2, ensemble=2, ensemble_combine="scores", checkpoint_every=1)
    assert cfg.verifier.backbone.image_width != width
    with tiny_backbones():
        result = train_verifier(cfg, train, val, None, tmp_path / "run", image_tokens=tokens)
        with pytest.raises(ValueError, match="privileged image tokens replace cached features"):
            train_verifier(
                _cfg(tmp_path, mode="online"), train, val, None, tmp_path / "x", image_tokens=tokens
            )
    meta, tensors = read_checkpoint(result.verifier_dir, expected_type="privileged")
    assert (meta["members"], meta["image_dim"], meta["combine"]) == (2, width, "scores")
    for i in range(2):
        assert tensors[f"members.{i}.image_proj.1.weight"].shape == (cfg.verifier.width, width)
        torch.manual_seed(cfg.seed + i)  # what member i started from
        init = VerifierHead(cfg.verifier, width, 12).state_dict()["image_proj.1.weight"]
        assert not torch.equal(tensors[f"members.{i}.image_proj.1.weight"], init)  # trained
    # a diagnostic head is never checkpointed for resumption
    assert not any((tmp_path / "run" / f"member-{i}" / "checkpoints").exists() for i in range(2))
    assert (
        [m.steps for m in result.members] == [2, 2] and result.val_pool == 8 and result.val_top1 is not None
    )
    assert json.loads((tmp_path / "run" / "result.json").read_text()) == json.loads(
        json.dumps(result.to_dict())
    )


def test_every_sink_gets_the_training_metrics_but_not_the_step_counters(tmp_path, tiny_split, monkeypatch):
    train, val = tiny_split
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    infos: list[trainer.StepInfo] = []
    cfg = _cfg(tmp_path, steps=2, log_every=1, tensorboard=True, wandb_project="proj")
    with tiny_backbones():
        train_verifier(cfg, train, val, None, tmp_path / "run", on_step=infos.append)
    expected = [({k: getattr(info, k) for k in TRAIN_KEYS}, info.step) for info in infos]
    assert [(values, step) for values, step in fake.logged if "loss" in values] == expected
    assert [sorted(values) for values, _ in fake.logged] == [sorted(TRAIN_KEYS)] * 2 + [["val_top1"]]
    scalars = _tensorboard_scalars(tmp_path / "run" / "tensorboard" / "member-0")
    assert sorted({tag for tag, _, _ in scalars}) == sorted([*TRAIN_KEYS, "val_top1"])
    assert sorted((tag, step) for tag, step, _ in scalars) == sorted(
        [(k, s) for s in (1, 2) for k in TRAIN_KEYS] + [("val_top1", 2)]
    )
    assert [sorted(line) for line in _lines(tmp_path / "run" / "member-0" / "metrics.jsonl")] == [
        sorted(["step", *TRAIN_KEYS])
    ] * 2 + [["step", "val_top1"]]


# -- mixed precision and the pair sampler ------------------------------------------------------------------------
def _run_on(device: str, precision: str) -> trainer._Run:
    cfg = TrainConfig.preset("debug", precision=precision, device="cpu")
    none = dict.fromkeys(
        ["backbone", "pairs", "train_source", "train_actions", "val_source", "val_actions", "on_step"]
    )
    return trainer._Run(
        cfg=cfg, out=Path("."), world=distributed.World(), device=torch.device(device), **none
    )


def test_autocast_is_bf16_when_asked_or_on_cuda_and_off_otherwise(monkeypatch):
    a = torch.ones(2, 3)
    default = torch.get_autocast_dtype("cpu")
    # a changed process default must not change the trainer's dtype
    torch.set_autocast_dtype("cpu", torch.float16)
    try:
        with _run_on("cpu", "bf16").autocast():
            assert torch.is_autocast_enabled("cpu") and (a @ a.T).dtype == torch.bfloat16
    finally:
        torch.set_autocast_dtype("cpu", default)
    for precision in ("fp32", "auto"):  # auto on the CPU: full precision
        with _run_on("cpu", precision).autocast():
            assert not torch.is_autocast_enabled("cpu") and (a @ a.T).dtype == torch.float32
    with _run_on("cpu", "bf16").autocast():
        assert (a @ a.T).dtype == torch.bfloat16
    assert not torch.is_autocast_enabled("cpu")  # and it is off again after the block
    # on CUDA (not entered: there may be no GPU here) auto and bf16 both autocast to bfloat16, not CUDA's float16
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for precision in ("auto", "bf16"):
        with pytest.warns(UserWarning, match="CUDA is not available"):
            ctx = _run_on("cuda", precision).autocast()
        assert isinstance(ctx, torch.autocast) and (ctx.device, ctx.fast_dtype) == ("cuda", torch.bfloat16)
    assert not isinstance(_run_on("cuda", "fp32").autocast(), torch.autocast)


def _naive_batches(num_pairs: int, batch_size: int, seed: int, steps: int) -> list[list[int]]:
    """Epoch e is rng([seed, e]).permutation(N) cut into N // B whole batches (the ragged tail dropped)."""
    out: list[list[int]] = []
    epoch = 0
    while len(out) < steps:
        order = np.random.default_rng([seed, epoch]).permutation(num_pairs).tolist()
        out += [order[i * batch_size : (i + 1) * batch_size] for i in range(num_pairs // batch_size)]
        epoch += 1
    return out[:steps]


def test_pair_sampler_batches_are_a_pure_function_of_seed_and_step():
    n, b = 11, 3  # 3 whole batches per epoch, 2 pairs left out of each
    expected = _naive_batches(n, b, 5, 9)
    sampler = PairSampler(n, b, 5)
    assert [sampler.batch(s).tolist() for s in range(9)] == expected
    for s in (7, 0, 4, 4, 8, 1):  # any order, any repeat, a fresh sampler: the same batch
        assert sampler.batch(s).tolist() == expected[s] == PairSampler(n, b, 5).batch(s).tolist()
    for epoch in range(3):
        seen = sum(expected[3 * epoch : 3 * epoch + 3], [])
        assert len(seen) == len(set(seen)) == 9 and set(seen) <= set(range(n))  # no pair twice in an epoch
    assert expected[:3] != expected[3:6]  # a fresh order every epoch
    other_seed = [PairSampler(n, b, 6).batch(s).tolist() for s in range(3)]
    assert other_seed != expected[:3]  # another seed, another order
    assert sampler.batch(0).dtype == np.int64 and sampler.batch(0).shape == (b,)
    assert [len(PairSampler(4, 4, 0).batch(s)) for s in range(3)] == [4, 4, 4]  # one batch per epoch
    with pytest.raises(ValueError, match="exceeds the 4 training pairs"):
        PairSampler(4, 5, 0)


# -- the schedule, the write path, resume rules, negatives and clipping ------------------------------------------
def test_lr_at_is_the_hand_computed_schedule_at_every_step_up_to_and_past_the_end():
    # warmup 2 of 3 steps: one decay step, and the floor is reached exactly at cfg.steps
    short = TrainConfig(steps=3, warmup_steps=2, lr=1.0, min_lr_ratio=0.1)
    assert [trainer.lr_at(s, short) for s in range(5)] == pytest.approx([0.5, 1.0, 1.0, 0.1, 0.1])
    no_warmup = TrainConfig(steps=1, warmup_steps=0, lr=1.0, min_lr_ratio=0.1)
    assert [trainer.lr_at(s, no_warmup) for s in range(3)] == pytest.approx([1.0, 0.1, 0.1])
    half = math.cos(math.pi / 4) / 2  # cosine at a quarter and three quarters of the decay
    longer = TrainConfig(steps=5, warmup_steps=1, lr=2.0, min_lr_ratio=0.5)  # floor 1.0
    assert [trainer.lr_at(s, longer) for s in range(7)] == pytest.approx(
        [2.0, 2.0, 1.5 + half, 1.5, 1.5 - half, 1.0, 1.0]
    )
    for steps, warmup in [(1, 0), (2, 1), (3, 2), (4, 1), (7, 3), (10, 0), (12, 11)]:
        cfg = TrainConfig(steps=steps, warmup_steps=warmup, lr=0.3, min_lr_ratio=0.2)
        got = [trainer.lr_at(s, cfg) for s in range(steps + 3)]
        assert got == pytest.approx([_naive_lr(s, cfg) for s in range(steps + 3)]), (steps, warmup)
        assert got[steps] == pytest.approx(0.3 * 0.2)  # the floor at cfg.steps, and it stays there


def test_write_json_stages_its_temporary_file_beside_the_target(tmp_path, monkeypatch, os_replace_moves):
    import tempfile

    # an unusable system temp folder must not matter: the file is staged in the target's own folder, so the
    # final rename is atomic and never crosses file systems
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "no-such-tmp"))
    moves = os_replace_moves
    target = tmp_path / "out" / "result.json"
    trainer._write_json(target, {"a": 1})
    assert json.loads(target.read_text()) == {"a": 1}
    assert len(moves) == 1 and moves[0][0].parent == target.parent and moves[0][1] == target
    assert not (tmp_path / "no-such-tmp").exists()
    assert [p.name for p in target.parent.iterdir()] == ["result.json"]


def test_resume_refuses_a_checkpoint_whose_config_lacks_or_adds_a_setting(tmp_path, tiny_split):
    train, _ = tiny_split
    cfg = _cfg(tmp_path, steps=1)
    with tiny_backbones():
        train_verifier(cfg, train, None, None, tmp_path / "run")
        state_json = tmp_path / "run" / "member-0" / "checkpoints" / "step-00000001" / ckpt.STATE_JSON
        original = json.loads(state_json.read_text())
        more = _cfg(tmp_path, steps=2)

        def resume_with(config: dict | None) -> None:
            meta = {k: v for k, v in original.items() if k != "config"}
            if config is not None:
                meta["config"] = config
            state_json.write_text(json.dumps(meta))
            train_verifier(more, train, None, None, tmp_path / "run")

        # written by a version without a setting that changes what is computed, or with one since retired
        without_loss = {k: v for k, v in original["config"].items() if k != "loss"}
        with pytest.raises(ckpt.ResumeError, match="different loss;"):
            resume_with(without_loss)
        with pytest.raises(ckpt.ResumeError, match="different retired_option;"):
            resume_with({**original["config"], "retired_option": 3})
        with pytest.raises(ckpt.ResumeError, match="lr"):
            resume_with(None)  # no recorded config at all: nothing says it is the same run
        # a setting that may change between the runs may also be missing: the run goes on from step 1
        resume_with({k: v for k, v in original["config"].items() if k != "log_every"})
    latest = ckpt.latest_checkpoint(tmp_path / "run" / "member-0" / "checkpoints")
    assert latest is not None and latest.name == "step-00000002"


def _hand_bank() -> NegativeBank:
    """3 windows x 2 slots of 2-step, 2-dim chunks whose values say where they came from."""
    n, q, t, a = np.meshgrid(np.arange(3), np.arange(2), np.arange(2), np.arange(2), indexing="ij")
    return NegativeBank(
        chunks=(1000.0 * n + 100.0 * q + 10.0 * t + a + 0.25).astype(np.float64),
        chunk_mask=np.array([[[1, 0], [1, 1]], [[0, 0], [1, 0]], [[1, 1], [1, 1]]], np.uint8),
        valid=np.array([[1, 0], [0, 1], [1, 1]], np.int64),
        kind=np.array([1, 2]),
        distance=np.array([[0.5, 1.25], [2.0, 0.125], [3.5, 0.0]], np.float64),
        rankable=np.array([[True, False], [False, False], [True, True]]),
    )


def test_negative_tensors_hold_the_bank_as_float_and_bool_on_the_training_device():
    bank = _hand_bank()
    neg = trainer.NegativeTensors.of(bank, torch.device("cpu"))
    assert neg.chunks.dtype == neg.distance.dtype == torch.float32
    assert neg.chunk_mask.dtype == neg.valid.dtype == neg.rankable.dtype == torch.bool
    assert neg.chunks.shape == (3, 2, 2, 2) and neg.chunks[2, 1, 0, 1].item() == 2101.25
    assert neg.chunks[0, 0, 1, 0].item() == 10.25
    assert neg.distance.tolist() == [[0.5, 1.25], [2.0, 0.125], [3.5, 0.0]]
    assert neg.chunk_mask.tolist() == [[[True, False], [True, True]], [[False, False], [True, False]],
                                       [[True, True], [True, True]]]  # fmt: skip
    assert neg.valid.tolist() == [[True, False], [False, True], [True, True]]
    assert neg.rankable.tolist() == [[True, False], [False, False], [True, True]]
    on_device = trainer.NegativeTensors.of(bank, META)
    fields = dataclasses.asdict(on_device)
    assert set(fields) == {"chunks", "chunk_mask", "valid", "distance", "rankable"}
    assert {k: v.device for k, v in fields.items()} == {k: META for k in fields}
    assert on_device.distance.dtype == torch.float32 and on_device.rankable.dtype == torch.bool


def test_train_verifier_places_the_negative_bank_on_the_training_device(tmp_path, tiny_split, monkeypatch):
    from cover.training.negatives import NegativesConfig

    train, _ = tiny_split
    devices: list[object] = []
    real = trainer.NegativeTensors.of

    def spy(cls, bank, *args, **kwargs):
        devices.append(args[0] if args else kwargs.get("device", "not given"))
        return real(bank, *args, **kwargs)

    monkeypatch.setattr(trainer.NegativeTensors, "of", classmethod(spy))
    with tiny_backbones():
        cfg = _cfg(tmp_path, steps=1, negatives=NegativesConfig(time_shift=2))
        train_verifier(cfg, train, None, None, tmp_path / "run")
    assert devices == [torch.device("cpu")]  # a CUDA run indexes the bank with CUDA rows


def test_privileged_tokens_without_a_validation_table_train_at_the_tokens_width(tmp_path, tiny_split):
    train, _ = tiny_split
    width = 5
    cfg = _cfg(tmp_path, steps=1)
    with tiny_backbones():
        tokens = (_token_table(len(train), 2, width, 3), None)
        result = train_verifier(cfg, train, None, None, tmp_path / "run", image_tokens=tokens)
    meta, tensors = read_checkpoint(result.verifier_dir, expected_type="privileged")
    assert meta["image_dim"] == width and result.val_top1 is None
    assert tensors["members.0.image_proj.1.weight"].shape == (cfg.verifier.width, width)


def _applied_grad_norms(monkeypatch) -> list[float]:
    """The global gradient norm each optimizer step is handed, summed by hand over every parameter group."""
    norms: list[float] = []
    real_build = trainer.build_optimizer

    def build(params, cfg):
        optimizer = real_build(params, cfg)
        real_step = optimizer.step

        def step(*args, **kwargs):
            grads = [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
            norms.append(math.sqrt(sum(float((g.double() ** 2).sum()) for g in grads)))
            return real_step(*args, **kwargs)

        optimizer.step = step
        return optimizer

    monkeypatch.setattr(trainer, "build_optimizer", build)
    return norms


@pytest.mark.parametrize("grad_clip", [0.0, 1e-3, 1e6])
def test_the_optimizer_steps_on_gradients_clipped_to_grad_clip(tmp_path, tiny_split, monkeypatch, grad_clip):
    train, _ = tiny_split
    applied = _applied_grad_norms(monkeypatch)
    infos: list[trainer.StepInfo] = []
    with tiny_backbones():
        cfg = _cfg(tmp_path, steps=2, grad_clip=grad_clip)
        train_verifier(cfg, train, None, None, tmp_path / "run", on_step=infos.append)
    assert len(applied) == len(infos) == 2
    for norm, info in zip(applied, infos):
        if grad_clip == 1e-3:
            assert info.grad_norm > 100 * grad_clip  # the norm before clipping is reported ...
            assert norm == pytest.approx(grad_clip, rel=1e-3)  # ... the step gets the clipped gradients
        else:  # 0 disables clipping; a limit above the norm leaves the gradients as they are
            assert norm == pytest.approx(info.grad_norm, rel=1e-5)


# -- optimizer groups, end-to-end members, template-split validation, padded negatives ----------------------------
def test_adamw_decays_only_matrices_and_leaves_vectors_and_scalars_alone():
    cfg = TrainConfig.preset("debug", weight_decay=0.5, lr=0.1)
    matrix = torch.nn.Parameter(torch.full((2, 2), 2.0))
    vector = torch.nn.Parameter(torch.full((3,), 2.0))
    scalar = torch.nn.Parameter(torch.tensor(2.0))
    optimizer = trainer.build_optimizer([("w", matrix), ("b", vector), ("s", scalar)], cfg)
    for p in (matrix, vector, scalar):
        p.grad = torch.zeros_like(p)  # zero gradients: only decoupled weight decay can move a parameter
    optimizer.step()
    torch.testing.assert_close(matrix.detach(), torch.full((2, 2), 2.0 * (1 - 0.1 * 0.5)))
    assert vector.tolist() == [2.0, 2.0, 2.0] and scalar.item() == 2.0


def test_an_end_to_end_member_trains_its_head_and_the_backbone(tmp_path, tiny_split):
    train, _ = tiny_split
    cfg = trainer._resolve_actions(_cfg(tmp_path, mode="end_to_end"), train)
    backbone = TinyBackbone(cfg.verifier.backbone)
    member = trainer._new_member(0, cfg, backbone, train, torch.device("cpu"), backbone.image_dim)
    head = {f"head.{n}": p for n, p in member.head.named_parameters()}
    tower = {f"backbone.{n}": p for n, p in backbone.named_parameters() if p.requires_grad}
    assert head and tower
    names = [n for n, _ in member.params]
    assert sorted(names) == sorted([*head, *tower])
    in_optimizer = {id(p) for g in member.optimizer.param_groups for p in g["params"]}
    assert {id(p) for p in head.values()} <= in_optimizer and {id(p) for p in tower.values()} <= in_optimizer


@pytest.mark.parametrize("mode", ["cached", "frozen"])
def test_a_validation_set_with_unseen_instructions_is_scored_from_the_feature_cache(tmp_path, mode):
    from cover.data.synthetic import preset

    train, val = make_synthetic(preset("tiny")).split_by_template(0.25, seed=0)
    # held-out templates worded unlike any string the training data knows (not even among its unused tasks)
    val = dataclasses.replace(val, tasks=[f"please {t}" for t in val.tasks])
    known = set(train.tasks) | set(rephrase_pairs(train, None, 1).texts)
    assert not known & {val.instruction(i) for i in range(len(val))}
    with tiny_backbones():
        result = train_verifier(_cfg(tmp_path, steps=1, mode=mode), train, val, None, tmp_path / "run")
    assert result.val_top1 is not None and 0.0 <= result.val_top1 <= 1.0


def test_time_shifted_negatives_are_encoded_with_their_own_chunk_masks(tmp_path, tiny_split, monkeypatch):
    from cover.training.negatives import NegativesConfig

    train, _ = tiny_split
    banks: list[trainer.NegativeTensors] = []
    real_of = trainer.NegativeTensors.of

    def keep(cls, bank, *args, **kwargs):
        banks.append(real_of(bank, *args, **kwargs))
        return banks[-1]

    monkeypatch.setattr(trainer.NegativeTensors, "of", classmethod(keep))
    calls: list[tuple[torch.Tensor, torch.Tensor | None]] = []
    real_encode = VerifierHead.encode_actions

    def spy(self, histories, chunks, history_mask, chunk_mask=None):
        calls.append((chunks.detach().clone(), None if chunk_mask is None else chunk_mask.clone()))
        return real_encode(self, histories, chunks, history_mask, chunk_mask)

    monkeypatch.setattr(VerifierHead, "encode_actions", spy)
    with tiny_backbones():
        cfg = _cfg(tmp_path, steps=1, negatives=NegativesConfig(time_shift=2))
        train_verifier(cfg, train, None, None, tmp_path / "run")
    (neg,) = banks
    assert (~neg.chunk_mask).any()  # some shifted negatives run past their episode's end: padded steps
    q = neg.chunks.shape[1]
    extras = [(c, m) for c, m in calls if len(c) % q == 0 and any(
        torch.equal(c[:q], neg.chunks[r]) for r in range(len(neg.chunks)))]
    assert extras and all(m is not None for _, m in calls)
    for chunks, mask in extras:
        for i in range(0, len(chunks), q):  # each row's slots carry that row's mask from the bank
            (row,) = [r for r in range(len(neg.chunks)) if torch.equal(chunks[i : i + q], neg.chunks[r])][:1]
            assert torch.equal(mask[i : i + q], neg.chunk_mask[row])
