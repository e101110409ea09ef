"""VerifiedPolicy (paper Alg. 2) and its baselines against a counting fake policy and a recording fake verifier."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from cover.inference.monitor import ScoreMonitor
from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.policies.base import Agent
from cover.rephrase.boot import FixedRephrases
from cover.types import ActionSpec

ORIGINAL = "put the carrot on the plate"
REPHRASES = [
    ORIGINAL,
    "place the carrot on the dish",
    "set the orange vegetable on the plate",
    "move carrot to plate",
]
# Each rephrase shifts the policy's chunks to its own level; the fake verifier prefers chunks near TARGET.
LEVELS = {r: float(i) for i, r in enumerate(REPHRASES)}
TARGET = 2.0


class FakePolicy:
    """ChunkPolicy: chunk = level(instruction) + scale * noise; counts calls and batch sizes."""

    action_dim = 2
    chunk_size = 3

    def __init__(self, scale: float = 0.5, delay_s: float = 0.0):
        self.scale, self.delay_s = scale, delay_s
        self.calls: list[dict] = []
        self.resets = 0

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        assert images.shape[0] == states.shape[0] == len(instructions)
        assert noise is not None and noise.shape == (len(instructions), 3, 2)
        self.calls.append(
            {
                "n": len(instructions),
                "instructions": list(instructions),
                "noise": noise.clone(),
                "thread": threading.current_thread().name,
            }
        )
        if self.delay_s:
            time.sleep(self.delay_s)
        levels = torch.tensor([LEVELS.get(t, 0.0) for t in instructions])[:, None, None]
        out = levels + self.scale * noise
        self.calls[-1]["out"] = out.clone()
        return out

    def reset(self):
        self.resets += 1


@dataclass(frozen=True)
class _Cfg:
    actions: ActionSpec


class FakeVerifier:
    """Scores -|mean(chunk) - TARGET| (higher is better); records what it was asked."""

    def __init__(self, history: int = 4, chunk: int = 3, delay_s: float = 0.0):
        self.config = _Cfg(ActionSpec(dim=2, history=history, chunk=chunk))
        self.delay_s = delay_s
        self.context_calls: list[dict] = []
        self.action_calls: list[dict] = []
        self.cached: list[str] = []

    def cache_texts(self, texts):
        self.cached.extend(texts)

    def encode_context(self, images, instructions):
        self.context_calls.append(
            {
                "instructions": list(instructions),
                "thread": threading.current_thread().name,
                "shape": tuple(images.shape),
            }
        )
        if self.delay_s:
            time.sleep(self.delay_s)
        return torch.tensor([[TARGET, 0.0]])

    def encode_actions(self, histories, chunks, history_mask, chunk_mask=None):
        self.action_calls.append(
            {
                "hist": histories.clone(),
                "hmask": history_mask.clone(),
                "chunks": chunks.clone(),
                "cmask": None if chunk_mask is None else chunk_mask.clone(),
            }
        )
        real = chunk_mask.float() if chunk_mask is not None else torch.ones(chunks.shape[:2])
        mean = (chunks.mean(-1) * real).sum(-1) / real.sum(-1)
        return torch.stack([mean, torch.zeros_like(mean)], -1)  # (B, D=2)

    def score(self, context, actions):
        return -(actions[..., 0] - context[..., None, 0]).abs()


def obs(prompt: str = ORIGINAL, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 255, (8, 8, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(5).astype(np.float32),
        "prompt": prompt,
    }


def make(
    mode="cover", k=4, m=3, policy=None, verifier=None, **cfg
) -> tuple[VerifiedPolicy, FakePolicy, FakeVerifier]:
    policy = policy or FakePolicy()
    verifier = verifier or FakeVerifier()
    config = VerifyConfig(mode=mode, num_rephrases=k, num_samples=m, **cfg)
    agent = VerifiedPolicy(policy, verifier, config, rephrase_source=FixedRephrases(REPHRASES[1:]))
    return agent, policy, verifier


def test_is_an_agent_and_boots_with_the_instruction_first():
    agent, _, verifier = make()
    assert isinstance(agent, Agent)
    agent.reset(ORIGINAL, obs())
    assert agent.rephrases == REPHRASES and verifier.cached == REPHRASES
    assert agent.metadata["mode"] == "cover" and agent.metadata["chunk_size"] == 3


def test_one_batched_call_of_k_times_m_per_chunk_boundary():
    agent, policy, verifier = make(k=4, m=3)
    agent.reset()
    for step in range(3):
        out = agent.infer(obs(seed=step))
        assert len(policy.calls) == step + 1
        call = policy.calls[-1]
        assert call["n"] == 12
        assert call["instructions"] == [r for r in REPHRASES for _ in range(3)]
        assert out["scores"].shape == (4, 3) and out["actions"].shape == (3, 2)
    # Explicit, distinct per-candidate noise from the seeded generator.
    noises = torch.stack([c["noise"] for c in policy.calls])
    assert (
        not torch.equal(noises[0], noises[1]) and len({tuple(n.flatten().tolist()) for n in noises[0]}) == 12
    )


def _expected_grid(policy: FakePolicy, call: int, k: int, m: int) -> np.ndarray:
    """FakeVerifier's rule applied by hand to the chunks the policy returned: -|mean(chunk) - TARGET|."""
    chunks = policy.calls[call]["out"].numpy()
    return -np.abs(chunks.mean(axis=(1, 2)) - TARGET).reshape(k, m)


