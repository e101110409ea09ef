"""Inference contracts: the exact output and timing dicts of `infer`, what `reset()` clears, config bounds, the margin rule and the trace a `ScoreMonitor` keeps and writes."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading

import numpy as np
import pytest
import torch

import cover.inference.verified as verified
from cover.inference.monitor import ScoreMonitor, StepScore
from cover.inference.selection import reference_rmse, select_margin
from cover.inference.verified import (
    EXECUTED_KEY,
    EXPERT_CHUNK_KEY,
    MODES,
    VERIFIED_MODES,
    VerifiedPolicy,
    VerifyConfig,
    infer_batch,
)
from cover.rephrase.boot import FixedRephrases
from test_infer_verified import LEVELS, ORIGINAL, REPHRASES, FakePolicy, FakeVerifier, obs

TIMING_KEYS = {"policy_ms", "context_ms", "actions_ms", "overlap_ms", "overlap", "wait_ms", "total_ms", "verify_ms"}
OUT_KEYS = {"actions", "rephrase", "k", "j", "scores", "score", "timing"}
UNVERIFIED = ("base", "random_rephrase", "oracle")


def agent_for(mode: str, policy=None, verifier=None, monitor=None, **cfg) -> VerifiedPolicy:
    """K = 4 rephrases x M = 3 samples; a verifier only for the modes that need one."""
    policy = policy or FakePolicy()
    verifier = (verifier or FakeVerifier()) if mode in VERIFIED_MODES else None
    config = VerifyConfig(mode=mode, num_rephrases=4, num_samples=3, **cfg)
    return VerifiedPolicy(policy, verifier, config, rephrase_source=FixedRephrases(REPHRASES[1:]), monitor=monitor)


def full_obs(seed: int = 0) -> dict:
    """An observation every mode accepts (the oracle's privileged reference included; the others ignore it)."""
    return {**obs(seed=seed), EXPERT_CHUNK_KEY: np.full((3, 2), 2.0, np.float32)}


# ----------------------------------------------------------------------------------------------- infer outputs


@pytest.mark.parametrize("mode", MODES)
def test_infer_output_has_float32_arrays_python_scalars_and_the_same_timing_keys_in_every_mode(mode):
    agent = agent_for(mode)
    agent.reset()
    for seed in range(2):
        out = agent.infer(full_obs(seed))
        assert set(out) == OUT_KEYS | ({"rmse"} if mode == "oracle" else set())
        assert out["actions"].dtype == np.float32 and out["actions"].shape == (3, 2)
        assert type(out["k"]) is int and type(out["j"]) is int
        assert out["scores"].dtype == np.float32
        if mode in UNVERIFIED:
            assert out["scores"].shape == (0, 0) and out["score"] is None
        else:
            assert out["scores"].shape == ((1, 40) if mode == "gaussian" else (4, 3))
            assert type(out["score"]) is float and out["score"] == float(out["scores"][out["k"], out["j"]])
        if mode == "oracle":
            assert out["rmse"].dtype == np.float32 and out["rmse"].shape == (4, 3)
        t = out["timing"]
        assert set(t) == TIMING_KEYS  # "_start" never leaks out
        assert all(type(v) is float and math.isfinite(v) and v >= 0 for v in t.values())
        assert 0.0 <= t["overlap"] <= 1.0 and t["overlap_ms"] <= t["context_ms"] + 1e-9
        assert t["verify_ms"] == pytest.approx(t["total_ms"] - t["policy_ms"])
        if mode in UNVERIFIED:  # no verifier ran: nothing to time but the policy (and the oracle's RMSE choice)
            idle = ("context_ms", "overlap_ms", "overlap", "wait_ms") + (() if mode == "oracle" else ("actions_ms",))
            assert [t[key] for key in idle] == [0.0] * len(idle)
    agent.close()


class ManualClock:
    """Stands in for the `time` module of cover.inference.verified: time moves only when a fake component works."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance(self, ms: float) -> None:
        self.now += ms / 1e3


class ClockPolicy(FakePolicy):
    """Every sample_chunks call takes 10 ms of the manual clock."""

    def __init__(self, clock: ManualClock):
        super().__init__()
        self.clock = clock

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        out = super().sample_chunks(images, states, instructions, noise, generator)
        self.clock.advance(10.0)
        return out


class ClockVerifier(FakeVerifier):
    """encode_context takes 3 ms, every encode_actions call 2 ms; the dot products are free."""

    def __init__(self, clock: ManualClock):
        super().__init__()
        self.clock = clock

    def encode_context(self, images, instructions):
        out = super().encode_context(images, instructions)
        self.clock.advance(3.0)
        return out

    def encode_actions(self, histories, chunks, history_mask, chunk_mask=None):
        out = super().encode_actions(histories, chunks, history_mask, chunk_mask)
        self.clock.advance(2.0)
        return out


def _ms(policy=0.0, context=0.0, actions=0.0, wait=0.0, **extra) -> dict[str, float]:
    """Expected timing of a sequential (no worker) step in milliseconds: no overlap, verify = total - policy."""
    total = policy + context + actions
    return {"policy_ms": policy, "context_ms": context, "actions_ms": actions, "overlap_ms": 0.0, "overlap": 0.0,
            "wait_ms": wait, "total_ms": total, "verify_ms": total - policy, **extra}


SEARCH = _ms(policy=10.0, context=3.0, actions=2.0, wait=3.0)  # the context runs after the policy: all of it waited
POLICY_ONLY = _ms(policy=10.0)


@pytest.mark.parametrize(
    ("mode", "cfg", "expected"),
    [
        ("cover", {}, SEARCH),
        ("cover", {"rephrase_margin": 1.0}, SEARCH),
        ("cover", {"rephrase_memory": True}, SEARCH),
        ("flat", {}, SEARCH),
        ("softmax", {}, SEARCH),
        ("gaussian", {}, SEARCH),
        ("gated", {"gate_threshold": -10.0}, SEARCH),  # confident: (1, 1) alone is scored
        ("gated", {"gate_threshold": 10.0}, _ms(policy=10.0, context=3.0, actions=4.0, wait=3.0)),  # + the full grid
        ("base", {}, POLICY_ONLY),
        ("random_rephrase", {}, POLICY_ONLY),
        ("oracle", {}, POLICY_ONLY),
    ],
)
def test_timing_is_each_phase_of_the_step_in_milliseconds(monkeypatch, mode, cfg, expected):
    clock = ManualClock()
    monkeypatch.setattr(verified, "time", clock)
    agent = agent_for(mode, ClockPolicy(clock), ClockVerifier(clock), concurrent_context=False, **cfg)
    agent.reset()
    for seed in range(2):
        timing = agent.infer(full_obs(seed))["timing"]
        assert set(timing) == set(expected)
        for key, value in expected.items():
            assert timing[key] == pytest.approx(value, abs=1e-6), key


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("cover", _ms(policy=10.0, context=3.0, actions=2.0, batch=2.0)),  # context after the policy, one call
        ("gaussian", _ms(policy=10.0, context=3.0, actions=2.0, batch=2.0)),
        ("base", _ms(policy=10.0, batch=2.0)),
        ("oracle", _ms(policy=10.0, batch=2.0)),  # the RMSE choice takes no fake time
    ],
)
def test_lockstep_timing_is_that_of_the_whole_batched_call(monkeypatch, mode, expected):
    clock = ManualClock()
    monkeypatch.setattr(verified, "time", clock)
    policy, verifier = ClockPolicy(clock), ClockVerifier(clock)
    agents = [agent_for(mode, policy, verifier, concurrent_context=False, seed=s) for s in (0, 1)]
    for a in agents:
        a.reset()
    outs = infer_batch(agents, [full_obs(0), full_obs(1)])
    assert len(policy.calls) == 1
    for out in outs:
        assert set(out["timing"]) == set(expected)
        for key, value in expected.items():
            assert out["timing"][key] == pytest.approx(value, abs=1e-6), key
    assert outs[0]["timing"] is not outs[1]["timing"]  # each episode owns its dict


@pytest.mark.parametrize(
    "noise",
    [
        np.full((3, 2), 0.1),  # float64
        [[1, 2], [3, 4], [5, 6]],  # Python ints
        np.full((3, 2), 0.5, np.float16),
        torch.full((3, 2), 0.25, dtype=torch.float64),
    ],
)
def test_request_noise_reaches_the_policy_as_float32_whatever_its_dtype(noise):
    expected = np.asarray(noise, dtype=np.float32)
    policy = FakePolicy()
    agent = VerifiedPolicy(policy, None, VerifyConfig(mode="base"))
    agent.reset()
    out = agent.infer({**obs(), "noise": noise})
    sent = policy.calls[0]["noise"]
    assert sent.dtype == torch.float32 and tuple(sent.shape) == (1, 3, 2)
    np.testing.assert_array_equal(sent[0].numpy(), expected)
    np.testing.assert_array_equal(out["actions"], np.float32(0.5) * expected)  # level 0 + 0.5 * noise
    # lockstep: one episode's own noise next to another's generator draw, still one float32 batch
    policy = FakePolicy()
    agents = [VerifiedPolicy(policy, None, VerifyConfig(mode="base", seed=s)) for s in (0, 1)]
    for a in agents:
        a.reset()
    infer_batch(agents, [{**obs(), "noise": noise}, obs(seed=1)])
    sent = policy.calls[0]["noise"]
    assert sent.dtype == torch.float32 and tuple(sent.shape) == (2, 3, 2)
    np.testing.assert_array_equal(sent[0].numpy(), expected)


# ----------------------------------------------------------------------------------------------- episode state


def test_reset_clears_the_episode_and_the_next_infer_boots_again():
    monitor = ScoreMonitor()
    policy, verifier = FakePolicy(), FakeVerifier()
    agent = agent_for("cover", policy, verifier, monitor=monitor, concurrent_context=False)
    assert agent.rephrases == [] and agent.boot_latency_s == 0.0 and type(agent.boot_latency_s) is float
    agent.reset()
    assert agent.rephrases == [] and policy.resets == 1
    agent.infer(obs(seed=0))
    agent.infer(obs(seed=1))
    assert agent.rephrases == REPHRASES and verifier.cached == REPHRASES  # booted once for two steps
    assert verifier.action_calls[-1]["hmask"].any()
    agent.reset()
    assert agent.rephrases == [] and policy.resets == 2  # the old episode's rephrases are gone
    with pytest.raises(ValueError, match=EXECUTED_KEY):  # no chunk is pending after a reset
        agent.infer({**obs(), EXECUTED_KEY: 1})
    agent.infer(obs(seed=2))  # the same instruction, yet a new episode: boot runs again
    assert verifier.cached == REPHRASES * 2 and agent.rephrases == REPHRASES
    assert not verifier.action_calls[-1]["hmask"].any()  # and h_t starts empty
    assert [(s.episode, s.step) for s in monitor.steps] == [(0, 0), (0, 1), (1, 0)]


def test_reset_with_the_instruction_boots_at_once_and_records_the_boot_time():
    agent = agent_for("cover", concurrent_context=False)
    verifier = agent.verifier
    agent.reset(ORIGINAL, obs())
    assert agent.rephrases == REPHRASES and verifier.cached == REPHRASES
    assert type(agent.boot_latency_s) is float and agent.boot_latency_s >= 0.0
    agent.infer(obs())
    assert verifier.cached == REPHRASES  # the first infer with that instruction does not boot again
    base = VerifiedPolicy(FakePolicy(), None, VerifyConfig(mode="base"))
    assert base.boot_latency_s == 0.0
    base.reset(ORIGINAL)
    assert base.rephrases == [ORIGINAL] and base.boot_latency_s == 0.0


@pytest.mark.parametrize("index", range(4))
def test_rephrase_index_pins_that_rephrase_including_the_instruction_itself(index):
    for seed in (0, 1, 2):
        policy = FakePolicy()
        agent = agent_for("random_rephrase", policy, rephrase_index=index, seed=seed)
        for _ in range(2):  # every episode
            agent.reset()
            outs = [agent.infer(obs(seed=s)) for s in range(3)]
            assert {(o["k"], o["rephrase"]) for o in outs} == {(index, REPHRASES[index])}
        assert all(c["instructions"] == [REPHRASES[index]] for c in policy.calls)


def test_random_rephrase_without_an_index_never_uses_the_instruction_itself():
    picks = set()
    for seed in range(8):
        agent = agent_for("random_rephrase", seed=seed)
        agent.reset()
        picks |= {agent.infer(obs(seed=s))["k"] for s in range(2)}
    assert picks <= {1, 2, 3} and len(picks) > 1


# ----------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "cfg",
    [
        {"num_rephrases": 1, "num_samples": 1},
        {"gaussian_fit_samples": 2, "gaussian_candidates": 1},
        {"temperature": 1e-9},
        {"context_threads": 0},
        {"rephrase_margin": 0.0, "rephrase_memory": True},
        {"rephrase_index": -1},
        {"num_rephrases": 3, "rephrase_index": 0},
        {"num_rephrases": 3, "rephrase_index": 2},
    ],
)
def test_config_accepts_its_boundary_values(cfg):
    VerifyConfig(**cfg)
    VerifyConfig(mode="gaussian", **cfg)


@pytest.mark.parametrize(
    "cfg",
    [
        {"num_rephrases": 0},
        {"num_samples": 0},
        {"gaussian_fit_samples": 1},
        {"gaussian_candidates": 0},
        {"temperature": 0.0},
        {"temperature": float("nan")},
        {"context_threads": -1},
        {"rephrase_margin": float("nan")},
        {"num_rephrases": 3, "rephrase_index": -2},
        {"num_rephrases": 3, "rephrase_index": 3},
    ],
)
def test_config_rejects_values_past_its_bounds(cfg):
    with pytest.raises(ValueError):
        VerifyConfig(**cfg)


def test_num_candidates_is_what_one_chunk_boundary_samples():
    sizes = {"num_rephrases": 3, "num_samples": 2, "gaussian_fit_samples": 4}
    expected = {"cover": 6, "flat": 6, "gated": 6, "softmax": 6, "oracle": 6, "consistency": 6, "gaussian": 4,
                "base": 1, "random_rephrase": 1}
    assert {m: VerifyConfig(mode=m, **sizes).num_candidates for m in MODES} == expected


def test_gaussian_mode_with_one_candidate_verifies_that_single_draw():
    agent = agent_for("gaussian", gaussian_fit_samples=2, gaussian_candidates=1, concurrent_context=False)
    policy, verifier = agent.policy, agent.verifier
    agent.reset()
    out = agent.infer(obs())
    assert policy.calls[0]["n"] == 2 and out["scores"].shape == (1, 1) and (out["k"], out["j"]) == (0, 0)
    drawn = verifier.action_calls[0]["chunks"]
    assert drawn.shape[0] == 1 and np.array_equal(out["actions"], drawn[0].numpy())


# ----------------------------------------------------------------------------------------------- selection


def _naive_margin(grid: np.ndarray, z: float) -> tuple[int, int]:
    """select_margin's docstring, written out: switch to the best-mean row only past z standard errors."""
    kk, m = grid.shape
    means = grid.mean(axis=1)
    k = int(np.argmax(means))
    if k != 0 and z > 0:
        if m == 1:
            k = 0
        else:
            sigma = math.sqrt(float(((grid - means[:, None]) ** 2).sum()) / (kk * (m - 1)))
            if not means[k] - means[0] > z * sigma * math.sqrt(2.0 / m):
                k = 0
    return k, int(np.argmax(grid[k]))


def test_margin_with_two_samples_uses_their_pooled_spread():
    # deviations +-0.05 in both rows: sigma = sqrt(4 * 0.0025 / (2 * (2 - 1))) = 0.0707 = the standard error (M = 2)
    grid = torch.tensor([[0.1, 0.2], [0.9, 1.0]])  # row 1 is 0.8 above row 0: 11.3 standard errors
    assert select_margin(grid, 1.0) == (1, 1)
    assert select_margin(grid, 11.0) == (1, 1)  # 0.8 > 11 * 0.0707 = 0.778
    assert select_margin(grid, 12.0) == (0, 1)  # 0.8 < 12 * 0.0707 = 0.849
    assert select_margin(torch.tensor([[0.1, 0.2], [0.15, 0.25]]), 1.0) == (0, 1)  # 0.05 < 0.0707


def test_margin_matches_a_naive_reference_on_random_grids():
    rng = np.random.default_rng(0)
    branches = {m: set() for m in (1, 2, 3, 6)}
    for _ in range(12):
        for kk in (1, 2, 3, 5):
            for m in branches:
                grid = rng.normal(size=(kk, m)) * 0.1 + rng.normal(size=(kk, 1)) * 0.1
                for z in (0.0, 0.5, 1.0, 3.0, math.inf):
                    expected = _naive_margin(grid, z)
                    assert select_margin(torch.from_numpy(grid), z) == expected, (grid, z)
                    if z > 0 and int(np.argmax(grid.mean(axis=1))) != 0:
                        branches[m].add(expected[0] != 0)  # True: switched, False: kept row 0
    assert branches[1] == {False} and all(branches[m] == {True, False} for m in (2, 3, 6))


@pytest.mark.parametrize(
    "as_ref",
    [
        lambda r: torch.tensor(r, dtype=torch.float64),
        lambda r: torch.tensor(r, dtype=torch.float32),
        lambda r: torch.tensor(r, dtype=torch.float16),
        lambda r: torch.tensor(r, dtype=torch.int64),
        lambda r: torch.tensor(r, dtype=torch.bool),
        lambda r: np.asarray(r, dtype=np.float32),
        lambda r: r.tolist(),
    ],
    ids=["float64", "float32", "float16", "int64", "bool", "numpy", "list"],
)
def test_reference_rmse_computes_in_float64_for_any_real_reference(as_ref):
    chunks = torch.tensor([[[0.0, 1.0], [1.0, 1.0]], [[2.0, 0.0], [0.5, 1.0]], [[0.25, 0.75], [3.0, -1.0]]])
    ref = np.array([[1.0, 0.0], [1.0, 1.0]])  # 0/1 entries: every dtype holds them exactly
    naive = [math.sqrt(sum((c[t][a] - ref[t][a]) ** 2 for t in range(2) for a in range(2)) / 4) for c in chunks.tolist()]
    out = reference_rmse(chunks, as_ref(ref))
    assert out.dtype == torch.float64 and out.device.type == "cpu" and tuple(out.shape) == (3,)
    np.testing.assert_allclose(out.numpy(), naive, rtol=1e-12)


# ----------------------------------------------------------------------------------------------- monitor


def test_monitor_episode_returns_the_steps_of_the_requested_episode():
    monitor = ScoreMonitor()
    for e in range(3):
        monitor.new_episode()
        for s in range(e + 1):
            monitor.record([[float(10 * e + s)]], 0, 0, f"episode {e}")
    assert [s.selected for s in monitor.episode(0)] == [0.0]
    assert [s.selected for s in monitor.episode(1)] == [10.0, 11.0]
    assert [s.selected for s in monitor.episode(2)] == [20.0, 21.0, 22.0] and monitor.episode() == monitor.episode(2)
    assert monitor.episode(7) == [] and monitor.episode(-1) == []
    assert [(s.episode, s.step) for s in monitor.steps] == [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)]


