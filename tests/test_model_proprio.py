"""A verifier whose context reads the proprio state (`VerifierConfig.state_dim` > 0): errors, checkpoints,
training, and the observation's state reaching it at test time."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cover.data.features import FeatureCacheConfig
from cover.data.windows import ActionStats
from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.training.config import TrainConfig
from cover.training.trainer import train_verifier
from cover.verifier import Verifier, VerifierConfig, VerifierHead

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _head(state_dim: int) -> VerifierHead:
    torch.manual_seed(0)
    return VerifierHead(dataclasses.replace(VerifierConfig.preset("debug"), state_dim=state_dim), image_dim=6, text_dim=5)


def _features(b: int):
    g = torch.Generator().manual_seed(1)
    return (torch.randn(b, 3, 6, generator=g), torch.ones(b, 3, dtype=torch.bool),
            torch.randn(b, 2, 5, generator=g), torch.ones(b, 2, dtype=torch.bool))


def test_a_head_with_a_state_input_reads_it_and_names_what_is_missing():
    head = _head(4).eval()
    img, im, txt, tm = _features(2)
    same = (img[:1].expand(2, -1, -1), im, txt[:1].expand(2, -1, -1), tm)
    with torch.no_grad():
        f = head.fuse(*same, torch.tensor([[0.0, 0, 0, 0], [1.0, -1, 2, 0]]))
    assert (f[0] - f[1]).abs().max() > 1e-3  # same image and text, other state: another context
    with pytest.raises(ValueError, match=r"reads the proprio state \(VerifierConfig.state_dim = 4\)"):
        head.fuse(*same)
    with pytest.raises(ValueError, match=r"states must be \(B, S\) = \(2, 4\), got \(2, 3\)"):
        head.fuse(*same, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="state stats have dimension 3/3 but the verifier expects S=4"):
        head.set_state_stats(ActionStats(np.zeros(3, np.float32), np.ones(3, np.float32)))
    # the paper's head (state_dim 0) ignores a state it is given and keeps its checkpoint keys
    paper = _head(0).eval()
    with torch.no_grad():
        torch.testing.assert_close(paper.fuse(*same), paper.fuse(*same, torch.randn(2, 4)), rtol=0, atol=0)
    assert not any(k.startswith("state") for k in paper.state_dict())
    with pytest.raises(ValueError, match="state_dim must be >= 0"):
        VerifierConfig(state_dim=-1)


def test_state_statistics_and_weights_survive_a_checkpoint(tmp_path):
    cfg = dataclasses.replace(VerifierConfig.preset("debug"), state_dim=3)
    v = Verifier(cfg).eval()
    v.head.set_state_stats(ActionStats(np.array([1.0, 2.0, 3.0], np.float32), np.array([0.5, 1.0, 2.0], np.float32)))
    v.save_pretrained(tmp_path / "v")
    w = Verifier.from_pretrained(tmp_path / "v")
    assert w.state_dim == 3 and w.head.state_std.tolist() == [0.5, 1.0, 2.0]
    images = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    states = torch.tensor([[1.0, 0.0, 3.0], [0.0, 2.0, -1.0]])
    with torch.no_grad():
        torch.testing.assert_close(w.encode_context(images, ["a", "b"], states), v.encode_context(images, ["a", "b"], states))


def _state_decides_the_chunk(base, n: int, seed: int):
    """n windows with ONE frame and ONE instruction whose future chunk is decided by the state alone: the sign
    of state[0] moves the gripper along ±x, state[1] > 0 closes it. A verifier that cannot read the state sees
    identical contexts for every window."""
    rng = np.random.default_rng(seed)
    states = rng.standard_normal((n, base.states.shape[1])).astype(np.float32)
    t, a = base.chunks.shape[1:]
    chunks = np.zeros((n, t, a), np.float32)
    chunks[:, :, 0] = np.sign(states[:, :1]) * 0.8
    chunks[:, :, a - 1] = (states[:, 1:2] <= 0).astype(np.float32)
    return dataclasses.replace(
        base.subset(np.zeros(n, dtype=np.int64)),
        states=states, chunks=chunks, chunk_mask=np.ones((n, t), bool),
        histories=np.zeros_like(base.histories[:1].repeat(n, 0)), history_mask=np.zeros((n, base.histories.shape[1]), bool),
        episode=np.arange(n) + seed * 10_000, timestep=np.zeros(n, np.int64),
    )


def _pairwise(verifier: Verifier, data) -> float:
    """Share of ordered pairs (i, j) of different chunks where window i scores its own chunk above j's."""
    with torch.no_grad():
        ctx = verifier.encode_context(torch.from_numpy(data.images), [data.instruction(i) for i in range(len(data))],
                                      torch.from_numpy(data.states) if verifier.state_dim else None)
        act = verifier.encode_actions(torch.from_numpy(data.histories), torch.from_numpy(data.chunks),
                                      torch.from_numpy(data.history_mask), torch.from_numpy(data.chunk_mask))
    s = (ctx @ act.T).numpy()
    differ = np.abs(data.chunks[:, None] - data.chunks[None]).sum((-1, -2)) > 0
    wins = s.diagonal()[:, None] > s
    return float(wins[differ].mean())