def test_scores_use_the_original_instruction_and_select_hierarchically():
    agent, policy, verifier = make(k=4, m=3)
    agent.reset()
    out = agent.infer(obs())
    assert [c["instructions"] for c in verifier.context_calls] == [[ORIGINAL]]
    assert verifier.context_calls[0]["shape"] == (1, 8, 8, 3)
    grid = _expected_grid(policy, 0, 4, 3)
    np.testing.assert_allclose(out["scores"], grid, rtol=0, atol=1e-5)
    k = int(np.argmax(grid.mean(axis=1)))  # naive reference of Alg. 2: best mean row, then its best chunk
    j = int(np.argmax(grid[k]))
    assert (out["k"], out["j"]) == (k, j) and k == 2  # the rephrase whose chunks sit at TARGET
    assert out["rephrase"] == REPHRASES[2]
    chosen = policy.calls[0]["out"][k * 3 + j]
    assert np.array_equal(out["actions"], chosen.numpy()) and out["score"] == pytest.approx(grid[k, j], abs=1e-5)


class FrameVerifier(FakeVerifier):
    """Context = the frame's mean pixel value, so a stale frame gives different scores; records every frame."""

    def __init__(self):
        super().__init__()
        self.frames: list[torch.Tensor] = []

    def encode_context(self, images, instructions):
        self.frames.append(images.clone())
        return torch.stack([images.float().mean(), torch.tensor(0.0)])[None]


def test_each_step_scores_against_the_context_of_its_own_frame():
    verifier = FrameVerifier()
    agent, policy, _ = make(k=2, m=3, policy=FakePolicy(scale=2.0), verifier=verifier)
    agent.reset()
    frames = [np.full((8, 8, 3), value, np.uint8) for value in (0, 2, 4)]  # o_t differs at every boundary
    for t, frame in enumerate(frames):
        out = agent.infer({**obs(seed=t), "observation/image": frame})
        np.testing.assert_array_equal(verifier.frames[t].numpy()[0], frame)
        chunks = policy.calls[t]["out"].numpy()
        expected = -np.abs(chunks.mean(axis=(1, 2)) - float(frame.mean())).reshape(2, 3)
        np.testing.assert_allclose(out["scores"], expected, rtol=0, atol=1e-5)
    assert len(verifier.frames) == 3
    agent.close()


def test_history_holds_the_last_c_executed_actions_with_a_real_mask():
    agent, _, verifier = make(k=2, m=2)  # verifier history C = 4, chunk T = 3
    agent.reset()
    first = agent.infer(obs(seed=0))
    assert not verifier.action_calls[0]["hmask"].any() and not verifier.action_calls[0]["hist"].any()
    second = agent.infer(obs(seed=1))
    hist, hmask = verifier.action_calls[1]["hist"], verifier.action_calls[1]["hmask"]
    assert hist.shape == (4, 4, 2) and hmask[0].tolist() == [False, True, True, True]
    assert torch.allclose(hist[0, 1:], torch.from_numpy(first["actions"]))
    agent.infer(obs(seed=2))
    hist = verifier.action_calls[2]["hist"][0]
    expected = np.concatenate([first["actions"], second["actions"]])[-4:]
    assert verifier.action_calls[2]["hmask"].all() and torch.allclose(hist, torch.from_numpy(expected))
    agent.reset()
    agent.infer(obs(seed=3))
    assert not verifier.action_calls[3]["hmask"].any()  # a new episode starts with an empty history