def test_monitor_record_keeps_the_given_selected_score_and_excludes_unscored_cells():
    monitor = ScoreMonitor(threshold=0.8)
    grid = [[0.25, np.nan, 0.5], [0.75, 0.125, np.nan]]  # dyadic values: every mean below is exact
    first = monitor.record(grid, np.int64(1), np.int64(1), "r", selected=0.3)
    assert first == StepScore(episode=0, step=0, selected=0.3, best=0.75, mean=0.40625, k=1, j=1, rephrase="r",
                              low_confidence=True)
    assert type(first.k) is int and type(first.j) is int
    second = monitor.record(grid, 0, 2, "s")  # no selected score given: the grid's (k, j) cell
    assert second == StepScore(episode=0, step=1, selected=0.5, best=0.75, mean=0.40625, k=0, j=2, rephrase="s",
                               low_confidence=True)
    assert ScoreMonitor(threshold=0.75).record(grid, 0, 0, "t").low_confidence is False  # best == threshold


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_monitor_statistics_of_a_low_precision_grid_are_float64(dtype):
    grid = np.random.default_rng(0).uniform(-1, 1, (8, 5)).astype(dtype)  # the agent hands over float32 grids
    values = [float(v) for v in grid.ravel()]
    exact = math.fsum(values) / len(values)
    assert abs(float(grid.mean()) - exact) > 1e-9  # the case tells low-precision accumulation from float64
    entry = ScoreMonitor().record(grid, 3, 4, "r")
    assert entry.mean == pytest.approx(exact, rel=1e-12, abs=1e-15)
    assert entry.best == max(values) and entry.selected == float(grid[3, 4])


