"""Visited-state evaluation: what CoVer sees at the base policy's own states, and the verifier replayed on it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from cover.eval.closed_loop import SimEnvFactory, layout_seed
from cover.eval.visited import (
    VisitedConfig,
    VisitedStates,
    collect_visited,
    gripper_phases,
    visited_metrics,
    visited_scores,
)
from cover.inference.selection import reference_rmse
from cover.sim.expert import expert_chunk

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _states(rmse: np.ndarray, k: int, m: int, episodes: np.ndarray | None = None, c: int = 5) -> VisitedStates:
    d = rmse.shape[0]
    rng = np.random.default_rng(0)
    return VisitedStates(
        tasks=["carrot_on_plate"] * d, instructions=["put the carrot on the plate"] * d,
        episode=np.arange(d) if episodes is None else episodes,
        images=rng.integers(0, 255, (d, 8, 8, 3), dtype=np.uint8),
        histories=rng.normal(size=(d, c, 2)).astype(np.float32), history_mask=np.ones((d, c), bool),
        candidates=rng.normal(size=(d, k * m, 3, 2)).astype(np.float32),
        references=np.zeros((d, 3, 2), np.float32), rmse=rmse, num_rephrases=k, num_samples=m,
    )  # fmt: skip


def test_gap_closure_of_hand_made_grids():
    # two decisions, K = 2 rephrases x M = 2 samples, rows k*M + j
    rmse = np.array([[0.1, 0.5, 0.3, 0.3], [0.4, 0.2, 0.6, 0.6]])
    v = _states(rmse, 2, 2)
    perfect = visited_metrics(-rmse, v, boot=50)
    assert perfect["gap_closure"] == pytest.approx(1.0) and perfect["spearman"] > 0.9
    # a verifier that prefers rephrase 1 and, inside it, sample 0: picks 0.3 and 0.6
    liking = np.array([[0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 1.0, 0.5]])
    r = visited_metrics(liking, v, boot=50)
    r1 = (rmse[0].mean() + rmse[1].mean()) / 2  # 0.3 and 0.45
    best = (0.1 + 0.2) / 2
    assert r["gap_closure"] == pytest.approx((r1 - (0.3 + 0.6) / 2) / (r1 - best))
    # the rephrase choice alone: rephrase means (0.3, 0.3) and (0.3, 0.6); rephrase 1 chosen both times
    assert r["rephrase_gap_closure"] == pytest.approx((0.375 - 0.45) / (0.375 - 0.3))
    # the flat argmax is the same cell here
    assert r["gap_closure_flat"] == pytest.approx(r["gap_closure"])
    assert r["tasks"]["carrot_on_plate"]["decisions"] == 2
    with pytest.raises(ValueError, match="scores must be"):
        visited_metrics(liking[:, :3], v)


def test_normalised_distance_weighs_each_dimension_by_the_action_std():
    # one decision, 2 candidates of 1 step x 2 dims; the reference is (0, 0); dim 0 spans 100x dim 1's range
    v = _states(np.zeros((1, 2)), k=1, m=2)
    v = dataclasses.replace(v, candidates=np.array([[[[3.0, 0.0]], [[0.0, 0.2]]]], np.float32),
                            references=np.zeros((1, 1, 2), np.float32))
    n = v.normalised(np.array([10.0, 0.1]))
    # by hand: sqrt(((3/10)^2 + 0) / 2) and sqrt((0 + (0.2/0.1)^2) / 2)
    np.testing.assert_allclose(n.rmse, [[np.sqrt(0.09 / 2), np.sqrt(4.0 / 2)]], rtol=1e-6)
    assert n.rmse[0].argmin() == 0 and reference_rmse(v.candidates[0], v.references[0]).argmin() == 1
    assert v.rmse.shape == (1, 2) and (v.rmse == 0).all()  # the original is untouched
    with pytest.raises(ValueError, match="action_std must be 2 positive finite values"):
        v.normalised(np.array([1.0, 0.0]))


def test_gripper_phases_of_a_hand_made_pair_of_decisions():
    # K = 2 rephrases x M = 1 sample, T = 2 steps, the action is the gripper command alone (1 = open)
    ref = np.array([[[0.0], [0.0]], [[1.0], [0.2]]], np.float32)  # carrying; closing at step 2
    cand = np.array([
        [[[0.1], [0.0]], [[0.9], [0.6]]],  # candidate 0 keeps the grip, candidate 1 releases at both steps
        [[[1.0], [1.0]], [[0.8], [0.1]]],  # candidate 0 never closes (1 of 2 steps wrong), candidate 1 closes
    ], np.float32)
    rmse = np.array([[0.05, 0.8], [0.6, 0.1]])
    v = VisitedStates(
        tasks=["t"] * 2, instructions=["i"] * 2, episode=np.arange(2), images=np.zeros((2, 4, 4, 3), np.uint8),
        histories=np.zeros((2, 1, 1), np.float32), history_mask=np.zeros((2, 1), bool), candidates=cand,
        references=ref, rmse=rmse, num_rephrases=2, num_samples=1,
    )  # fmt: skip
    r = gripper_phases(np.array([[0.0, 1.0], [0.0, 1.0]]), v)  # the verifier prefers candidate 1 both times
    assert set(r["all"]) == {"keep_closed", "close"}
    assert r["all"]["keep_closed"] == {"decisions": 1, "random": 0.5, "selected": 1.0, "oracle": 0.0}
    assert r["all"]["close"] == {"decisions": 1, "random": 0.25, "selected": 0.0, "oracle": 0.0}
    # over the instruction's own single sample every rule takes candidate 0
    assert r["instruction"]["keep_closed"] == {"decisions": 1, "random": 0.0, "selected": 0.0, "oracle": 0.0}
    assert r["instruction"]["close"] == {"decisions": 1, "random": 0.5, "selected": 0.5, "oracle": 0.5}
    with pytest.raises(ValueError, match="scores must be"):
        gripper_phases(np.zeros((2, 3)), v)


def test_bootstrap_interval_covers_the_estimate_and_shrinks_with_more_episodes():
    rng = np.random.default_rng(1)

    def width(n: int) -> tuple[float, list[float], float]:
        rmse = rng.uniform(0.1, 1.0, size=(n, 8))
        noisy = -rmse + rng.normal(scale=0.3, size=rmse.shape)
        r = visited_metrics(noisy, _states(rmse, 4, 2), boot=300)
        return r["gap_closure"], r["gap_closure_ci95"], r["gap_closure_ci95"][1] - r["gap_closure_ci95"][0]

    g, (lo, hi), small = width(400)
    assert lo <= g <= hi and 0.2 < g < 1.0  # a noisy but informative verifier
    assert width(25)[2] > small


@dataclass
class _Spec:
    history: int
    chunk: int


class _RecordingVerifier:
    """Scores a chunk by its first action's first coordinate; records the history it was handed."""

    def __init__(self, history: int, chunk: int) -> None:
        self.config = type("C", (), {"actions": _Spec(history, chunk)})()
        self.histories: list[tuple[torch.Tensor, torch.Tensor]] = []

    def encode_context(self, images, instructions):
        return torch.ones(len(instructions), 1)

    def encode_actions(self, histories, chunks, history_mask, chunk_mask):
        self.histories.append((histories.clone(), history_mask.clone()))
        return chunks[:, 0, :1]

    def score(self, context, actions):
        return (context[:, None, :] * actions).sum(-1)