def test_masked_action_history_stays_masked_however_long_the_episode():
    agent, _, verifier = make(k=2, m=2, action_history="none")
    agent.reset()
    for t in range(4):  # 4 chunks of 3 steps: an "executed" history would be full from the third call on
        agent.infer(obs(seed=t))
        call = verifier.action_calls[t]
        assert call["hist"].shape == (4, 4, 2) and not call["hmask"].any() and not call["hist"].any()
    with pytest.raises(ValueError, match="action_history must be one of"):
        VerifyConfig(action_history="policy")


def test_policy_chunk_is_fit_to_the_verifier_window():
    agent, _, verifier = make(k=1, m=2, verifier=FakeVerifier(chunk=5))
    agent.reset()
    agent.infer(obs())
    call = verifier.action_calls[0]
    assert call["chunks"].shape == (2, 5, 2) and call["cmask"][0].tolist() == [True] * 3 + [False] * 2


class MeetingPolicy(FakePolicy):
    """Samples only after the context encoding has started too: proves the two run at the same time."""

    def __init__(self, meet: threading.Barrier, hold_s: float):
        super().__init__()
        self.meet, self.hold_s = meet, hold_s

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        self.meet.wait()  # raises BrokenBarrierError after its timeout unless encode_context is running
        time.sleep(self.hold_s)
        return super().sample_chunks(images, states, instructions, noise, generator)


class MeetingVerifier(FakeVerifier):
    def __init__(self, meet: threading.Barrier, hold_s: float):
        super().__init__()
        self.meet, self.hold_s = meet, hold_s

    def encode_context(self, images, instructions):
        self.meet.wait()
        time.sleep(self.hold_s)
        return super().encode_context(images, instructions)


def test_context_is_encoded_on_a_worker_concurrently_with_sampling():
    threads_before = torch.get_num_threads()
    meet = threading.Barrier(2, timeout=20)
    agent, _, verifier = make(
        k=2, m=2, policy=MeetingPolicy(meet, 0.1), verifier=MeetingVerifier(meet, 0.1)
    )
    agent.reset()
    out = agent.infer(obs())  # would raise BrokenBarrierError if the context ran after the policy
    assert verifier.context_calls[0]["thread"].startswith("cover-context")
    t = out["timing"]
    # both sides sleep 0.1 s after meeting, so most of the context time is hidden (generous: load can delay a side)
    assert t["overlap"] > 0.3 and t["overlap_ms"] > 0
    assert t["verify_ms"] == pytest.approx(t["total_ms"] - t["policy_ms"])
    sequential, _, v2 = make(
        k=2, m=2, policy=FakePolicy(delay_s=0.05), verifier=FakeVerifier(delay_s=0.05), concurrent_context=False
    )
    sequential.reset()
    seq = sequential.infer(obs())
    assert seq["timing"]["overlap_ms"] == 0 and seq["timing"]["overlap"] == 0
    assert v2.context_calls[0]["thread"] == threading.current_thread().name
    assert torch.get_num_threads() == threads_before  # the worker's thread budget never leaks into the caller
    agent.close()


def test_flat_mode_is_best_of_n():
    agent, policy, _ = make("flat", k=4, m=3, policy=FakePolicy(scale=2.0))
    agent.reset()
    for s in range(3):
        out = agent.infer(obs(seed=s))
        grid = _expected_grid(policy, s, 4, 3)
        np.testing.assert_allclose(out["scores"], grid, rtol=0, atol=1e-5)
        assert (out["k"], out["j"]) == np.unravel_index(int(np.argmax(grid)), grid.shape)


def test_gated_mode_keeps_the_first_candidate_when_confident():
    agent, policy, verifier = make("gated", k=4, m=3, gate_threshold=-10.0)
    agent.reset()
    out = agent.infer(obs())
    assert (out["k"], out["j"]) == (0, 0) and out["rephrase"] == ORIGINAL
    assert len(verifier.action_calls) == 1 and verifier.action_calls[0]["chunks"].shape[0] == 1
    assert np.isfinite(out["scores"][0, 0]) and np.isnan(out["scores"]).sum() == 11
    assert len(policy.calls) == 1 and policy.calls[0]["n"] == 12  # still one batched call

    strict, _, v2 = make("gated", k=4, m=3, gate_threshold=10.0)
    strict.reset()
    out = strict.infer(obs())
    assert [c["chunks"].shape[0] for c in v2.action_calls] == [1, 12] and out["k"] == 2


def test_softmax_mode_is_reproducible_and_picks_the_best_chunk_of_its_row():
    runs = []
    for _ in range(2):
        agent, _, _ = make("softmax", k=4, m=3, temperature=0.5)
        agent.reset()
        runs.append([(o["k"], o["j"]) for o in (agent.infer(obs(seed=s)) for s in range(4))])
        out = agent.infer(obs())
        assert out["j"] == int(np.argmax(out["scores"][out["k"]]))
    assert runs[0] == runs[1]