def _naive_slope(ys: list[float]) -> float:
    n = len(ys)
    xm, ym = (n - 1) / 2, sum(ys) / n
    return sum((x - xm) * (y - ym) for x, y in enumerate(ys)) / sum((x - xm) ** 2 for x in range(n))


def test_monitor_trend_is_the_least_squares_slope_of_the_last_five_steps_by_default():
    series = [5.0, 0.0, 1.0, 3.0, 2.0, 4.0, 4.5]
    monitor = ScoreMonitor()
    for y in series:
        monitor.record([[y, -9.0]], 0, 0, "r")
    assert _naive_slope(series[-5:]) != pytest.approx(_naive_slope(series[-6:]))  # the window matters here
    assert monitor.trend() == pytest.approx(_naive_slope(series[-5:]), abs=1e-12)
    for window in (2, 3, 6, 100):
        assert monitor.trend(window) == pytest.approx(_naive_slope(series[-window:]), abs=1e-12)


def test_monitor_trend_needs_two_steps_of_the_current_episode():
    monitor = ScoreMonitor()
    assert math.isnan(monitor.trend())
    for y in (0.1, 0.2, 0.3):
        monitor.record([[y]], 0, 0, "r")
    monitor.new_episode()  # the previous episode's steps do not count
    assert math.isnan(monitor.trend())
    monitor.record([[0.9]], 0, 0, "r")
    assert math.isnan(monitor.trend())
    monitor.record([[0.5]], 0, 0, "r")
    assert monitor.trend() == pytest.approx(-0.4, abs=1e-12)  # two steps: their difference


