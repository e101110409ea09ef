"""VerifiedPolicy over the real embedded FlowPolicy ("tiny") and Verifier ("debug"): the concurrent context
encoding must give exactly the results of the sequential path, and every mode must run end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cover.inference.selection import select_hierarchical
from cover.inference.verified import EXPERT_CHUNK_KEY, MODES, VerifiedPolicy, VerifyConfig
from cover.policies.flow import FlowPolicy
from cover.rephrase.boot import FixedRephrases

REPHRASES = [
    "place the carrot on the dish",
    "set the orange vegetable on the plate",
    "move the carrot to the plate",
]


@pytest.fixture(scope="module")
def models(tiny_models):
    return tiny_models


def observation(policy: FlowPolicy, seed: int, reference: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    obs = {
        "observation/image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(policy.config.state_dim).astype(np.float32),
        "prompt": "put the carrot on the plate",
    }
    if reference:  # the diagnostic oracle mode reads the expert's chunk, which the closed-loop harness supplies
        obs[EXPERT_CHUNK_KEY] = rng.standard_normal((policy.chunk_size, policy.action_dim)).astype(np.float32)
    return obs


def rollout(policy, verifier, **cfg) -> list[dict]:
    agent = VerifiedPolicy(
        policy,
        verifier,
        VerifyConfig(num_rephrases=4, num_samples=3, **cfg),
        rephrase_source=FixedRephrases(REPHRASES),
    )
    agent.reset()
    outs = [agent.infer(observation(policy, s, reference=cfg.get("mode") == "oracle")) for s in range(3)]
    agent.close()
    return outs


def test_concurrent_context_matches_sequential_exactly(models):
    policy, verifier = models
    concurrent = rollout(policy, verifier, concurrent_context=True)
    sequential = rollout(policy, verifier, concurrent_context=False)
    for a, b in zip(concurrent, sequential):
        assert np.array_equal(a["actions"], b["actions"]) and (a["k"], a["j"]) == (b["k"], b["j"])
        np.testing.assert_allclose(a["scores"], b["scores"], rtol=0, atol=1e-6)
        assert (a["k"], a["j"]) == select_hierarchical(torch.from_numpy(a["scores"]))
        assert a["scores"].shape == (4, 3) and np.all(np.abs(a["scores"]) <= 1 + 1e-5)
    # Scores change along the episode because h_t fills with the executed chunks.
    assert not np.allclose(concurrent[0]["scores"], concurrent[1]["scores"])


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_runs_on_the_real_models(models, mode):
    policy, verifier = models
    outs = rollout(
        policy, None if mode in ("base", "random_rephrase") else verifier, mode=mode, gaussian_candidates=8
    )
    for out in outs:
        assert (
            out["actions"].shape == (policy.chunk_size, policy.action_dim)
            and np.isfinite(out["actions"]).all()
        )
        assert out["timing"]["total_ms"] >= out["timing"]["policy_ms"] > 0


class _ContextSpy:
    """The real verifier, recording every context that candidates are scored against."""

    def __init__(self, verifier) -> None:
        self.inner, self.contexts = verifier, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def score(self, context, actions):
        self.contexts.append(context.detach().clone())
        return self.inner.score(context, actions)


def test_consensus_scoring_uses_the_mean_context_of_every_phrasing(models):
    """score_text="rephrases": each candidate is scored against the mean of the K unit contexts (instruction and
    rephrases, one image), computed here one phrasing at a time; "instruction" keeps the user's l' alone."""
    policy, verifier = models
    obs = observation(policy, 0)
    image = torch.from_numpy(obs["observation/image"])[None]
    texts = [obs["prompt"], *REPHRASES]
    with torch.inference_mode():
        one_by_one = torch.cat([verifier.encode_context(image, [t]) for t in texts])  # (K, D), each unit norm
    together = verifier.encode_context_texts(image, texts).detach()
    np.testing.assert_allclose(together.numpy(), one_by_one.numpy(), atol=1e-5)
    for score_text, expected in (("rephrases", one_by_one.mean(0)), ("instruction", one_by_one[0])):
        spy = _ContextSpy(verifier)
        agent = VerifiedPolicy(policy, spy, VerifyConfig(num_rephrases=4, num_samples=3, score_text=score_text),
                               rephrase_source=FixedRephrases(REPHRASES))
        agent.reset()
        out = agent.infer(obs)
        agent.close()
        assert len(spy.contexts) == 1
        np.testing.assert_allclose(spy.contexts[0].reshape(-1).numpy(), expected.numpy(), atol=1e-5)
        assert (out["k"], out["j"]) == select_hierarchical(torch.from_numpy(out["scores"]))
    assert not torch.allclose(one_by_one.mean(0), one_by_one[0], atol=1e-3)  # the two cases differ
    with pytest.raises(ValueError, match="one image"):
        verifier.encode_context_texts(image.expand(2, -1, -1, -1), texts[:2])
    with pytest.raises(ValueError, match="score_text must be one of"):
        VerifyConfig(score_text="original")