def test_random_rephrase_is_fixed_per_episode_unverified_and_single_sample():
    policy = FakePolicy()
    agent = VerifiedPolicy(
        policy,
        None,
        VerifyConfig(mode="random_rephrase", num_rephrases=4, seed=3),
        rephrase_source=FixedRephrases(REPHRASES[1:]),
    )
    agent.reset()
    outs = [agent.infer(obs(seed=s)) for s in range(4)]
    chosen = {o["rephrase"] for o in outs}
    assert len(chosen) == 1 and chosen != {ORIGINAL} and chosen <= set(REPHRASES)
    assert [c["n"] for c in policy.calls] == [1] * 4 and all(
        c["instructions"] == [outs[0]["rephrase"]] for c in policy.calls
    )
    assert outs[0]["score"] is None and outs[0]["scores"].shape == (0, 0)


def test_base_mode_is_the_policy_alone_and_honours_request_noise():
    policy = FakePolicy()
    agent = VerifiedPolicy(policy, None, VerifyConfig(mode="base"))
    agent.reset()
    noise = np.full((3, 2), 0.5, np.float32)
    out = agent.infer({**obs(), "noise": noise})
    assert policy.calls[0]["instructions"] == [ORIGINAL] and policy.calls[0]["n"] == 1
    assert np.allclose(out["actions"], 0.25)  # level 0 + 0.5 * noise
    with pytest.raises(ValueError, match="noise"):
        agent.infer({**obs(), "noise": np.zeros((2, 2), np.float32)})


def test_gaussian_mode_fits_policy_samples_and_verifies_draws():
    agent, policy, verifier = make("gaussian", gaussian_fit_samples=6, gaussian_candidates=20)
    agent.reset()
    out = agent.infer(obs())
    assert policy.calls[0]["n"] == 6 and policy.calls[0]["instructions"] == [ORIGINAL] * 6
    assert out["scores"].shape == (1, 20) and out["k"] == 0 and out["rephrase"] == ORIGINAL
    assert out["j"] == int(np.argmax(out["scores"][0]))
    samples = policy.calls[0]["out"]
    drawn = verifier.action_calls[0]["chunks"]
    # Draws follow the fitted per-step/dim Gaussian: same mean within sampling error, not the raw samples.
    assert torch.allclose(drawn.mean(0), samples.mean(0), atol=3 * samples.std(0).max() / 20**0.5 + 1e-6)
    assert not any(torch.equal(d, s) for d in drawn for s in samples)


def test_modes_that_verify_need_a_verifier_and_bad_modes_are_named():
    with pytest.raises(ValueError, match="needs a verifier"):
        VerifiedPolicy(FakePolicy(), None, VerifyConfig(mode="cover"))
    with pytest.raises(ValueError, match="unknown mode 'best'"):
        VerifyConfig(mode="best")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="-D actions"):
        v = FakeVerifier()
        v.config = _Cfg(ActionSpec(dim=7))
        VerifiedPolicy(FakePolicy(), v, VerifyConfig())
    agent, _, _ = make()
    with pytest.raises(KeyError, match="observation/image"):
        agent.infer({"prompt": ORIGINAL})


def test_monitor_traces_scores_flags_low_confidence_and_exports(tmp_path):
    monitor = ScoreMonitor(threshold=-0.3)
    agent = VerifiedPolicy(
        FakePolicy(scale=1.0),
        FakeVerifier(),
        VerifyConfig(num_rephrases=2, num_samples=2),
        rephrase_source=FixedRephrases(REPHRASES[1:]),
        monitor=monitor,
    )
    agent.reset()
    outs = [agent.infer(obs(seed=s)) for s in range(5)]
    assert len(monitor.steps) == 5 and [s.step for s in monitor.steps] == list(range(5))
    for out, step in zip(outs, monitor.steps):
        assert step.selected == pytest.approx(out["score"]) and step.best == pytest.approx(
            out["scores"].max()
        )
        assert step.low_confidence == (out["scores"].max() < -0.3) and step.k == out["k"]
    agent.reset()
    agent.infer(obs())
    assert monitor.steps[-1].episode == 1 and monitor.steps[-1].step == 0
    data = json.loads(monitor.save_json(tmp_path / "trace.json").read_text())
    assert (
        data["threshold"] == -0.3
        and len(data["steps"]) == 6
        and set(data["steps"][0]) >= {"best", "mean", "k"}
    )