def test_save_json_writes_exactly_this_text_creating_missing_folders(tmp_path):
    monitor = ScoreMonitor(threshold=0.5)
    monitor.record([[0.25, 0.75]], 0, 1, "café")
    target = tmp_path / "runs" / "episode" / "trace.json"  # two missing levels
    assert monitor.save_json(str(target)) == target
    expected = (
        '{\n "threshold": 0.5,\n "steps": [\n  {\n   "episode": 0,\n   "step": 0,\n   "selected": 0.75,\n'
        '   "best": 0.75,\n   "mean": 0.5,\n   "k": 0,\n   "j": 1,\n   "rephrase": "caf\\u00e9",\n'
        '   "low_confidence": false\n  }\n ]\n}'
    )
    assert target.read_bytes() == expected.encode("ascii")
    assert ScoreMonitor().save_json(target).read_text() == '{\n "threshold": 0.0,\n "steps": []\n}'  # replaced
    assert sorted(os.listdir(target.parent)) == ["trace.json"]


def test_save_json_renames_a_hidden_tmp_file_from_beside_the_target(tmp_path, os_replace_moves):
    moves = os_replace_moves
    monitor = ScoreMonitor()
    monitor.record([[0.5]], 0, 0, "r")
    target = tmp_path / "trace.json"
    monitor.save_json(target)
    [(src, dst)] = moves
    assert dst == target and src.parent == target.parent and not src.exists()
    # hidden, beside the target, the target's suffix kept last (cover.atomic: writers that sniff extensions)
    assert src.name.startswith(".trace.") and src.name.endswith(".tmp.json") and len(src.name) > len(".trace..tmp.json")
    assert sorted(os.listdir(tmp_path)) == ["trace.json"]


def test_save_json_that_fails_keeps_the_old_file_and_leaves_no_tmp_file(tmp_path):
    target = tmp_path / "trace.json"
    good = ScoreMonitor()
    good.record([[0.5]], 0, 0, "r")
    before = good.save_json(target).read_bytes()
    bad = ScoreMonitor()
    bad.record([[0.5]], 0, 0, object())  # type: ignore[arg-type]  # not JSON-serialisable
    with pytest.raises(TypeError):
        bad.save_json(target)
    assert target.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["trace.json"]


# ----------------------------------------------------------------------------------------------- devices and dtypes


def _names_cpu(arg) -> bool:
    return isinstance(arg, (str, torch.device)) and torch.device(arg).type == "cpu"