@pytest.mark.parametrize("proprio", [False, True])
def test_only_a_head_that_reads_the_state_learns_a_chunk_the_state_decides(tmp_path, tiny_split, proprio):
    train, _ = tiny_split
    fit, held = _state_decides_the_chunk(train, 256, 1), _state_decides_the_chunk(train, 64, 2)
    cfg = TrainConfig.preset(
        "debug", steps=150, batch_size=32, micro_batch_size=0, interrupt_at=0, checkpoint_every=0, tensorboard=False,
        lr=3e-3, warmup_steps=10, cache=FeatureCacheConfig(root=str(tmp_path / "cache")),
    )
    if proprio:
        cfg = dataclasses.replace(cfg, verifier=dataclasses.replace(cfg.verifier, state_dim=fit.states.shape[1]))
    res = train_verifier(cfg, fit, None, None, tmp_path / "v")
    acc = _pairwise(Verifier.from_pretrained(res.verifier_dir), held)
    if proprio:
        assert acc > 0.9, acc  # held-out states, never trained on
    else:
        assert acc == pytest.approx(0.5, abs=1e-6)  # identical contexts: each pair is won one way only


def test_training_names_a_state_size_that_does_not_fit_the_data(tmp_path, tiny_split):
    train, _ = tiny_split
    cfg = TrainConfig.preset("debug", steps=1, interrupt_at=0, tensorboard=False, cache=FeatureCacheConfig(root=str(tmp_path / "c")))
    cfg = dataclasses.replace(cfg, verifier=dataclasses.replace(cfg.verifier, state_dim=train.states.shape[1] + 2))
    with pytest.raises(ValueError, match=rf"state_dim={train.states.shape[1] + 2} but the data's proprio states"):
        train_verifier(cfg, train, None, None, tmp_path / "v")


class _StatePolicy:
    chunk_size = 2
    action_dim = 7

    def reset(self):
        pass

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        n = len(instructions)
        g = torch.Generator().manual_seed(n)
        return torch.rand(n, 2, 7, generator=g)


def test_the_observation_state_reaches_a_verifier_that_reads_it(tmp_path):
    cfg = dataclasses.replace(VerifierConfig.preset("debug"), state_dim=7,
                              actions=dataclasses.replace(VerifierConfig.preset("debug").actions, dim=7, chunk=2))
    verifier = Verifier(cfg).eval()
    seen: list[torch.Tensor] = []
    real = verifier.encode_context

    def spy(images, instructions, states=None):
        seen.append(states)
        return real(images, instructions, states)

    verifier.encode_context = spy
    agent = VerifiedPolicy(_StatePolicy(), verifier, VerifyConfig(mode="cover", num_rephrases=1, num_samples=3))
    state = np.arange(7, dtype=np.float32) / 10
    o = {"observation/image": np.zeros((32, 32, 3), np.uint8), "observation/state": state, "prompt": "pick it"}
    agent.reset("pick it", o)
    agent.infer(o)
    assert len(seen) == 1 and seen[0] is not None
    torch.testing.assert_close(seen[0].reshape(-1), torch.from_numpy(state))
