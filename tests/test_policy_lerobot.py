"""LeRobotChunkPolicy against a fake that follows LeRobot's documented π0 / SmolVLA API.

The fake mirrors what LeRobot's PI0Policy does (src/lerobot/policies/pi0/modeling_pi0.py): its config has
chunk_size, max_action_dim, n_action_steps and output_features["action"].shape; `predict_action_chunk(batch,
noise=...)` integrates noise of shape (B, chunk_size, max_action_dim) and returns (B, chunk_size, action_dim).
The pre/post-processors stand in for `make_pre_post_processors` pipelines (tokenise `task`, normalise).
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest
import torch

from cover.policies.base import ChunkPolicy
from cover.policies.lerobot import LeRobotChunkPolicy, LeRobotPolicyConfig


class FakePI0:
    def __init__(self, chunk_size: int = 50, max_action_dim: int = 32, action_dim: int = 7) -> None:
        self.config = SimpleNamespace(
            chunk_size=chunk_size,
            n_action_steps=chunk_size,
            max_action_dim=max_action_dim,
            output_features={"action": SimpleNamespace(shape=(action_dim,))},
        )
        self.batches: list[dict] = []
        self.noises: list[torch.Tensor] = []
        self.resets = 0

    def predict_action_chunk(self, batch: dict, noise: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        self.batches.append(batch)
        self.noises.append(noise)
        b = batch["observation.state"].shape[0]
        assert noise.shape == (b, self.config.chunk_size, self.config.max_action_dim)
        # a deterministic "policy": the action is the noise plus the mean pixel, unpadded to action_dim
        act = self.config.output_features["action"].shape[0]
        img = batch["observation.images.image"].mean(dim=(1, 2, 3))[:, None, None]
        return noise[:, :, :act] + img

    def reset(self) -> None:
        self.resets += 1


class FakePre:
    def __call__(self, batch: dict) -> dict:
        out = dict(batch)
        out["observation.language.tokens"] = torch.tensor([[len(t)] for t in batch["task"]])
        return out


class FakePost:
    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        return action * 10.0  # un-normalisation


def _inputs(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full((b, 8, 8, 3), 255, dtype=torch.uint8), torch.zeros(b, 5)


def test_builds_lerobot_batch_with_km_tasks_and_padded_noise() -> None:
    fake = FakePI0()
    policy = LeRobotChunkPolicy(fake, FakePre(), FakePost(), chunk_size=4)
    assert isinstance(policy, ChunkPolicy)
    k, m = 3, 2
    rephrases = ["put the spoon in the cup", "place spoon into cup", "spoon -> cup"]
    tasks = [r for r in rephrases for _ in range(m)]
    images, states = _inputs(k * m)
    noise = torch.randn(k * m, 4, 7, generator=torch.Generator().manual_seed(0))
    out = policy.sample_chunks(images, states, tasks, noise=noise)

    batch = fake.batches[0]
    assert batch["task"] == tasks and len(batch["task"]) == k * m
    assert batch["observation.images.image"].shape == (k * m, 3, 8, 8)
    assert float(batch["observation.images.image"].max()) == 1.0  # [0, 1] floats, channels first
    assert batch["observation.state"].shape == (k * m, 5)
    assert "observation.language.tokens" in batch  # the preprocessor ran before the policy
    full = fake.noises[0]
    assert full.shape == (k * m, 50, 32)
    torch.testing.assert_close(full[:, :4, :7], noise)
    # first T steps, postprocessed (noise + mean pixel 1.0, then × 10)
    assert out.shape == (k * m, 4, 7)
    torch.testing.assert_close(out, (noise + 1.0) * 10.0)


def test_same_noise_same_chunk_and_generator_path() -> None:
    policy = LeRobotChunkPolicy(FakePI0(), chunk_size=4)
    images, states = _inputs(2)
    noise = torch.randn(2, 4, 7)
    a = policy.sample_chunks(images, states, ["a", "b"], noise=noise)
    b = policy.sample_chunks(images, states, ["a", "b"], noise=noise)
    assert torch.equal(a, b)
    # the padded part of the model noise is fixed by pad_noise_seed, identical across calls
    n1, n2 = policy.policy.noises
    assert torch.equal(n1, n2)
    g = policy.sample_chunks(images, states, ["a", "b"], generator=torch.Generator().manual_seed(1))
    assert g.shape == (2, 4, 7) and not torch.equal(g, a)
    policy.reset()
    assert policy.policy.resets == 1


def test_errors_name_the_problem() -> None:
    policy = LeRobotChunkPolicy(FakePI0(chunk_size=10), chunk_size=4)
    images, states = _inputs(2)
    with pytest.raises(ValueError, match=r"noise must be \(B, T, A\)"):
        policy.sample_chunks(images, states, ["a", "b"], noise=torch.zeros(2, 3, 7))
    with pytest.raises(ValueError, match="list of B=2"):
        policy.sample_chunks(images, states, ["a"])
    with pytest.raises(ValueError, match="exceeds"):
        LeRobotChunkPolicy(FakePI0(chunk_size=2), chunk_size=4)
    with pytest.raises(ValueError, match="unknown LeRobot policy kind"):
        LeRobotPolicyConfig(kind="act")  # type: ignore[arg-type]


def test_missing_lerobot_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "lerobot", None)  # makes `import lerobot...` raise ImportError
    with pytest.raises(ImportError, match=r"pip install cover\[lerobot\]"):
        LeRobotChunkPolicy.from_pretrained(LeRobotPolicyConfig(kind="pi0", path="lerobot/pi0_base"))