class OnAccelerator(torch.Tensor):
    """A tensor on another device (a GPU), emulated on a CPU-only machine: results of its ops stay on that device
    (stay `OnAccelerator`), mixing it with a non-scalar CPU tensor raises as a device mismatch does, and only
    `.to("cpu", ...)` / `.cpu()` bring it back as a plain CPU tensor."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        moved = func is torch.Tensor.cpu or (
            func is torch.Tensor.to and (any(_names_cpu(a) for a in args[1:]) or _names_cpu(kwargs.get("device")))
        )
        if moved:
            with torch._C.DisableTorchFunctionSubclass():
                return func(*args, **kwargs).as_subclass(torch.Tensor)
        given = [t for a in (*args, *kwargs.values()) for t in (a if isinstance(a, (list, tuple)) else [a])]
        if any(type(t) is torch.Tensor and t.ndim > 0 for t in given):
            raise RuntimeError(f"Expected all tensors to be on the same device, but {func.__name__} got cpu too")
        return super().__torch_function__(func, types, args, kwargs)


def test_the_accelerator_stand_in_behaves_like_a_tensor_on_another_device():
    x = torch.tensor([1.0, 2.0]).as_subclass(OnAccelerator)
    assert type(x.to(torch.float64)) is OnAccelerator and type(x.mean()) is OnAccelerator  # still on the device
    assert type(x.to("cpu", torch.float64)) is torch.Tensor and type(x.cpu()) is torch.Tensor
    assert type(x + torch.tensor(1.0)) is OnAccelerator  # a 0-dim CPU tensor may join, as on CUDA
    with pytest.raises(RuntimeError, match="same device"):
        x + torch.zeros(2)


def test_selection_rules_take_score_grids_from_another_device_and_answer_on_the_cpu():
    from cover.inference.selection import (
        rephrase_scores,
        select_accumulated,
        select_flat,
        select_hierarchical,
        select_softmax,
    )

    rows = [[0.25, 0.75, 0.5], [0.5, 1.0, 0.0], [0.125, 0.25, 0.0]]  # dyadic: every mean below is exact
    grid = torch.tensor(rows, dtype=torch.float32).as_subclass(OnAccelerator)
    means = [sum(r) / 3 for r in rows]  # [0.5, 0.5, 0.125]: rows 0 and 1 tie
    s = rephrase_scores(grid)
    assert type(s) is torch.Tensor and s.device.type == "cpu" and s.dtype == torch.float64
    assert s.tolist() == means
    assert select_hierarchical(grid) == (0, 1) and select_flat(grid) == (1, 1) and select_margin(grid, 1.0) == (0, 1)
    assert select_softmax(grid, 1e-3, torch.Generator().manual_seed(0)) in {(0, 1), (1, 1)}  # a tied row, its best
    # the episode's totals so far live on the CPU (the previous decision's answer); this grid comes from the device
    k, j, totals = select_accumulated(grid, torch.tensor([0.0, 0.5, 0.0]))
    assert (k, j) == (1, 1) and type(totals) is torch.Tensor and totals.dtype == torch.float64
    assert totals.tolist() == [means[0], means[1] + 0.5, means[2]]
    k, j, again = select_accumulated(grid, totals)
    assert (k, j) == (1, 1) and type(again) is torch.Tensor and again.tolist() == [1.0, 1.5, 0.25]


def test_reference_rmse_takes_chunks_and_reference_from_any_device_and_answers_on_the_cpu():
    chunks = [[[0.0, 1.0], [1.0, 1.0], [4.0, 4.0]], [[2.0, 0.0], [0.5, 1.0], [0.0, 0.0]]]  # T = 3
    ref = [[1.0, 0.0], [1.0, 1.0]]  # T' = 2: the common steps are the first two
    naive = [math.sqrt(sum((c[t][a] - ref[t][a]) ** 2 for t in range(2) for a in range(2)) / 4) for c in chunks]
    far = lambda x: torch.tensor(x).as_subclass(OnAccelerator)  # noqa: E731
    for c, r in [(far(chunks), torch.tensor(ref)), (torch.tensor(chunks), far(ref)), (far(chunks), far(ref))]:
        out = reference_rmse(c, r)
        assert type(out) is torch.Tensor and out.dtype == torch.float64 and out.device.type == "cpu"
        np.testing.assert_allclose(out.numpy(), naive, rtol=1e-12)


@pytest.mark.parametrize(
    "as_chunks",
    [
        lambda c: torch.tensor(c, dtype=torch.float64),
        lambda c: torch.tensor(c, dtype=torch.float16),
        lambda c: torch.tensor(c, dtype=torch.int64),
        lambda c: torch.tensor(c, dtype=torch.bool),
        lambda c: np.asarray(c, dtype=np.float64),
        lambda c: np.asarray(c, dtype=np.uint8),
    ],
    ids=["float64", "float16", "int64", "bool", "numpy-float64", "numpy-uint8"],
)
def test_reference_rmse_computes_in_float64_for_any_real_chunks(as_chunks):
    chunks = [[[0.0, 1.0], [1.0, 1.0]], [[1.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, 0.0]]]  # 0/1: any dtype holds them
    ref = [[0.1, 0.7], [0.3, 1.0 / 3.0]]  # not float32 values: a float32 step anywhere shows at 1e-8
    naive = [math.sqrt(sum((c[t][a] - ref[t][a]) ** 2 for t in range(2) for a in range(2)) / 4) for c in chunks]
    out = reference_rmse(as_chunks(chunks), torch.tensor(ref, dtype=torch.float64))
    assert out.dtype == torch.float64 and out.device.type == "cpu" and tuple(out.shape) == (3,)
    np.testing.assert_allclose(out.numpy(), naive, rtol=1e-13)
    fine = np.array(chunks) + 0.1  # float64 candidates not representable in float32 either
    naive = [math.sqrt(sum((c[t][a] - ref[t][a]) ** 2 for t in range(2) for a in range(2)) / 4) for c in fine.tolist()]
    np.testing.assert_allclose(reference_rmse(torch.from_numpy(fine), torch.tensor(ref, dtype=torch.float64)).numpy(),
                               naive, rtol=1e-13)


def test_the_verifier_gets_bool_history_and_chunk_masks_right_aligned_to_what_ran():
    policy, verifier = FakePolicy(), FakeVerifier(history=4, chunk=5)  # C = 4; T = 5 > the policy's 3 steps
    agent = agent_for("cover", policy, verifier, concurrent_context=False)
    agent.reset()
    agent.infer(obs(seed=0))
    agent.infer({**obs(seed=1), EXECUTED_KEY: 2})  # 2 steps ran
    agent.infer({**obs(seed=2), EXECUTED_KEY: 1})  # 3 steps ran in all
    agent.infer(obs(seed=3))  # + the whole last chunk: 6 steps ran, the last 4 kept
    expected = [[False] * 4, [False, False, True, True], [False, True, True, True], [True] * 4]
    for call, want in zip(verifier.action_calls, expected):
        hmask, cmask = call["hmask"], call["cmask"]
        assert hmask.dtype == torch.bool and tuple(hmask.shape) == (12, 4)
        assert hmask.tolist() == [want] * 12
        assert cmask.dtype == torch.bool and cmask.tolist() == [[True] * 3 + [False] * 2] * 12
        assert call["hist"].dtype == torch.float32 and not call["hist"][~hmask].any()  # padding is zero
    # lockstep: each episode's own mask, still bool
    verifier = FakeVerifier()
    agents = [agent_for("cover", policy, verifier, concurrent_context=False, seed=s) for s in (0, 1)]
    for a in agents:
        a.reset()
    infer_batch(agents, [obs(seed=0), obs(seed=1)])
    infer_batch(agents, [{**obs(seed=2), EXECUTED_KEY: 1}, obs(seed=3)])
    hmask = verifier.action_calls[-1]["hmask"]
    assert hmask.dtype == torch.bool and hmask.tolist() == [[False, False, False, True]] * 12 + [
        [False, True, True, True]
    ] * 12


# ----------------------------------------------------------------------------------------------- instruction change


def test_a_new_instruction_mid_episode_reboots_keeps_h_t_and_is_logged_once(caplog):
    verifier = FakeVerifier()
    agent = agent_for("cover", verifier=verifier, concurrent_context=False)
    changed = "move the carrot next to the plate"

    def notes() -> list[logging.LogRecord]:
        return [r for r in caplog.records if r.name == verified.logger.name]

    with caplog.at_level(logging.INFO, logger=verified.logger.name):
        agent.reset()
        agent.infer(obs(seed=0))  # the episode's first boot: nothing changed
        agent.infer(obs(seed=1))
        assert notes() == []
        first = agent.infer({**obs(seed=2), "prompt": changed})
        [note] = notes()
        assert note.levelno == logging.INFO and changed in note.getMessage()
        agent.infer({**obs(seed=3), "prompt": changed})  # the same new instruction: no boot, no note
        assert len(notes()) == 1
        agent.reset(changed, obs())  # a reset that boots: not a change either
        agent.infer({**obs(seed=4), "prompt": changed})
        assert len(notes()) == 1
    assert agent.rephrases[0] == changed and verifier.cached.count(changed) == 2
    assert [c["instructions"] for c in verifier.context_calls[2:4]] == [[changed], [changed]]
    assert verifier.action_calls[2]["hmask"].all()  # h_t kept across the change (2 chunks of 3 ran, C = 4)
    assert first["scores"].shape == (4, 3) and agent.rephrases == [changed, *REPHRASES[1:]]


# ----------------------------------------------------------------------------------------------- context worker


class ThreadBudgetVerifier(FakeVerifier):
    """Records the torch intra-op thread count of the thread that encodes the context."""

    def __init__(self):
        super().__init__()
        self.threads: list[int] = []

    def encode_context(self, images, instructions):
        self.threads.append(torch.get_num_threads())
        return super().encode_context(images, instructions)


@pytest.mark.usefixtures("one_torch_thread")  # restores the caller's budget should the code under test change it
def test_the_context_worker_runs_under_its_own_thread_budget_and_never_sets_the_callers():
    fresh: list[int] = []
    probe = threading.Thread(target=lambda: fresh.append(torch.get_num_threads()))
    probe.start()
    probe.join()
    before = torch.get_num_threads()
    budget = max(fresh[0], before) + 2  # differs from what any thread has unless the worker sets it
    verifier = ThreadBudgetVerifier()
    agent = agent_for("cover", verifier=verifier, context_threads=budget)
    agent.reset()
    for seed in range(2):
        agent.infer(obs(seed=seed))
    agent.close()
    assert verifier.threads == [budget, budget]
    assert [c["thread"].startswith("cover-context") for c in verifier.context_calls] == [True, True]
    assert torch.get_num_threads() == before  # never the caller's budget
    verifier = ThreadBudgetVerifier()  # no worker: the context is encoded on the caller's thread, under its budget
    agent = agent_for("cover", verifier=verifier, context_threads=budget, concurrent_context=False)
    agent.reset()
    agent.infer(obs())
    assert verifier.threads == [before] and torch.get_num_threads() == before
    assert verifier.context_calls[0]["thread"] == threading.current_thread().name


class FakeCuda:
    """Stands in for torch.cuda's streams on a CPU-only machine and logs their use in order."""

    def __init__(self) -> None:
        self.events: list[tuple] = []
        self.current = "default"
        cuda = self

        class Stream:
            def __init__(self, device=None):
                self.device = torch.device(device)
                cuda.events.append(("new stream", self.device.type))

            def synchronize(self):
                cuda.events.append(("synchronize", cuda.current))

        self.Stream = Stream

    @contextlib.contextmanager
    def stream(self, stream):
        before, self.current = self.current, stream
        try:
            yield
        finally:
            self.current = before

    def current_stream(self, device=None):
        return ("current", self.current)


