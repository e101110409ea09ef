"""The privileged verifier (a diagnostic ceiling): its context reads object labels, not pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cover.data.features import FeatureCacheConfig
from cover.data.windows import WindowDataset
from cover.eval.offline import retrieval_accuracy
from cover.eval.privileged import PrivilegedVerifier, object_tokens, train_privileged
from cover.training.config import TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _blind_data(n_eps: int = 40, per: int = 6, seed: int = 0) -> WindowDataset:
    """Every frame looks alike except for a tiny id stamp; only the object labels say where the target is, and
    the chunk moves toward it."""
    rng = np.random.default_rng(seed)
    n = n_eps * per
    target = np.repeat(rng.uniform(-1, 1, size=(n_eps, 2)), per, axis=0).astype(np.float32)
    objects = np.zeros((n, 2, 6), np.float32)
    objects[:, 0, 0] = 1.0
    objects[:, 0, 1:3] = target
    objects[:, 1, 0] = 1.0  # the gripper, always at the centre
    chunks = np.zeros((n, 4, 7), np.float32)
    chunks[:, :, :2] = target[:, None, :] * 0.5
    images = np.full((n, 32, 32, 3), 128, np.uint8)
    images[:, 0, 0, 0] = np.arange(n) % 256
    images[:, 0, 1, 0] = np.arange(n) // 256
    return WindowDataset(
        images=images, states=np.zeros((n, 7), np.float32), histories=np.zeros((n, 6, 7), np.float32),
        history_mask=np.zeros((n, 6), bool), chunks=chunks, chunk_mask=np.ones((n, 4), bool),
        task_index=np.zeros(n, np.int64), episode=np.repeat(np.arange(n_eps), per),
        timestep=np.tile(np.arange(per), n_eps), tasks=["put the carrot on the plate"], objects=objects,
    )  # fmt: skip


def test_object_tokens_carry_labels_identity_and_presence():
    objects = np.zeros((1, 3, 6), np.float32)
    objects[0, 1] = [1, 0.5, -0.5, 0.1, 0.2, 0.3]
    table = object_tokens(objects)
    assert table.tokens.shape == (1, 3, 9)
    np.testing.assert_allclose(table.tokens[0, 1], [1, 0.5, -0.5, 0.1, 0.2, 0.3, 0, 1, 0], rtol=1e-6)
    assert table.mask.tolist() == [[False, True, False]]
    with pytest.raises(ValueError, match="WindowDataset.objects"):
        object_tokens(np.zeros((2, 3)))


def test_privileged_verifier_reads_the_labels_the_pixels_do_not_show(tmp_path):
    data = _blind_data()
    train, val = data.split_by_episode(0.25, seed=0)
    cfg = TrainConfig.preset(
        "debug", steps=60, batch_size=32, micro_batch_size=0, interrupt_at=0, checkpoint_every=0, lr=3e-3,
        warmup_steps=5, tensorboard=False, cache=FeatureCacheConfig(root=str(tmp_path / "cache")),
    )  # fmt: skip
    result = train_privileged(cfg, train, val, None, tmp_path / "priv")
    verifier = PrivilegedVerifier(result.verifier_dir, [val])
    ins = [val.instruction(i) for i in range(len(val))]
    top1 = retrieval_accuracy(verifier, val, ins, pool_size=8, seed=0)
    assert top1 > 0.5, top1  # chance is 1/8; the frames alone cannot tell the episodes apart
    with pytest.raises(KeyError, match="no object labels"):
        verifier.encode_context(torch.from_numpy(train.images[:1] + 1), ["put the carrot on the plate"])
    from cover.ensemble import load_verifier
    from cover.verifier import CheckpointError

    with pytest.raises(CheckpointError, match="privileged"):
        load_verifier(result.verifier_dir)  # a diagnostic head is never loaded as a deployable verifier
