"""PolicyAgent: the openpi-style step interface over a ChunkPolicy, with an optional fixed instruction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cover.policies.agent import PolicyAgent
from cover.policies.base import Agent


class RecordingPolicy:
    """A ChunkPolicy whose chunk is its noise plus a per-instruction offset; records what it was asked."""

    action_dim = 7
    chunk_size = 4

    def __init__(self) -> None:
        self.calls: list[list[str]] = []
        self.resets = 0

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        assert images.shape == (1, 16, 16, 3) and states.shape == (1, 5) and noise.shape == (1, 4, 7)
        self.calls.append(list(instructions))
        return noise + float(len(instructions[0]))

    def reset(self) -> None:
        self.resets += 1


def _obs(prompt: str = "put the cup on the plate") -> dict:
    return {
        "observation/image": np.zeros((16, 16, 3), np.uint8),
        "observation/state": np.zeros(5, np.float32),
        "prompt": prompt,
    }


def test_infer_returns_a_chunk_conditioned_on_the_prompt() -> None:
    policy = RecordingPolicy()
    agent = PolicyAgent(policy)
    assert isinstance(agent, Agent)
    out = agent.infer(_obs())
    assert out["actions"].shape == (4, 7) and out["actions"].dtype == np.float32
    assert policy.calls == [["put the cup on the plate"]] and out["instruction"] == "put the cup on the plate"
    assert out["policy_timing"]["infer_ms"] >= 0.0
    agent.reset()
    assert policy.resets == 1
    assert agent.metadata["chunk_size"] == 4 and agent.metadata["instruction_override"] is None


def test_fixed_instruction_overrides_the_prompt_for_the_whole_rollout() -> None:
    policy = RecordingPolicy()
    agent = PolicyAgent(policy, instruction="place the mug onto the dish", name="random_rephrase")
    for prompt in ("put the cup on the plate", "something else"):
        assert agent.infer(_obs(prompt))["instruction"] == "place the mug onto the dish"
    assert policy.calls == [["place the mug onto the dish"]] * 2
    assert agent.metadata["agent"] == "random_rephrase"
    agent.set_instruction(None)
    assert agent.infer(_obs("back to the prompt"))["instruction"] == "back to the prompt"
    with pytest.raises(ValueError, match="non-empty string"):
        agent.set_instruction("   ")


def test_seeded_agents_replay_and_steps_draw_fresh_noise() -> None:
    a, b = PolicyAgent(RecordingPolicy(), seed=3), PolicyAgent(RecordingPolicy(), seed=3)
    first_a, first_b = a.infer(_obs())["actions"], b.infer(_obs())["actions"]
    np.testing.assert_array_equal(first_a, first_b)
    assert not np.array_equal(first_a, a.infer(_obs())["actions"])
    assert not np.array_equal(first_a, PolicyAgent(RecordingPolicy(), seed=4).infer(_obs())["actions"])


def test_bad_observation_names_the_missing_key() -> None:
    agent = PolicyAgent(RecordingPolicy())
    obs = _obs()
    del obs["observation/state"]
    with pytest.raises(KeyError, match="observation/state"):
        agent.infer(obs)


def test_agent_drives_the_real_flow_policy() -> None:
    from test_policy_flow import make_policy

    agent = PolicyAgent(make_policy(), seed=0)
    obs = {
        "observation/image": np.zeros((32, 32, 3), np.uint8),
        "observation/state": np.zeros(3, np.float32),
        "prompt": "go",
    }
    out = agent.infer(obs)
    assert out["actions"].shape == (4, 7) and np.isfinite(out["actions"]).all()
    assert torch.is_tensor(torch.from_numpy(out["actions"]))


def test_a_state_beyond_float32_is_rejected_by_name_without_a_warning() -> None:
    import warnings

    from cover.policies.base import as_batch

    obs = {"observation/image": np.zeros((8, 8, 3), np.uint8), "observation/state": np.array([0.0, 1e39]),
           "prompt": "put carrot on plate"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the cast's overflow is expected and handled: no RuntimeWarning
        with pytest.raises(ValueError, match="finite 1-D float array"):
            as_batch(obs)