class CudaVerifier(FakeVerifier):
    """A FakeVerifier that says it lives on a CUDA device; logs which stream each context is encoded on."""

    device = "cuda"

    def __init__(self, cuda: FakeCuda):
        super().__init__()
        self.cuda = cuda

    def encode_context(self, images, instructions):
        self.cuda.events.append(("encode", self.cuda.current))
        return super().encode_context(images, instructions)


def test_a_cuda_verifier_encodes_each_context_on_its_side_stream_from_the_frame_and_instruction(monkeypatch):
    cuda = FakeCuda()
    for name in ("Stream", "stream", "current_stream"):
        monkeypatch.setattr(torch.cuda, name, getattr(cuda, name))
    recorded: list[tuple] = []
    monkeypatch.setattr(torch.Tensor, "record_stream", lambda t, s: recorded.append((t.clone(), s)), raising=False)
    verifier = CudaVerifier(cuda)
    agent = agent_for("cover", verifier=verifier)
    [(_, kind)] = cuda.events
    side = agent._stream
    assert kind == "cuda" and side is not None
    plain = agent_for("cover", concurrent_context=False)  # the same agent on the CPU: the same answers
    agent.reset()
    plain.reset()
    for seed in range(2):
        out, want = agent.infer(obs(seed=seed)), plain.infer(obs(seed=seed))
        np.testing.assert_array_equal(out["scores"], want["scores"])
        assert (out["k"], out["j"]) == (want["k"], want["j"])
        np.testing.assert_array_equal(out["actions"], want["actions"])
    agent.close()
    assert cuda.events[1:] == [("encode", side), ("synchronize", "default")] * 2  # encoded on the side stream
    assert [c["instructions"] for c in verifier.context_calls] == [[ORIGINAL]] * 2
    assert [c["shape"] for c in verifier.context_calls] == [(1, 8, 8, 3)] * 2
    # the context is handed to the caller's stream before use there
    assert [s for _, s in recorded] == [("current", "default")] * 2
    assert all(torch.equal(t, torch.tensor([[2.0, 0.0]])) for t, _ in recorded)


# ----------------------------------------------------------------------------------------------- boundaries (round 3)


def test_reference_rmse_of_a_single_candidate_and_no_candidate():
    chunk = [[[0.0, 1.0], [3.0, 1.0]]]  # N = 1
    ref = [[1.0, 1.0], [1.0, 1.0]]
    out = reference_rmse(torch.tensor(chunk), torch.tensor(ref))
    assert tuple(out.shape) == (1,) and out.dtype == torch.float64
    assert out.tolist() == [math.sqrt((1.0 + 0.0 + 4.0 + 0.0) / 4)]
    with pytest.raises(ValueError, match="need chunks"):
        reference_rmse(torch.zeros(0, 2, 2), torch.tensor(ref))  # N = 0: nothing to rank


def test_oracle_with_a_single_candidate_executes_it():
    policy = FakePolicy()
    agent = VerifiedPolicy(policy, None, VerifyConfig(mode="oracle", num_rephrases=1, num_samples=1))
    agent.reset()
    out = agent.infer(full_obs())
    assert (out["k"], out["j"], out["rephrase"]) == (0, 0, ORIGINAL) and out["rmse"].shape == (1, 1)
    np.testing.assert_array_equal(out["actions"], policy.calls[0]["out"][0].numpy())
    want = math.sqrt(sum((float(v) - 2.0) ** 2 for v in policy.calls[0]["out"][0].flatten()) / 6)
    assert out["rmse"][0, 0] == pytest.approx(want, rel=1e-6)


def test_margin_of_exactly_z_standard_errors_keeps_the_instruction():
    # deviations +-3/8 and +-1/2: sigma = sqrt((2 * 9/64 + 2 * 1/4) / (2 * 1)) = 5/8 exactly; M = 2: sqrt(2/M) = 1
    at = torch.tensor([[-0.375, 0.375], [0.125, 1.125]], dtype=torch.float64)  # S_1 - S_0 = 0.625 = 1 * sigma
    assert select_margin(at, 1.0) == (0, 1)  # "clearly better" is strictly more than z standard errors
    assert select_margin(at, 0.5) == (1, 1)
    above = at + torch.tensor([[0.0], [2.0**-10]], dtype=torch.float64)  # the same spread, a hair higher
    assert select_margin(above, 1.0) == (1, 1)
    # M = 8 (sqrt(2/M) = 1/2), deviations +-1: sigma = sqrt(16 / 14), S_1 - S_0 = 1, so the switch point is z = 2 / sigma
    rows = torch.tensor([[-1.0, 1.0] * 4, [0.0, 2.0] * 4], dtype=torch.float64)
    sigma = math.sqrt(16 / 14)
    assert select_margin(rows, 1.9 / sigma) == (1, 1) and select_margin(rows, 2.1 / sigma) == (0, 1)
    # no spread at all: any finite z switches to the better row, z = inf never does
    flat = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    assert select_margin(flat, 1e6) == (1, 0) and select_margin(flat, math.inf) == (0, 0)


def test_executed_steps_of_zero_are_accepted_and_commit_nothing():
    agent = agent_for("cover", concurrent_context=False)
    verifier = agent.verifier
    agent.reset()
    outs = [
        agent.infer({**obs(seed=0), EXECUTED_KEY: 0}),  # nothing pending after a reset: 0 is the only valid count
        agent.infer({**obs(seed=1), EXECUTED_KEY: np.int64(0)}),  # the first chunk did not run at all
        agent.infer({**obs(seed=2), EXECUTED_KEY: 0}),
        agent.infer({**obs(seed=3), EXECUTED_KEY: 3}),  # the whole third chunk ran
    ]
    masks = [c["hmask"][0].tolist() for c in verifier.action_calls]
    assert masks == [[False] * 4, [False] * 4, [False] * 4, [False, True, True, True]]
    np.testing.assert_array_equal(verifier.action_calls[3]["hist"][0, 1:].numpy(), outs[2]["actions"])
    with pytest.raises(ValueError, match=EXECUTED_KEY):
        agent.infer({**obs(seed=4), EXECUTED_KEY: -1})