def test_scores_read_the_verifiers_last_c_actions_or_none():
    v = _states(np.ones((3, 4)), 2, 2, c=5)
    ver = _RecordingVerifier(history=3, chunk=2)
    scores = visited_scores(ver, v, "executed")
    np.testing.assert_allclose(scores, v.candidates[:, :, 0, 0], rtol=1e-6)
    for d, (hist, mask) in enumerate(ver.histories):
        np.testing.assert_array_equal(hist[0].numpy(), v.histories[d, 2:])  # the right-aligned last 3
        assert mask.all()
    ver.histories.clear()
    visited_scores(ver, v, "none")
    assert all(not mask.any() and not hist.any() for hist, mask in ver.histories)
    # a verifier that reads the proprio state gets each decision's own; a file without states is refused
    reader = _RecordingVerifier(history=3, chunk=2)
    reader.state_dim, seen = 2, []
    reader.encode_context = lambda images, instructions, states: seen.append(states) or torch.ones(1, 1)
    with pytest.raises(ValueError, match="has none .recorded before states were kept"):
        visited_scores(reader, v)
    v.states = np.arange(6, dtype=np.float32).reshape(3, 2)
    visited_scores(reader, v)
    np.testing.assert_array_equal(torch.cat(seen).numpy(), v.states)
    with pytest.raises(ValueError, match="only 5 were recorded"):
        visited_scores(_RecordingVerifier(history=6, chunk=2), v)
    with pytest.raises(ValueError, match="action_history must be one of"):
        visited_scores(ver, v, "policy")


