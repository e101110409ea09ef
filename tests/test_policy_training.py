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
    instruction_pools,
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


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models gain nothing from intra-op threads, and on a shared CPU extra threads stall each other."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
    assert result.steps == 160 and not result.stopped_by_time_limit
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
    shifted = random_shift(x, 2, torch.Generator().manual_seed(0))
    assert shifted.shape == x.shape and not torch.equal(shifted, x)
    assert torch.equal(random_shift(x, 0, torch.Generator()), x)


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