@pytest.mark.parametrize("mode", ["base", "random_rephrase"])
def test_unverified_modes_report_the_one_sample_as_j_zero(mode):
    agent = agent_for(mode)
    agent.reset()
    outs = [agent.infer(obs(seed=s)) for s in range(2)]
    want_k = 0 if mode == "base" else agent._random_k
    assert [(o["k"], o["j"]) for o in outs] == [(want_k, 0)] * 2
    policy = FakePolicy()
    agents = [agent_for(mode, policy, seed=s) for s in (0, 1)]  # lockstep reports the same
    for a in agents:
        a.reset()
    assert [o["j"] for o in infer_batch(agents, [obs(seed=0), obs(seed=1)])] == [0, 0]


def test_random_rephrase_with_one_rephrase_uses_the_instruction():
    for seed in (0, 1):
        policy = FakePolicy()
        agent = VerifiedPolicy(policy, None, VerifyConfig(mode="random_rephrase", num_rephrases=1, seed=seed))
        agent.reset()
        outs = [agent.infer(obs(seed=s)) for s in range(2)]
        assert [(o["k"], o["j"], o["rephrase"]) for o in outs] == [(0, 0, ORIGINAL)] * 2
        assert [c["instructions"] for c in policy.calls] == [[ORIGINAL]] * 2
        agent.reset(ORIGINAL, obs())  # booting in reset too
        assert agent.infer(obs())["k"] == 0
        twins = [VerifiedPolicy(policy, None, VerifyConfig(mode="random_rephrase", num_rephrases=1, seed=s))
                 for s in (0, 1)]
        for a in twins:
            a.reset()
        assert [(o["k"], o["rephrase"]) for o in infer_batch(twins, [obs(), obs(seed=1)])] == [(0, ORIGINAL)] * 2


class RecordingRephrases(FixedRephrases):
    """FixedRephrases that keeps the first image o_0 each boot was given."""

    def __init__(self, table):
        super().__init__(table)
        self.images: list = []

    def rephrase_set(self, instruction, k, image=None):
        self.images.append(image)
        return super().rephrase_set(instruction, k, image)


def test_boot_hands_the_rephrase_source_the_first_frame():
    source = RecordingRephrases(REPHRASES[1:])
    agent = VerifiedPolicy(FakePolicy(), FakeVerifier(), VerifyConfig(num_rephrases=4, num_samples=3,
                                                                      concurrent_context=False),
                           rephrase_source=source)
    first, later = obs(seed=5), obs(seed=6)
    agent.reset(ORIGINAL, first)  # boot in reset: the given first observation's frame
    agent.reset(ORIGINAL)  # no observation: no frame
    agent.reset(ORIGINAL, {"prompt": ORIGINAL})  # an observation without a frame: none either
    agent.reset()
    agent.infer(later)  # boot at the first infer: that observation's frame
    got = source.images
    assert len(got) == 4 and got[1] is None and got[2] is None
    for image, o in ((got[0], first), (got[3], later)):
        assert isinstance(image, np.ndarray) and image.dtype == np.uint8
        np.testing.assert_array_equal(image, o["observation/image"])


class SpreadPolicy(FakePolicy):
    """chunk = level + SCALE * noise with a per-step/dim SCALE; action dim 1 never varies."""

    SCALE = torch.tensor([[1.0, 0.0], [0.25, 0.0], [2.0, 0.0]])

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        out = super().sample_chunks(images, states, instructions, noise, generator)
        levels = out - self.scale * noise
        return levels + self.SCALE * noise


def _naive_gaussian_draws(samples: list, eps: list, min_std: float) -> list:
    """mean + max(std, min_std) * eps, per step t and action dim a, std the population one (ddof 0)."""
    f, t_steps, dims = len(samples), len(samples[0]), len(samples[0][0])
    out = []
    for e in eps:
        draw = []
        for t in range(t_steps):
            row = []
            for a in range(dims):
                vals = [samples[i][t][a] for i in range(f)]
                mu = sum(vals) / f
                sd = max(math.sqrt(sum((v - mu) ** 2 for v in vals) / f), min_std)
                row.append(mu + sd * e[t][a])
            draw.append(row)
        out.append(draw)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_gaussian_draws_are_the_seeded_per_step_and_dim_gaussian_of_the_samples(seed):
    fit, n, min_std = 4, 6, 1e-3
    policy, verifier = SpreadPolicy(), FakeVerifier()
    agent = VerifiedPolicy(policy, verifier, VerifyConfig(mode="gaussian", gaussian_fit_samples=fit,
                                                          gaussian_candidates=n, gaussian_min_std=min_std,
                                                          seed=seed, concurrent_context=False))
    agent.reset()
    out = agent.infer(obs())
    gen = torch.Generator().manual_seed(seed)  # the documented order: the policy's noise, then the draws' eps
    noise = torch.randn(fit, 3, 2, generator=gen)
    eps = torch.randn(n, 3, 2, generator=gen)
    assert torch.equal(policy.calls[0]["noise"], noise)
    samples = (SpreadPolicy.SCALE * noise).tolist()  # level 0 (the instruction) + SCALE * noise
    want = _naive_gaussian_draws(samples, eps.tolist(), min_std)
    drawn = verifier.action_calls[0]["chunks"]
    np.testing.assert_allclose(drawn.numpy(), np.array(want), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["actions"], np.array(want[out["j"]]), rtol=1e-5, atol=1e-6)


def test_gaussian_draws_keep_a_dimension_the_policy_never_varies_within_the_std_floor():
    policy, verifier = SpreadPolicy(), FakeVerifier()
    agent = VerifiedPolicy(policy, verifier, VerifyConfig(mode="gaussian", gaussian_fit_samples=5,
                                                          gaussian_candidates=200, concurrent_context=False))
    agent.reset()
    agent.infer(obs())
    drawn = verifier.action_calls[0]["chunks"]  # (200, 3, 2)
    assert drawn[:, :, 1].abs().max() < 1e-4 * 6  # dim 1 is 0 in every sample: only the 1e-4 floor spreads it
    spread = drawn[:, :, 0].std(dim=0)  # the samples' spread differs by step: 1, 0.25, 2 times the noise
    assert spread[2] > 3 * spread[1] and spread[0] > 2 * spread[1]


class ChosenChunksPolicy(FakePolicy):
    """Returns the given (N, 3, 2) candidates whatever it is asked."""

    def __init__(self, chunks: torch.Tensor):
        super().__init__()
        self.chunks = chunks

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        super().sample_chunks(images, states, instructions, noise, generator)
        return self.chunks.clone()


_R64 = 1.5 + 2.0**-25  # not a float32 value: float32 rounds it to 1.5
_ULP = 2.0**-23  # float32's spacing on both sides of 1.5


@pytest.mark.parametrize(
    "as_ref",
    [
        lambda: np.full((3, 2), _R64),
        lambda: np.full((3, 2), _R64).tolist(),
        lambda: np.full((3, 2), _R64, dtype=np.longdouble),
        lambda: np.full((3, 2), _R64)[::-1],  # a reversed view (negative strides)
        lambda: torch.full((3, 2), _R64, dtype=torch.float64),
    ],
    ids=["float64", "list", "longdouble", "reversed-float64", "torch-float64"],
)
def test_oracle_takes_the_reference_in_float32_like_the_candidates(as_ref):
    chunks = torch.full((12, 3, 2), 10.0)
    chunks[4] = 1.5 - _ULP  # (k, j) = (1, 1): one float32 step below the float32 reference
    chunks[7] = 1.5 + _ULP  # (2, 1): one step above, nearer the float64 value but tied in float32
    agent = agent_for("oracle", ChosenChunksPolicy(chunks))
    agent.reset()
    out = agent.infer({**obs(), EXPERT_CHUNK_KEY: as_ref()})
    assert (out["k"], out["j"]) == (1, 1)  # the float32 tie goes to the lower index
    assert out["rmse"][1, 1] == out["rmse"][2, 1] == np.float32(_ULP) and out["rmse"][0, 0] == np.float32(8.5)


