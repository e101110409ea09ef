"""What a server loads is what was saved: sha256 of every weights file, finite weights, sane statistics; resume
skips a damaged newest checkpoint; killed dataset writers' staging folders are cleaned by the next writer."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from cover.data.lerobot import LeRobotWriter, default_features
from cover.data.windows import ActionStats
from cover.integrity import file_sha256
from cover.policies.flow import POLICY_PRESETS, FlowPolicy
from cover.training import checkpoint as ckpt
from cover.verifier import CheckpointError, Verifier, VerifierConfig


def flip_a_data_byte(path: Path) -> None:
    """Flip one bit inside the tensor bytes (after the header), so the file still parses as safetensors."""
    data = bytearray(path.read_bytes())
    header = struct.unpack("<Q", data[:8])[0]
    data[8 + header + (len(data) - 8 - header) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    load_file(str(path))  # still a valid file: only the digest can tell


@pytest.fixture(scope="module")
def verifier_dir(tmp_path_factory) -> Path:
    return Verifier(VerifierConfig.preset("debug")).save_pretrained(tmp_path_factory.mktemp("v") / "verifier")


def test_a_flipped_byte_in_verifier_weights_is_a_load_error_naming_the_file(verifier_dir, tmp_path):
    meta = json.loads((verifier_dir / "config.json").read_text())
    assert meta["sha256"] == {"model.safetensors": file_sha256(verifier_dir / "model.safetensors")}
    Verifier.from_pretrained(verifier_dir)  # intact: loads
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.json", "model.safetensors"):
        (broken / name).write_bytes((verifier_dir / name).read_bytes())
    flip_a_data_byte(broken / "model.safetensors")
    with pytest.raises(CheckpointError, match=f"{broken / 'model.safetensors'} does not match the sha256"):
        Verifier.from_pretrained(broken)


def test_a_nan_weight_is_a_load_error_even_with_a_matching_digest(verifier_dir, tmp_path):
    nan = tmp_path / "nan"
    nan.mkdir()
    tensors = load_file(str(verifier_dir / "model.safetensors"))
    key = sorted(k for k, v in tensors.items() if v.is_floating_point())[0]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] = float("nan")
    save_file(tensors, str(nan / "model.safetensors"))
    meta = json.loads((verifier_dir / "config.json").read_text())
    meta["sha256"] = {"model.safetensors": file_sha256(nan / "model.safetensors")}  # saved that way
    (nan / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=rf"model.safetensors: tensor '{key}' holds 1 non-finite"):
        Verifier.from_pretrained(nan)


def _flow(std: float = 0.5) -> FlowPolicy:
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=3)
    return FlowPolicy(
        cfg,
        ActionStats(np.zeros(cfg.action_dim, np.float32), np.full(cfg.action_dim, std, np.float32)),
        ActionStats(np.zeros(3, np.float32), np.ones(3, np.float32)),
    )


def test_flow_policy_checkpoints_check_their_digest_and_statistics(tmp_path):
    good = _flow().save_pretrained(tmp_path / "good")
    FlowPolicy.from_pretrained(good)
    flip_a_data_byte(good / "model.safetensors")
    with pytest.raises(ValueError, match=f"{good / 'model.safetensors'} does not match the sha256"):
        FlowPolicy.from_pretrained(good)
    zero = _flow(std=0.0).save_pretrained(tmp_path / "zero")  # e.g. a dataset with a constant action dim
    with pytest.raises(ValueError, match=rf"{zero / 'config.json'} has action_stats .* std <= 0"):
        FlowPolicy.from_pretrained(zero)


def _save(root: Path, model: Verifier, step: int) -> Path:
    state = ckpt.TrainerState(
        step, {"rng.torch": torch.get_rng_state(), "x": torch.arange(4.0)}, {"lr": 1e-3}
    )
    return ckpt.save_checkpoint(root, model, state, keep=5)


@pytest.mark.parametrize("damage", ["truncated state", "flipped model byte", "missing state json"])
def test_resume_falls_back_to_the_newest_intact_checkpoint(verifier_dir, tmp_path, damage):
    model = Verifier.from_pretrained(verifier_dir)
    root = tmp_path / "checkpoints"
    for step in (3, 6, 9):
        _save(root, model, step)
    assert ckpt.latest_checkpoint(root) == root / "step-00000009"
    newest = root / "step-00000009"
    if damage == "truncated state":
        state = newest / ckpt.STATE_TENSORS
        state.write_bytes(state.read_bytes()[:-7])
    elif damage == "flipped model byte":
        flip_a_data_byte(newest / "model.safetensors")
    else:
        (newest / ckpt.STATE_JSON).write_text("{")
    assert ckpt.latest_checkpoint(root) == root / "step-00000006"
    assert ckpt.load_trainer_state(root / "step-00000006").tensors["x"].tolist() == [0.0, 1.0, 2.0, 3.0]
    for step in (6, 3):  # every checkpoint damaged: nothing to resume from, a fresh start
        flip_a_data_byte(root / f"step-{step:08d}" / ckpt.STATE_TENSORS)
    assert ckpt.latest_checkpoint(root) is None


KILLED_WRITER = """
import os, signal, sys
import numpy as np
from cover.data.lerobot import LeRobotWriter, default_features
writer = LeRobotWriter(sys.argv[1], fps=5, features=default_features(8, 3))
writer.add_frame({"observation.images.image_0": np.zeros((8, 8, 3), np.uint8),
                  "observation.state": np.zeros(3, np.float32), "action": np.zeros(7, np.float32)}, "task")
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_staging_folders_of_killed_writers_are_removed_by_the_next_writer(tmp_path):
    done = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(tmp_path / "killed")], timeout=120)
    assert done.returncode == -9
    stale = [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert len(stale) == 1 and stale[0].name.startswith(".killed.")
    old_legacy = tmp_path / ".legacy.abcd1234.partial"  # written before pids were in the name, long ago
    old_legacy.mkdir()
    os.utime(old_legacy, (time.time() - 7200, time.time() - 7200))
    new_legacy = tmp_path / ".recent.abcd1234.partial"
    new_legacy.mkdir()
    live = LeRobotWriter(tmp_path / "live", fps=5, features=default_features(8, 3))  # this process: alive
    assert not stale[0].exists() and not old_legacy.exists() and new_legacy.is_dir()
    with LeRobotWriter(tmp_path / "next", fps=5, features=default_features(8, 3)) as writer:
        assert live._stage.is_dir()  # a live writer's staging folder is never touched
        writer.abort()
    live.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".recent.abcd1234.partial"]