def test_monitor_trend_and_nan_handling():
    monitor = ScoreMonitor(threshold=0.5)
    for s in [0.9, 0.8, 0.6, 0.4]:
        monitor.record(np.array([[s, np.nan]]), 0, 0, "x")
        assert monitor.steps[-1].mean == pytest.approx(s) and monitor.steps[-1].low_confidence == (s < 0.5)
    assert monitor.trend(4) == pytest.approx(-0.17, abs=1e-9)
    assert len(monitor.low_confidence_steps()) == 1
    with pytest.raises(ValueError, match="finite"):
        monitor.record(np.full((2, 2), np.nan), 0, 0, "x")


def _oracle(seed=0, scale=0.01, **cfg):
    policy = FakePolicy(scale=scale)
    config = VerifyConfig(mode="oracle", num_rephrases=4, num_samples=3, seed=seed, **cfg)
    return VerifiedPolicy(policy, None, config, rephrase_source=FixedRephrases(REPHRASES[1:])), policy


def test_oracle_mode_executes_the_candidate_nearest_to_the_privileged_reference():
    from cover.inference.verified import EXPERT_CHUNK_KEY

    agent, policy = _oracle()
    assert agent.privileged_reference_steps == 3 and make()[0].privileged_reference_steps == 0
    agent.reset()
    reference = np.array([[2.0, 2.0], [2.0, 2.01], [1.99, 2.0]], np.float32)  # rephrase 2's level (see LEVELS)
    out = agent.infer({**obs(), EXPERT_CHUNK_KEY: reference})
    candidates = policy.calls[0]["out"].numpy()  # (12, 3, 2), rephrase k repeated M = 3 times
    naive = [np.sqrt(np.mean([(c[t, d] - reference[t, d]) ** 2 for t in range(3) for d in range(2)])) for c in candidates]
    best = int(np.argmin(naive))
    assert best // 3 == 2 and (out["k"], out["j"]) == (best // 3, best % 3) and out["rephrase"] == REPHRASES[2]
    np.testing.assert_array_equal(out["actions"], candidates[best])
    np.testing.assert_allclose(out["rmse"].reshape(-1), naive, rtol=1e-5)
    assert out["score"] is None and out["scores"].shape == (0, 0)
    # a shorter reference compares the common steps only
    out = agent.infer({**obs(), EXPERT_CHUNK_KEY: np.full((1, 2), 3.0, np.float32)})
    first_steps = policy.calls[1]["out"].numpy()[:, 0]  # (12, 2)
    assert out["k"] * 3 + out["j"] == int(np.argmin([np.hypot(*(c - 3.0)) for c in first_steps]))
    with pytest.raises(KeyError, match="privileged/expert_chunk"):
        agent.infer(obs())


class _ScaledPolicy(FakePolicy):
    """FakePolicy with action statistics: dimension 0 spans 100x the range of dimension 1."""

    std = torch.tensor([10.0, 0.1])

    def normalize_actions(self, actions):
        return torch.as_tensor(actions) / self.std


def test_oracle_distance_normalised_weighs_every_dimension_by_the_policys_action_std():
    from cover.inference.verified import EXPERT_CHUNK_KEY

    reference = np.zeros((3, 2), np.float32)
    picks = {}
    for distance in ("env", "normalised"):
        policy = _ScaledPolicy(scale=1.0)
        config = VerifyConfig(mode="oracle", num_rephrases=4, num_samples=3, seed=3, oracle_distance=distance)
        agent = VerifiedPolicy(policy, None, config, rephrase_source=FixedRephrases(REPHRASES[1:]))
        agent.reset()
        out = agent.infer({**obs(), EXPERT_CHUNK_KEY: reference})
        c = policy.calls[0]["out"].numpy()  # (12, 3, 2)
        scale = np.array([10.0, 0.1]) if distance == "normalised" else np.ones(2)
        naive = [np.sqrt(np.mean(((x - reference) / scale) ** 2)) for x in c]  # naive per-candidate distance
        assert out["k"] * 3 + out["j"] == int(np.argmin(naive))
        picks[distance] = out["k"] * 3 + out["j"]
    assert picks["env"] != picks["normalised"]  # the case tells the two distances apart
    with pytest.raises(TypeError, match="needs a policy with normalize_actions"):
        agent = VerifiedPolicy(FakePolicy(), None, VerifyConfig(mode="oracle", num_rephrases=4, num_samples=3,
                                                                oracle_distance="normalised"),
                               rephrase_source=FixedRephrases(REPHRASES[1:]))
        agent.reset()
        agent.infer({**obs(), EXPERT_CHUNK_KEY: reference})
    with pytest.raises(ValueError, match="oracle_distance must be one of"):
        VerifyConfig(oracle_distance="meters")