def test_oracle_takes_a_reversed_float32_reference():
    """A back-to-front view (negative strides) is read as the array it shows, as a contiguous copy would be."""
    reference = np.arange(6, dtype=np.float32).reshape(3, 2)[::-1]
    outs = []
    for ref in (reference, reference.copy()):
        agent = agent_for("oracle")
        agent.reset()
        outs.append(agent.infer({**obs(), EXPERT_CHUNK_KEY: ref}))
    assert (outs[0]["k"], outs[0]["j"]) == (outs[1]["k"], outs[1]["j"])
    np.testing.assert_array_equal(outs[0]["rmse"], outs[1]["rmse"])


def test_reference_rmse_takes_a_reversed_numpy_reference():
    chunks = np.arange(8, dtype=np.float64).reshape(2, 2, 2)
    reference = np.array([[0.0, 1.0], [5.0, 3.0]])[::-1]  # rows (5, 3), (0, 1)
    naive = [np.sqrt(np.mean((c - np.array([[5.0, 3.0], [0.0, 1.0]])) ** 2)) for c in chunks]
    np.testing.assert_allclose(reference_rmse(chunks[::-1], reference).numpy(), naive[::-1], rtol=1e-12)


class ParamsOnCuda(FakeVerifier):
    """A verifier module with no `device` attribute whose first parameter lives on a CUDA device."""

    def __init__(self):
        super().__init__()
        self.asked = 0

    def parameters(self):
        from types import SimpleNamespace

        self.asked += 1
        return iter([SimpleNamespace(device=torch.device("cuda", 0)), SimpleNamespace(device=torch.device("cpu"))])


def test_the_verifier_device_comes_from_its_attribute_else_its_first_parameter(monkeypatch):
    assert verified._device_of(torch.nn.Linear(2, 2, device="meta")) == torch.device("meta")
    assert verified._device_of(torch.nn.ReLU()) == torch.device("cpu")  # no parameters
    assert verified._device_of(object()) == torch.device("cpu")
    module = torch.nn.Linear(2, 2, device="meta")
    module.device = "cpu"  # an explicit device attribute wins over the parameters
    assert verified._device_of(module) == torch.device("cpu")
    cuda = FakeCuda()
    for name in ("Stream", "stream", "current_stream"):
        monkeypatch.setattr(torch.cuda, name, getattr(cuda, name))
    verifier = ParamsOnCuda()
    agent = agent_for("cover", verifier=verifier)
    assert agent._stream is not None and cuda.events == [("new stream", "cuda")] and verifier.asked == 1
    agent.close()
    assert agent_for("cover", verifier=ParamsOnCuda(), concurrent_context=False)._stream is None  # no worker


def test_a_rephrasing_mode_without_a_rephrase_source_boots_with_the_offline_rephraser():
    from cover.rephrase.boot import OfflineRephrases

    agent = VerifiedPolicy(FakePolicy(), FakeVerifier(), VerifyConfig(num_rephrases=3, num_samples=2,
                                                                      concurrent_context=False))
    agent.reset(ORIGINAL)
    expected = OfflineRephrases().rephrase_set(ORIGINAL, 3)  # the default source, asked on its own
    assert agent.rephrases == expected
    assert len(agent.rephrases) == 3 and agent.rephrases[0] == ORIGINAL and len(set(agent.rephrases)) == 3
    out = agent.infer(obs())
    assert out["scores"].shape == (3, 2) and out["rephrase"] in agent.rephrases


class TextLevelVerifier(FakeVerifier):
    """Each phrasing's context is its LEVEL; encode_context_texts gives one (1, D) row per phrasing."""

    def encode_context(self, images, instructions):
        super().encode_context(images, instructions)
        return torch.tensor([[LEVELS[instructions[0]], 0.0]])

    def encode_context_texts(self, images, texts):
        return torch.tensor([[LEVELS[t], 0.0] for t in texts])


def test_scoring_against_two_rephrases_uses_the_mean_context_of_both_phrasings():
    policy = FakePolicy()
    agent = VerifiedPolicy(policy, TextLevelVerifier(), VerifyConfig(num_rephrases=2, num_samples=3,
                                                                     score_text="rephrases",
                                                                     concurrent_context=False),
                           rephrase_source=FixedRephrases(REPHRASES[1:]))
    agent.reset(ORIGINAL)
    assert agent.rephrases == REPHRASES[:2]
    out = agent.infer(obs())
    chunks = policy.calls[-1]["out"]  # (K*M, T, A), rephrase-major
    mean_context = (LEVELS[REPHRASES[0]] + LEVELS[REPHRASES[1]]) / 2  # 0.5, not the instruction's 0.0
    expected = -(chunks.double().mean((1, 2)) - mean_context).abs().reshape(2, 3)
    np.testing.assert_allclose(out["scores"], expected.numpy(), rtol=0, atol=1e-6)


def test_the_monitor_keeps_the_chosen_rephrase_of_every_step(tmp_path):
    monitor = ScoreMonitor()
    agent = agent_for("cover", monitor=monitor, concurrent_context=False)
    agent.reset(ORIGINAL)
    outs = [agent.infer(full_obs(seed)) for seed in range(2)]
    assert [s.rephrase for s in monitor.steps] == [o["rephrase"] for o in outs]
    assert all(s.rephrase == REPHRASES[s.k] for s in monitor.steps)
    assert isinstance(monitor.steps[-1].rephrase, str)


class RaisingPolicy(FakePolicy):
    """sample_chunks raises once the context job has started on the worker."""

    def __init__(self, started: threading.Event):
        super().__init__()
        self.started = started

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        assert self.started.wait(10)
        raise RuntimeError("policy failed")


class SlowContextVerifier(FakeVerifier):
    """encode_context says it started, then takes a while before it says it finished."""

    def __init__(self):
        super().__init__(delay_s=0.3)
        self.started, self.finished = threading.Event(), threading.Event()

    def encode_context(self, images, instructions):
        self.started.set()
        out = super().encode_context(images, instructions)
        self.finished.set()
        return out


def test_close_waits_for_an_in_flight_context_job_and_stops_the_worker():
    verifier = SlowContextVerifier()
    agent = agent_for("cover", policy=RaisingPolicy(verifier.started), verifier=verifier)
    agent.reset(ORIGINAL)
    with pytest.raises(RuntimeError, match="policy failed"):
        agent.infer(full_obs())  # the context job is still running on the worker
    agent.close()
    assert verifier.finished.is_set()  # close returned only after the job ended ...
    assert not [t for t in threading.enumerate() if t.name.startswith("cover-context") and t.is_alive()]
