"""Lockstep inference: `infer_batch` over N episodes (one policy call, one verifier call for all of them) gives
each episode what `VerifiedPolicy.infer` gives it alone, and the flow policy encodes K·N contexts, not K·M·N."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cover.inference.verified import VerifiedPolicy, VerifyConfig, infer_batch
from cover.policies.flow import FlowPolicy
from cover.rephrase.boot import FixedRephrases

pytestmark = pytest.mark.usefixtures("one_torch_thread_per_module")

PROMPT = "put the carrot on the plate"
REPHRASES = [PROMPT, "place the carrot on the dish", "set the orange vegetable on the plate"]


@pytest.fixture(scope="module")
def models(tiny_models):
    return tiny_models


def observation(policy: FlowPolicy, episode: int, step: int) -> dict:
    rng = np.random.default_rng(1000 * episode + step)
    return {
        "observation/image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(policy.config.state_dim).astype(np.float32),
        "prompt": PROMPT,
    }


def agents(policy, verifier, mode: str, n: int, **options) -> list[VerifiedPolicy]:
    out = []
    for e in range(n):
        cfg = VerifyConfig(mode=mode, num_rephrases=3, num_samples=4, seed=100 + e, gaussian_candidates=6, **options)
        a = VerifiedPolicy(policy, verifier if mode != "base" else None, cfg, rephrase_source=FixedRephrases(REPHRASES))
        a.reset()
        out.append(a)
    return out


CASES = [(m, {}) for m in ("base", "random_rephrase", "gaussian", "cover", "flat", "softmax", "gated",
                            "consistency")] + [
    ("cover", {"score_text": "rephrases"}),
    ("cover", {"rephrase_margin": 0.5}),
    ("cover", {"rephrase_memory": True}),
    ("cover", {"rephrase_commit": True}),
    ("cover", {"rephrase_boot": True}),
    ("cover", {"rephrase_boot": True, "boot_samples": 6}),
    ("cover", {"chunk_choice": "policy"}),
]


@pytest.mark.parametrize(("mode", "options"), CASES, ids=[m + "".join(f"-{k}" for k in o) for m, o in CASES])
def test_infer_batch_matches_infer_per_episode(models, mode, options):
    policy, verifier = models
    n, steps = 3, 3
    alone, together = agents(policy, verifier, mode, n, **options), agents(policy, verifier, mode, n, **options)
    for t in range(steps):
        obs = [observation(policy, e, t) for e in range(n)]
        want = [a.infer(o) for a, o in zip(alone, obs)]
        got = infer_batch(together, obs)
        for w, g in zip(want, got):
            assert (g["k"], g["j"], g["rephrase"]) == (w["k"], w["j"], w["rephrase"])
            np.testing.assert_allclose(g["actions"], w["actions"], atol=1e-5)
            np.testing.assert_allclose(g["scores"], w["scores"], atol=1e-5)
            assert set(g["timing"]) >= set(w["timing"])
    # episode state stayed per agent: the histories match the lone agents'
    for a, b in zip(alone, together):
        for x, y in zip(a._history.batch(1), b._history.batch(1)):
            torch.testing.assert_close(x, y, atol=1e-5, rtol=0)


def test_infer_batch_mixes_booted_and_fresh_episodes_like_infer(models):
    """rephrase_boot in lockstep: an episode that restarts mid-run is verified again while the others run the
    policy alone under their k*; every episode gets what it gets alone."""
    policy, verifier = models
    alone, together = (agents(policy, verifier, "cover", 3, rephrase_boot=True) for _ in range(2))
    for t in range(4):
        if t == 2:
            alone[1].reset(), together[1].reset()
        obs = [observation(policy, e, t) for e in range(3)]
        want = [a.infer(o) for a, o in zip(alone, obs)]
        got = infer_batch(together, obs)
        verified = [g["scores"].size > 0 for g in got]
        assert verified == ([True] * 3 if t == 0 else [False, t == 2, False])
        for w, g in zip(want, got):
            assert (g["k"], g["j"], g["rephrase"]) == (w["k"], w["j"], w["rephrase"])
            np.testing.assert_allclose(g["actions"], w["actions"], atol=1e-5)
            np.testing.assert_allclose(g["scores"], w["scores"], atol=1e-5)


def test_infer_batch_rejects_mixed_agents(models):
    policy, verifier = models
    mixed = agents(policy, verifier, "cover", 1) + agents(policy, verifier, "flat", 1)
    with pytest.raises(ValueError, match="sharing one policy"):
        infer_batch(mixed, [observation(policy, e, 0) for e in range(2)])
    texts = agents(policy, verifier, "cover", 1) + agents(policy, verifier, "cover", 1, score_text="rephrases")
    with pytest.raises(ValueError, match="score_text"):
        infer_batch(texts, [observation(policy, e, 0) for e in range(2)])
    with pytest.raises(ValueError, match="2 agents but 1 observations"):
        infer_batch(mixed, [observation(policy, 0, 0)])


def test_flow_policy_encodes_one_context_per_observation_and_instruction(models):
    policy = models[0]
    n, k, m = 3, 2, 4
    obs = [observation(policy, e, 0) for e in range(n)]
    images = torch.from_numpy(np.stack([o["observation/image"] for o in obs])).repeat_interleave(k * m, 0)
    states = torch.from_numpy(np.stack([o["observation/state"] for o in obs])).repeat_interleave(k * m, 0)
    instructions = [REPHRASES[i // m] for i in range(k * m)] * n
    noise = torch.randn(n * k * m, policy.chunk_size, policy.action_dim, generator=torch.Generator().manual_seed(0))
    rows = []
    encode = policy.net.encode_context
    policy.net.encode_context = lambda pixels, *a, **kw: rows.append(len(pixels)) or encode(pixels, *a, **kw)
    try:
        together = policy.sample_chunks(images, states, instructions, noise=noise)
        assert rows == [n * k]  # K·N contexts, not K·M·N
        alone = [
            policy.sample_chunks(images[e * k * m : (e + 1) * k * m], states[e * k * m : (e + 1) * k * m],
                                 instructions[: k * m], noise=noise[e * k * m : (e + 1) * k * m])
            for e in range(n)
        ]
    finally:
        policy.net.encode_context = encode
    torch.testing.assert_close(together, torch.cat(alone), atol=1e-5, rtol=0)