def test_oracle_sees_exactly_the_candidates_cover_sees():
    cover, cover_policy, _ = make(mode="cover", k=4, m=3, seed=5)
    oracle, oracle_policy = _oracle(seed=5, scale=0.5)
    from cover.inference.verified import EXPERT_CHUNK_KEY

    for agent in (cover, oracle):
        agent.reset()
        for s in range(3):
            agent.infer({**obs(seed=s), EXPERT_CHUNK_KEY: np.zeros((3, 2), np.float32)})
    for a, b in zip(cover_policy.calls, oracle_policy.calls, strict=True):
        assert a["instructions"] == b["instructions"] and torch.equal(a["noise"], b["noise"])


def test_oracle_in_lockstep_matches_each_episode_alone():
    from cover.inference.verified import EXPERT_CHUNK_KEY, infer_batch

    refs = [np.full((3, 2), v, np.float32) for v in (1.0, 3.0)]
    alone = []
    for seed, ref in zip((0, 1), refs):
        agent, _ = _oracle(seed=seed, scale=0.5)
        agent.reset()
        alone.append(agent.infer({**obs(seed=seed), EXPERT_CHUNK_KEY: ref}))
    policy = FakePolicy(scale=0.5)
    agents = [
        VerifiedPolicy(policy, None, VerifyConfig(mode="oracle", num_rephrases=4, num_samples=3, seed=s),
                       rephrase_source=FixedRephrases(REPHRASES[1:]))
        for s in (0, 1)
    ]
    for a in agents:
        a.reset()
    batched = infer_batch(agents, [{**obs(seed=s), EXPERT_CHUNK_KEY: r} for s, r in zip((0, 1), refs)])
    assert len(policy.calls) == 1 and policy.calls[0]["n"] == 24
    for one, many in zip(alone, batched):
        assert (one["k"], one["j"]) == (many["k"], many["j"])
        np.testing.assert_allclose(one["actions"], many["actions"], atol=1e-6)


def test_random_rephrase_with_a_fixed_index_uses_that_rephrase_every_step():
    policy = FakePolicy()
    agent = VerifiedPolicy(
        policy, None, VerifyConfig(mode="random_rephrase", num_rephrases=4, rephrase_index=2),
        rephrase_source=FixedRephrases(REPHRASES[1:]),
    )
    for _ in range(2):  # two episodes
        agent.reset()
        outs = [agent.infer(obs(seed=s)) for s in range(3)]
        assert {o["rephrase"] for o in outs} == {REPHRASES[2]} and {o["k"] for o in outs} == {2}
    with pytest.raises(ValueError, match="rephrase_index"):
        VerifyConfig(mode="random_rephrase", num_rephrases=4, rephrase_index=4)