class _SeededPolicy:
    """Chunks that depend on the row's instruction and the noise draw; small steps so the env stays valid."""

    chunk_size = 4
    action_dim = 7

    def sample_chunks(self, images, states, instructions, generator=None):
        n = len(instructions)
        out = 0.01 * torch.randn(n, 4, 7, generator=generator)
        out[..., 6] = 1.0  # gripper open
        return out


def test_collect_records_what_cover_sees_against_an_independent_replay(tmp_path, tabletop_renders):
    renders = tabletop_renders
    instruction = "put the carrot on the plate"
    rephrases = {instruction: ["place the carrot onto the plate"]}
    cfg = VisitedConfig(episodes=1, num_rephrases=2, num_samples=2, max_chunks=2, history=6)
    v = collect_visited(_SeededPolicy(), {"carrot_on_plate": instruction}, rephrases, cfg)
    # the camera is off inside a chunk: reset + the last step of each of the 2 chunks, not every one of 8 steps
    assert renders["n"] == 1 + 2
    assert len(v) == 2 and v.candidates.shape == (2, 4, 4, 7) and v.instructions == [instruction] * 2
    assert not v.history_mask[0].any()
    # the second decision's history is the first decision's executed chunk: candidate 0 (instruction, sample 0)
    assert v.history_mask[1].tolist() == [False, False, True, True, True, True]
    np.testing.assert_allclose(v.histories[1, 2:], v.candidates[0, 0])
    # replay: reset a fresh env with the same layout, the expert chunk from there gives decision 0's RMSE
    env = SimEnvFactory().make("carrot_on_plate")
    first, _ = env.reset(seed=layout_seed(0, 0))
    np.testing.assert_array_equal(v.states[0], first["state"])  # the proprio state CoVer saw
    np.testing.assert_allclose(v.references[0], expert_chunk(env.unwrapped, 4), rtol=1e-6)
    np.testing.assert_allclose(v.rmse[0], reference_rmse(torch.as_tensor(v.candidates[0]),
                                                         expert_chunk(env.unwrapped, 4)).numpy(), rtol=1e-6)
    np.testing.assert_array_equal(v.images[0], first["image"])
    for action in v.candidates[0, 0]:
        second, *_ = env.step(action)  # this env renders every step
    np.testing.assert_array_equal(v.states[1], second["state"])
    np.testing.assert_array_equal(v.images[1], second["image"])  # the frame decision 1 read, rendered all the same
    assert v.images[1].std() > 5
    np.testing.assert_allclose(v.rmse[1], reference_rmse(torch.as_tensor(v.candidates[1]),
                                                         expert_chunk(env.unwrapped, 4)).numpy(), rtol=1e-6)
    env.close()
    back = VisitedStates.load(v.save(tmp_path / "visited.npz"))
    np.testing.assert_array_equal(back.candidates, v.candidates)
    np.testing.assert_array_equal(back.states, v.states)
    assert back.tasks == v.tasks and (back.num_rephrases, back.num_samples) == (2, 2)
    with pytest.raises(ValueError, match="need K = 3"):
        collect_visited(_SeededPolicy(), {"carrot_on_plate": instruction}, rephrases,
                        VisitedConfig(episodes=1, num_rephrases=3, num_samples=1))
    with pytest.raises(FileNotFoundError, match="no visited-state file"):
        VisitedStates.load(tmp_path / "missing.npz")


def test_alg2_picks_take_the_best_mean_rephrase_then_its_best_sample():
    from cover.eval.visited import alg2_picks

    # K = 2 rephrases x M = 3 samples; rephrase 1 has the higher mean although rephrase 0 holds the single best
    scores = np.array([[0.9, 0.0, 0.0, 0.5, 0.6, 0.4],
                       [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]])
    assert alg2_picks(scores, 2, 3).tolist() == [4, 2]
