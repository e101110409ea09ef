"""Policy training: it fits, follows the instruction, uses rephrases when asked, and records its compute."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from cover.policies.flow import FlowPolicy
from cover.policies.training import (
    TRAIN_PRESETS,
    heldout_label_errors,
    instruction_pools,
    keypoint_loss,
    load_rephrase_bank,
    lr_factor,
    random_shift,
    sample_flow_time,
    train_policy,
)
from test_policy_flow import TASKS, FakeText, make_dataset

BANK = {
    TASKS[0]: ["move the red cube to the left", "red block, left side"],
    TASKS[1]: ["blue cube goes right"],
}


pytestmark = pytest.mark.usefixtures("one_torch_thread_per_module")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data = make_dataset(n_episodes=16)
    cfg = dataclasses.replace(TRAIN_PRESETS["tiny"], steps=160, lr=3e-3, shift_pixels=0)
    out = tmp_path_factory.mktemp("policy")
    result = train_policy(cfg, data, out, text_encoder=FakeText())
    return data, out, result


def test_policy_overfits_a_tiny_dataset(trained) -> None:
    data, out, result = trained
    first = result.loss_curve[0][1]
    assert result.steps == 160
    assert result.final_loss < 0.3, result.loss_curve
    assert result.final_loss < 0.25 * first
    # held-out episodes (only two here, so a loose bound): below the ~1.0 of always predicting the mean action
    assert result.val_mse < 0.9, result.val_mse


def test_trained_policy_follows_the_instruction(trained) -> None:
    data, out, _ = trained
    policy = FlowPolicy.from_pretrained(out, text_encoder=FakeText())
    i = int(np.flatnonzero(data.task_index == 0)[0])
    image = torch.from_numpy(data.images[i : i + 1]).expand(16, -1, -1, -1)
    state = torch.from_numpy(data.states[i : i + 1]).expand(16, -1)
    noise = torch.randn(16, 4, 7, generator=torch.Generator().manual_seed(0))
    chunks = policy.sample_chunks(image, state, [TASKS[0]] * 8 + [TASKS[1]] * 8, noise=noise)
    gripper = chunks[..., 6].mean(1)  # the data's gripper channel encodes the task: 0 red, 1 blue
    assert gripper[:8].mean() < 0.35 and gripper[8:].mean() > 0.65, gripper


def test_result_records_measured_compute_and_checkpoint_metadata(trained) -> None:
    _, out, result = trained
    assert result.flops_per_sample > 1e5 and result.one_time_flops >= 0
    assert result.samples_seen == 160 * 16
    assert math.isclose(
        result.train_flops, result.flops_per_sample * result.samples_seen + result.one_time_flops
    )
    assert "FlopCounterMode" in result.flops_method
    meta = json.loads((out / "config.json").read_text())
    assert meta["training"]["steps"] == 160 and meta["train_config"]["steps"] == 160
    assert not result.rephrase and result.instruction_variants == 1.0


def test_rephrase_augmentation_trains_on_the_rephrases(tmp_path) -> None:
    text = FakeText()
    cfg = dataclasses.replace(TRAIN_PRESETS["tiny"], steps=3)
    result = train_policy(
        cfg, make_dataset(n_episodes=4, length=3), tmp_path, rephrase_bank=BANK, text_encoder=text
    )
    assert result.rephrase and result.instruction_variants == 2.5  # (1 + 2) and (1 + 1) per template
    assert set(text.seen) >= {*TASKS, *BANK[TASKS[0]], *BANK[TASKS[1]]}


def test_instruction_pools_and_bank_errors(tmp_path) -> None:
    assert instruction_pools(TASKS, None) == [[TASKS[0]], [TASKS[1]]]
    pools = instruction_pools(TASKS, {TASKS[0]: ["a", "a", " "]})
    assert pools == [[TASKS[0], "a"], [TASKS[1]]]
    with pytest.raises(ValueError, match="no entry for any"):
        instruction_pools(TASKS, {"pick up the spoon": ["grab the spoon"]})
    bad = tmp_path / "bank.json"
    bad.write_text(json.dumps({"t": "not a list"}))
    with pytest.raises(ValueError, match="rephrase bank must be"):
        load_rephrase_bank(bad)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_rephrase_bank(tmp_path / "missing.json")


def test_schedule_time_sampling_and_shift_are_sane() -> None:
    assert lr_factor(0.0, 0.1, 0.05) < 0.01 and lr_factor(0.1, 0.1, 0.05) == pytest.approx(1.0)
    assert lr_factor(1.0, 0.1, 0.05) == pytest.approx(0.05)
    tau = sample_flow_time(20000, torch.Generator().manual_seed(0))
    assert float(tau.min()) >= 0.0 and float(tau.max()) <= 1.0
    assert float(tau.mean()) < 0.45  # π0's Beta(1.5, 1) weighting favours the noisy end (τ near 0)
    x = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).view(2, 3, 8, 8)
    shifted, _ = random_shift(x, 2, torch.Generator().manual_seed(0))
    assert shifted.shape == x.shape and not torch.equal(shifted, x)
    unshifted, offset = random_shift(x, 0, torch.Generator())
    assert torch.equal(unshifted, x) and torch.equal(offset, torch.zeros(2, 2))


def test_random_shift_offset_moves_keypoint_labels_with_the_content() -> None:
    """A single lit pixel ends up where its [-1, 1] coordinate plus the returned offset says."""
    s, n = 16, 32
    row, col = 7, 9
    x = torch.zeros(n, 1, s, s)
    x[:, :, row, col] = 1.0
    shifted, offset = random_shift(x, 2, torch.Generator().manual_seed(3))
    centre = lambda i: -1 + (2 * i + 1) / s  # noqa: E731  pixel-centre coordinate, as coord_channels
    moved = torch.tensor([centre(col), centre(row)]) + offset  # (n, 2) predicted (x, y)
    assert offset.abs().max() > 0  # the draw did shift some images
    for i in range(n):
        r, c = divmod(int(shifted[i, 0].argmax()), s)
        assert torch.allclose(moved[i], torch.tensor([centre(c), centre(r)]), atol=1e-6)


def test_keypoint_loss_teaches_where_the_named_object_is(tmp_path) -> None:
    """With labels, the first spatial-softmax keypoints learn the named square's and the other's positions;
    the same run without the keypoint loss does not (its keypoints are unsupervised)."""
    data = make_dataset(n_episodes=24, keypoints=True)
    base = dataclasses.replace(
        TRAIN_PRESETS["tiny"],
        policy=TRAIN_PRESETS["tiny"].policy.replace(keypoints=4, keypoint_stage=0),
        steps=200,
        lr=3e-3,
    )
    errors = {}
    for weight in (1.0, 0.0):
        cfg = dataclasses.replace(base, keypoint_weight=weight)
        result = train_policy(cfg, data, tmp_path / str(weight), text_encoder=FakeText())
        policy = FlowPolicy.from_pretrained(tmp_path / str(weight), text_encoder=FakeText())
        errors[weight] = heldout_label_errors(policy, data.split_by_episode(0.1, seed=0)[1], 256)[0]
        assert result.val_keypoint_error == pytest.approx(errors[weight], rel=1e-4)  # reported either way
    assert errors[1.0] < 0.25, errors  # about 4 px of a 32 px image
    assert errors[1.0] < 0.5 * errors[0.0], errors
    # a held-out batch with repeated observations (one shared context row each) scores every row, as one row at
    # a time does (no repeats within a batch of one)
    held = data.split_by_episode(0.1, seed=0)[1]
    repeated = held.subset(np.concatenate([np.arange(len(held)), np.zeros(5, dtype=np.int64)]))
    together = heldout_label_errors(policy, repeated, len(repeated))
    alone = heldout_label_errors(policy, repeated, len(repeated), batch_size=1)
    assert together[0] == pytest.approx(alone[0], rel=1e-5) and together[0] != pytest.approx(errors[0.0], rel=1e-3)


def test_keypoint_loss_is_lowest_when_the_softmax_matches_the_label() -> None:
    from cover.policies.flow import SpatialSoftmax, coord_channels

    head = SpatialSoftmax(1, 1)
    with torch.no_grad():
        head.conv.weight.fill_(1.0)
        head.conv.bias.zero_()
    label = torch.tensor([[[0.625, -0.375]]])  # the centre of row 2, column 6 of an 8×8 map
    grid = coord_channels(torch.zeros(1, 1, 8, 8))[0]  # (2, 8, 8) x, y

    def bump(x: float, y: float) -> torch.Tensor:  # log-Gaussian of 1 cell (0.25) std around (x, y)
        return (-((grid[0] - x) ** 2 + (grid[1] - y) ** 2) / (2 * 0.25**2))[None, None]

    losses = {}
    for name, logits_map in {
        "right": bump(0.625, -0.375),
        "near": bump(0.375, -0.125),
        "flat": torch.zeros(1, 1, 8, 8),
        "wrong": bump(-0.625, 0.625),
    }.items():
        kp, logits = head(logits_map)
        losses[name] = float(keypoint_loss(kp, logits, label).detach())
    assert losses["right"] < losses["near"] < losses["flat"] < losses["wrong"], losses
    with pytest.raises(ValueError, match="square map"):
        keypoint_loss(kp, logits[..., :10], label)


def test_goal_head_learns_offsets_from_the_gripper(tmp_path) -> None:
    """The goal head regresses each labelled point's position minus the gripper's (state[:, :3]); without the
    goal loss the same head is untrained. A head for the wrong number of points is refused by name."""
    data = make_dataset(n_episodes=24, keypoints=True)
    policy_cfg = TRAIN_PRESETS["tiny"].policy.replace(keypoints=4, keypoint_stage=0, goal_points=2, goal_scale_m=1.0)
    base = dataclasses.replace(TRAIN_PRESETS["tiny"], policy=policy_cfg, steps=200, lr=3e-3)
    errors = {w: train_policy(dataclasses.replace(base, goal_weight=w), data, tmp_path / str(w), text_encoder=FakeText())
              for w in (1.0, 0.0)}
    trained, untrained = errors[1.0].val_goal_error_m, errors[0.0].val_goal_error_m
    assert math.isnan(untrained) is False and trained < 0.5 * untrained, (trained, untrained)
    with pytest.raises(ValueError, match="goal_points=2"):
        bad = dataclasses.replace(base, policy=policy_cfg.replace(goal_points=3), steps=2)
        train_policy(bad, data, tmp_path / "bad", text_encoder=FakeText())


def test_keypoint_loss_needs_enough_policy_keypoints(tmp_path) -> None:
    data = make_dataset(n_episodes=4, keypoints=True)
    cfg = dataclasses.replace(TRAIN_PRESETS["tiny"], steps=5)  # the tiny policy has no keypoints: no loss
    result = train_policy(cfg, data, tmp_path / "p", text_encoder=FakeText())
    assert math.isnan(result.val_keypoint_error)


def test_ema_weights_are_saved_and_decay_validates(tmp_path) -> None:
    with pytest.raises(ValueError, match="ema_decay"):
        dataclasses.replace(TRAIN_PRESETS["tiny"], ema_decay=1.0)
    data = make_dataset(n_episodes=4)
    base = dataclasses.replace(TRAIN_PRESETS["tiny"], steps=20)
    train_policy(base, data, tmp_path / "raw", text_encoder=FakeText())
    train_policy(dataclasses.replace(base, ema_decay=0.9), data, tmp_path / "ema", text_encoder=FakeText())
    raw = FlowPolicy.from_pretrained(tmp_path / "raw", text_encoder=FakeText()).net.state_dict()
    ema = FlowPolicy.from_pretrained(tmp_path / "ema", text_encoder=FakeText()).net.state_dict()
    assert raw.keys() == ema.keys()
    # same seed, same updates: only the averaging differs, and it must reach the saved weights
    assert any(not torch.allclose(raw[k], ema[k]) for k in raw)