def test_reference_rmse_by_hand():
    from cover.inference.selection import reference_rmse

    chunks = torch.tensor([[[0.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [3.0, 3.0]]])  # (2, 2, 2)
    ref = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(reference_rmse(chunks, ref).numpy(), [1.0, np.sqrt(2.0)])
    np.testing.assert_allclose(reference_rmse(chunks, ref[:1]).numpy(), [1.0, 0.0])  # first step only
    with pytest.raises(ValueError, match="same A"):
        reference_rmse(chunks, torch.zeros(2, 3))


def test_rephrase_memory_sums_rephrase_scores_over_the_episode_and_resets_at_boot():
    agent, policy, _ = make(k=4, m=3, policy=FakePolicy(scale=4.0), rephrase_memory=True)  # noisy S_k
    agent.reset()
    totals, differs = np.zeros(4), 0
    for step in range(8):
        out = agent.infer(obs(seed=step))
        grid = _expected_grid(policy, step, 4, 3)
        totals += grid.mean(axis=1)  # naive reference: the running sum of S_k
        k = int(np.argmax(totals))
        assert (out["k"], out["j"]) == (k, int(np.argmax(grid[k])))
        differs += k != int(np.argmax(grid.mean(axis=1)))
    assert differs > 0  # the case tells the rule from Alg. 2's per-decision one
    agent.reset()  # a new episode forgets the sums: the first decision is Alg. 2's again
    out = agent.infer(obs(seed=9))
    grid = _expected_grid(policy, 8, 4, 3)
    assert out["k"] == int(np.argmax(grid.mean(axis=1)))


def test_rephrase_commit_keeps_the_first_decisions_rephrase_for_the_episode():
    agent, policy, _ = make(k=4, m=3, policy=FakePolicy(scale=4.0), rephrase_commit=True)  # noisy S_k
    agent.reset()
    committed, differs = None, 0
    for step in range(8):
        out = agent.infer(obs(seed=step))
        grid = _expected_grid(policy, step, 4, 3)
        if committed is None:
            committed = int(np.argmax(grid.mean(axis=1)))  # Alg. 2 at the first decision
        assert (out["k"], out["j"]) == (committed, int(np.argmax(grid[committed])))
        differs += committed != int(np.argmax(grid.mean(axis=1)))
    assert differs > 0  # the case tells the rule from Alg. 2's per-decision one
    agent.reset()  # a new episode chooses again
    out = agent.infer(obs(seed=9))
    grid = _expected_grid(policy, 8, 4, 3)
    assert out["k"] == int(np.argmax(grid.mean(axis=1)))


def test_rephrase_boot_verifies_the_first_decision_then_runs_the_policy_alone_under_its_rephrase():
    agent, policy, verifier = make(k=4, m=3, rephrase_boot=True)
    agent.reset()
    first = agent.infer(obs(seed=0))
    grid = _expected_grid(policy, 0, 4, 3)
    k = int(np.argmax(grid.mean(axis=1)))
    assert k == 2 and (first["k"], first["j"]) == (k, int(np.argmax(grid[k])))  # Alg. 2 at decision 1
    scored = len(verifier.action_calls)
    for step in range(1, 4):
        out = agent.infer(obs(seed=step))
        call = policy.calls[step]
        assert call["n"] == 1 and call["instructions"] == [REPHRASES[2]]  # one sample under k*, no grid
        assert np.array_equal(out["actions"], call["out"][0].numpy())
        assert (out["k"], out["j"], out["rephrase"], out["score"]) == (2, 0, REPHRASES[2], None)
    assert len(verifier.action_calls) == scored  # the verifier never ran after the first decision
    agent.reset()  # a new episode verifies its first decision again
    agent.infer(obs(seed=9))
    assert policy.calls[-1]["n"] == 12 and len(verifier.action_calls) == scored + 1


def test_boot_samples_size_only_the_verified_first_decision():
    agent, policy, _ = make(k=4, m=3, rephrase_boot=True, boot_samples=7)
    agent.reset()
    first = agent.infer(obs(seed=0))
    assert policy.calls[0]["n"] == 28 and first["scores"].shape == (4, 7)  # K x boot_samples at decision 1
    grid = _expected_grid(policy, 0, 4, 7)
    k = int(np.argmax(grid.mean(axis=1)))
    assert (first["k"], first["j"]) == (k, int(np.argmax(grid[k])))
    agent.infer(obs(seed=1))
    assert policy.calls[1]["n"] == 1 and policy.calls[1]["instructions"] == [REPHRASES[k]]


def test_rephrase_margin_keeps_the_instruction_unless_a_rephrase_is_clearly_better():
    agent, policy, _ = make(k=4, m=3, policy=FakePolicy(scale=4.0), rephrase_margin=1.0)
    agent.reset()
    kept = switched = 0
    for step in range(8):
        out = agent.infer(obs(seed=step))
        grid = _expected_grid(policy, step, 4, 3)
        means = grid.mean(axis=1)
        best = int(np.argmax(means))
        sigma = np.sqrt(((grid - means[:, None]) ** 2).sum() / (4 * 2))  # naive pooled within-row std
        k = best if means[best] - means[0] > 1.0 * sigma * np.sqrt(2 / 3) else 0
        assert (out["k"], out["j"]) == (k, int(np.argmax(grid[k])))
        kept += best != 0 and k == 0
        switched += k != 0
    assert kept > 0 and switched > 0  # the case exercises both branches of the rule


def test_rephrase_rules_are_validated():
    with pytest.raises(ValueError, match="rephrase_margin must be >= 0"):
        VerifyConfig(rephrase_margin=-0.5)
    with pytest.raises(ValueError, match="rephrase_memory is its own rephrase rule"):
        VerifyConfig(rephrase_margin=1.0, rephrase_memory=True)
    with pytest.raises(ValueError, match="rephrase_memory is its own rephrase rule"):
        VerifyConfig(rephrase_commit=True, rephrase_memory=True)
    assert VerifyConfig(rephrase_commit=True, rephrase_margin=1.645).rephrase_margin == 1.645  # these two combine
    with pytest.raises(ValueError, match="rephrase_memory is its own rephrase rule"):
        VerifyConfig(rephrase_boot=True, rephrase_memory=True)
    with pytest.raises(ValueError, match="rephrase_boot is a rule of mode 'cover', got mode 'flat'"):
        VerifyConfig(mode="flat", rephrase_boot=True)
    with pytest.raises(ValueError, match="boot_samples must be >= 0 and needs rephrase_boot"):
        VerifyConfig(boot_samples=10)


def test_chunk_choice_policy_keeps_alg2s_phrasing_and_runs_its_first_sample_unranked():
    agent, policy, _ = make(k=4, m=3, policy=FakePolicy(scale=4.0), chunk_choice="policy")
    agent.reset()
    not_best = 0
    for step in range(6):
        out = agent.infer(obs(seed=step))
        grid = _expected_grid(policy, step, 4, 3)
        k = int(np.argmax(grid.mean(axis=1)))  # naive reference: Alg. 2's k*
        assert (out["k"], out["j"], out["rephrase"]) == (k, 0, REPHRASES[k])
        assert np.array_equal(out["actions"], policy.calls[step]["out"][k * 3].numpy())  # k*'s first sample
        not_best += int(np.argmax(grid[k])) != 0
    assert not_best > 0  # the case tells the rule from Alg. 2's j* = argmax
    with pytest.raises(ValueError, match="chunk_choice 'policy' is a rule of mode 'cover'"):
        VerifyConfig(mode="flat", chunk_choice="policy")
    with pytest.raises(ValueError, match="chunk_choice must be one of"):
        VerifyConfig(chunk_choice="best")


class _SpreadPolicy(_ScaledPolicy):
    """_ScaledPolicy whose samples spread by a per-phrasing factor: phrasing 2 is the one the policy agrees on."""

    spread = {r: s for r, s in zip(REPHRASES, (1.0, 0.6, 0.05, 2.0))}

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        out = super().sample_chunks(images, states, instructions, noise=noise)
        levels = torch.tensor([LEVELS.get(t, 0.0) for t in instructions])[:, None, None]
        factor = torch.tensor([self.spread[t] for t in instructions])[:, None, None]
        out = levels + factor * (out - levels)
        self.calls[-1]["out"] = out.clone()
        return out


def _naive_disagreement(c: np.ndarray, k: int = 4, m: int = 3) -> np.ndarray:
    """(K·M, T, A) -> (K, M): each sample's mean RMSE to the other samples of its phrasing, loop by loop."""
    return np.array([[np.mean([np.sqrt(np.mean((c[m * r + j] - c[m * r + i]) ** 2)) for i in range(m) if i != j])
                      for j in range(m)] for r in range(k)])


def test_consistency_runs_without_a_verifier_and_executes_the_medoid_of_the_most_agreeing_phrasing():
    """Mode "consistency" against a naive reference: per phrasing the mean normalised RMSE of each sample to the
    others, the phrasing with the smallest mean, then its sample with the smallest."""
    policy = _SpreadPolicy(scale=1.0)
    config = VerifyConfig(mode="consistency", num_rephrases=4, num_samples=3, seed=4)
    agent = VerifiedPolicy(policy, None, config, rephrase_source=FixedRephrases(REPHRASES[1:]))
    agent.reset()
    out = agent.infer(obs())
    c = policy.calls[0]["out"].numpy() / np.array([10.0, 0.1])  # (12, 3, 2) in normalised units
    naive = _naive_disagreement(c)
    k = int(np.argmin(naive.mean(1)))
    assert k == 2 and (out["k"], out["j"]) == (k, int(np.argmin(naive[k]))) and out["rephrase"] == REPHRASES[2]
    np.testing.assert_array_equal(out["actions"], policy.calls[0]["out"].numpy()[3 * k + out["j"]])
    np.testing.assert_allclose(out["scores"], -naive, rtol=1e-5)
    assert policy.calls[0]["n"] == 12 and out["timing"]["policy_ms"] > 0
    # a policy without action statistics: each dimension divided by its std over the decision's candidates
    plain_policy = FakePolicy()
    plain = VerifiedPolicy(plain_policy, None, config, rephrase_source=FixedRephrases(REPHRASES[1:]))
    plain.reset()
    got = plain.infer(obs())
    raw = plain_policy.calls[0]["out"].numpy()
    c = raw / raw.std(axis=(0, 1), ddof=1, keepdims=True)
    naive = _naive_disagreement(c)
    np.testing.assert_allclose(got["scores"], -naive, rtol=1e-5)
    assert (got["k"], got["j"]) == (int(np.argmin(naive.mean(1))), int(np.argmin(naive[np.argmin(naive.mean(1))])))
