"""Verifier training at the base policy's own states: the training-mix collection and the windows made from it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cover.data.windows import ActionStats, WindowDataset
from cover.eval.closed_loop import layout_seed
from cover.eval.visited import (
    VisitedConfig,
    VisitedStates,
    collect_training_visited,
    concat_visited,
    training_layout_seed,
)
from cover.sim.expert import expert_chunk
from cover.sim.tasks import EVAL_TASKS, sample_training_task
from cover.training.negatives import NegativesConfig, build_negative_bank
from cover.training.visited import candidate_columns, join_visited, visited_windows

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_candidate_columns_spread_over_rephrases_first():
    # K = 2 rephrases x M = 2 samples, rows k*M + j: rephrase 0 sample 0, rephrase 1 sample 1, then the rest
    assert candidate_columns(2, 2, 4).tolist() == [0, 3, 1, 2]
    # K = 3, M = 2, 3 slots: one per rephrase, samples 0, 1, 0
    assert candidate_columns(3, 2, 3).tolist() == [0, 3, 4]
    assert sorted(candidate_columns(8, 5, 40).tolist()) == list(range(40))
    with pytest.raises(ValueError, match="count must be in"):
        candidate_columns(2, 2, 5)


def _visited(d: int = 4, k: int = 2, m: int = 2, c: int = 5, t: int = 3) -> VisitedStates:
    rng = np.random.default_rng(0)
    return VisitedStates(
        tasks=["train/a", "train/a", "train/b", "train/b"][:d],
        instructions=["put a on b", "put a on b", "put c in d", "put c in d"][:d],
        episode=np.array([0, 0, 1, 1][:d]), images=rng.integers(0, 255, (d, 8, 8, 3), dtype=np.uint8),
        histories=rng.normal(size=(d, c, 2)).astype(np.float32),
        history_mask=np.tile(np.arange(c) >= 2, (d, 1)),
        candidates=rng.normal(size=(d, k * m, t, 2)).astype(np.float32),
        references=rng.normal(size=(d, t, 2)).astype(np.float32), rmse=np.zeros((d, k * m)),
        num_rephrases=k, num_samples=m, states=rng.normal(size=(d, 3)).astype(np.float32),
        timestep=np.array([0, 3, 0, 3][:d]), executed=np.zeros(d, np.int64),
    )  # fmt: skip


def test_visited_windows_take_the_expert_chunk_as_truth_and_the_candidates_as_policy_samples():
    v = _visited()
    w, samples = visited_windows(v, history=2, chunk=4, samples=3, exclude_templates=["put c in d"])
    assert len(w) == 2 and w.tasks == ["put a on b"]  # the held-out template's decisions are gone
    np.testing.assert_array_equal(w.histories, v.histories[:2, 3:])  # the last C = 2 executed actions
    np.testing.assert_array_equal(w.history_mask, v.history_mask[:2, 3:])
    np.testing.assert_array_equal(w.chunks[:, :3], v.references[:2])  # recorded T = 3, zero-padded to 4
    assert (w.chunks[:, 3] == 0).all() and w.chunk_mask.tolist() == [[True, True, True, False]] * 2
    np.testing.assert_array_equal(samples[:, :, :3], v.candidates[:2][:, [0, 3, 1]])  # candidate_columns(2, 2, 3)
    np.testing.assert_array_equal(w.states, v.states[:2])
    assert w.timestep.tolist() == [0, 3] and w.episode.tolist() == [0, 0]
    with pytest.raises(ValueError, match="history must be in .1, 5."):
        visited_windows(v, history=6, chunk=3, samples=2)
    with pytest.raises(ValueError, match="nothing to train on"):
        visited_windows(v, 2, 3, 2, exclude_templates=["put a on b", "put c in d"])
    v.timestep = None
    with pytest.raises(ValueError, match="collect it again with collect_training_visited"):
        visited_windows(v, 2, 3, 2)


def _expert(n: int = 3, c: int = 2, t: int = 3) -> WindowDataset:
    rng = np.random.default_rng(1)
    return WindowDataset(
        images=rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8), states=rng.normal(size=(n, 3)).astype(np.float32),
        histories=rng.normal(size=(n, c, 2)).astype(np.float32), history_mask=np.ones((n, c), bool),
        chunks=rng.normal(size=(n, t, 2)).astype(np.float32), chunk_mask=np.ones((n, t), bool),
        task_index=np.zeros(n, np.int64), episode=np.array([0, 0, 1]), timestep=np.array([0, 1, 0]),
        tasks=["put a on b"], keypoints=np.zeros((n, 4), np.float32),
        counterfactuals=rng.normal(size=(n, 1, t, 2)).astype(np.float32), counterfactual_mask=np.ones((n, 1), bool),
        objects=np.ones((n, 3, 6), np.float32), counterfactual_objects=np.ones((n, 1, 2), np.int64),
    )  # fmt: skip


def test_joined_windows_rank_the_visited_candidates_by_their_distance_to_the_expert_chunk():
    v = _visited()
    w, samples = visited_windows(v, history=2, chunk=3, samples=4)
    expert = _expert()
    expert_samples = np.random.default_rng(2).normal(size=(3, 5, 3, 2)).astype(np.float32)
    joined, js = join_visited(expert, expert_samples, w, samples)
    assert len(joined) == 7 and joined.keypoints is None  # scene labels the visited states lack are dropped
    assert joined.objects is None and joined.counterfactual_objects is None
    assert set(joined.episode[:3]).isdisjoint(joined.episode[3:])  # a split by episode stays one
    assert joined.tasks == ["put a on b", "put c in d"]
    assert js.shape == (7, 4, 3, 2)  # each part's first min(5, 4) samples
    np.testing.assert_array_equal(js[3:], samples)
    cfg = NegativesConfig(counterfactual=1, policy=4, rank_weight=1.0, duplicate_threshold=0.0)
    stats = ActionStats(mean=np.array([0.1, -0.2], np.float32), std=np.array([0.5, 2.0], np.float32))
    bank = build_negative_bank(joined, cfg, stats, js)
    assert bank.valid[:3, 0].all() and not bank.valid[3:, 0].any()  # no counterfactual slot for visited rows
    # the policy slots' distance: naive RMS over the chunk in normalised units, against the expert's chunk
    ref = (v.references - stats.mean) / stats.std
    cand = (v.candidates[:, candidate_columns(2, 2, 4)] - stats.mean) / stats.std
    naive = np.sqrt(((cand - ref[:, None]) ** 2).mean(axis=(2, 3)))
    np.testing.assert_allclose(bank.distance[3:, 1:], naive, rtol=1e-5)
    small = _visited()
    small.images = small.images[:, :4, :4]
    with pytest.raises(ValueError, match="record the visited states at the data's image size"):
        join_visited(expert, None, visited_windows(small, 2, 3, 4)[0], samples)


class _SeededPolicy:
    chunk_size = 4
    action_dim = 7

    def sample_chunks(self, images, states, instructions, generator=None):
        out = 0.01 * torch.randn(len(instructions), 4, 7, generator=generator)
        out[..., 6] = 1.0
        return out


class _OneScene:
    """A generic env whose reset records the seeds it was given."""

    def __init__(self):
        import gymnasium as gym

        from cover.sim import GENERIC_ID

        self.env, self.seeds = gym.make(GENERIC_ID), []

    def reset(self, seed=None, options=None):
        self.seeds.append(seed)
        return self.env.reset(seed=seed, options=options)

    def __getattr__(self, name):
        return getattr(self.env, name)


def test_training_collection_records_banked_training_scenes_and_the_executed_candidate():
    holder: list[_OneScene] = []

    def factory():
        holder.append(_OneScene())
        return holder[0]

    # the tasks rollout 0 draws, redrawn by hand: bank only the template of the first one unlike the first
    rng = np.random.default_rng([0, 13, 0])
    drawn = [sample_training_task(rng) for _ in range(50)]
    skipped = drawn[0].instruction
    task = next(t for t in drawn if t.instruction != skipped)
    bank = {task.instruction: ["one phrasing", "another phrasing"]}
    cfg = VisitedConfig(episodes=1, num_rephrases=3, num_samples=2, max_chunks=2, history=6)
    v = collect_training_visited(_SeededPolicy(), bank, cfg, env_factory=factory)
    assert holder[0].seeds == [training_layout_seed(0, 0)]
    eval_layouts = {layout_seed(s, e) for s in range(3) for e in range(1000)}
    assert training_layout_seed(0, 0) not in eval_layouts and training_layout_seed(2, 999) not in eval_layouts
    assert set(v.instructions) == {task.instruction} and set(v.tasks) == {task.id}
    assert task.id.startswith("train/") and task.id not in {t.id for t in EVAL_TASKS}
    assert len(v) == 2 and v.candidates.shape == (2, 6, 4, 7) and v.timestep.tolist() == [0, 4]
    # the second decision's history is the executed candidate of the first (a row of rephrase k, sample 0)
    row = int(v.executed[0])
    assert row % cfg.num_samples == 0 and (v.executed == row).all()
    np.testing.assert_allclose(v.histories[1, 2:], v.candidates[0, row])
    # the reference is the expert's chunk from the recorded state (replayed independently)
    env = _OneScene()
    first, _ = env.reset(seed=training_layout_seed(0, 0), options={"task": task})
    np.testing.assert_array_equal(v.states[0], first["state"])
    np.testing.assert_allclose(v.references[0], expert_chunk(env.unwrapped, 4), rtol=1e-6)
    env.env.close()
    with pytest.raises(ValueError, match="holds 2 rephrases .* K = 4 needs K - 1"):
        collect_training_visited(_SeededPolicy(), bank, VisitedConfig(episodes=1, num_rephrases=4, num_samples=1))
    with pytest.raises(ValueError, match="none with a template the bank holds"):
        collect_training_visited(_SeededPolicy(), {}, VisitedConfig(episodes=1, num_samples=1, num_rephrases=1))


def test_training_rollouts_split_over_calls_record_the_same_decisions():
    templates = {sample_training_task(np.random.default_rng(i)).instruction for i in range(3000)}
    bank = {t: [f"{t} ({i})" for i in range(3)] for t in templates}
    cfg = VisitedConfig(episodes=3, num_rephrases=2, num_samples=2, max_chunks=2)
    whole = collect_training_visited(_SeededPolicy(), bank, cfg)
    first = collect_training_visited(_SeededPolicy(), bank, VisitedConfig(**{**cfg.__dict__, "episodes": 1}))
    rest = collect_training_visited(_SeededPolicy(), bank, VisitedConfig(**{**cfg.__dict__, "episodes": 2}), first=1)
    assert sorted(set(whole.episode.tolist())) == [0, 1, 2] and rest.episode.min() == 1
    np.testing.assert_array_equal(whole.candidates, np.concatenate([first.candidates, rest.candidates]))
    np.testing.assert_array_equal(whole.executed, np.concatenate([first.executed, rest.executed]))
    assert whole.instructions == first.instructions + rest.instructions


def test_concat_visited_keeps_every_decision_in_order_and_refuses_mixed_parts():
    a, b = _visited(), _visited()
    b.episode = b.episode + 2
    both = concat_visited([a, b])
    assert len(both) == 8 and both.episode.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    np.testing.assert_array_equal(both.candidates[4:], b.candidates)
    assert both.tasks == a.tasks + b.tasks and both.timestep.tolist() == [0, 3, 0, 3] * 2
    b.executed = None
    with pytest.raises(ValueError, match="some parts record executed"):
        concat_visited([a, b])
    with pytest.raises(ValueError, match="same K rephrases"):
        concat_visited([a, _visited(k=1, m=4)])


def test_cli_records_training_states_and_trains_a_verifier_on_them(tmp_path, capsys):
    import json

    from cover.cli import main
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy

    torch.manual_seed(0)
    stats = ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32))
    FlowPolicy(POLICY_PRESETS["tiny"].replace(state_dim=7), stats,
               ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32))).save_pretrained(tmp_path / "policy")
    main(["data", "generate", "--out", str(tmp_path / "data"), "--episodes", "2", "--seed", "3"])
    templates = {sample_training_task(np.random.default_rng(i)).instruction for i in range(3000)}
    bank = tmp_path / "bank.json"
    bank.write_text(json.dumps({t: [f"{t}, please", f"now {t}"] for t in templates}))
    capsys.readouterr()
    main(["data", "visited", "--out", str(tmp_path / "visited.npz"), "--policy", str(tmp_path / "policy"),
          "--rephrase-bank", str(bank), "--episodes", "2", "--num-rephrases", "2", "--num-samples", "2",
          "--max-chunks", "1"])
    printed = capsys.readouterr().out
    assert '"rollouts": 2' in printed and '"decisions": 2' in printed
    v = VisitedStates.load(tmp_path / "visited.npz")
    assert len(v) == 2 and sorted(set(v.episode.tolist())) == [0, 1]
    common = ["train", "verifier", "--data", str(tmp_path / "data"), "--preset", "debug", "--steps", "3",
              "--batch-size", "4", "--val-fraction", "0", "--rephrase-bank", str(bank)]
    main([*common, "--out", str(tmp_path / "plain")])
    main([*common, "--out", str(tmp_path / "with"), "--visited", str(tmp_path / "visited.npz")])
    plain, with_visited = (json.loads((tmp_path / d / "result.json").read_text()) for d in ("plain", "with"))
    # two more windows (one decision per rollout), each paired with its template and the two rephrases
    assert with_visited["train_pairs"] - plain["train_pairs"] == 2 * 3
    with pytest.raises(SystemExit, match="no rephrase bank at"):
        main(["data", "visited", "--out", str(tmp_path / "v2.npz"), "--policy", str(tmp_path / "policy"),
              "--rephrase-bank", str(tmp_path / "missing.json")])


def test_add_visited_drops_the_validation_templates_and_takes_trains_sizes():
    from cover.training.visited import add_visited

    expert = _expert()  # C = 2, T = 3, template "put a on b"
    val = _expert().subset(np.arange(1))
    val.tasks = ["put c in d"]  # the validation template
    samples = np.zeros((3, 2, 3, 2), np.float32)
    joined, js, added = add_visited(expert, val, samples, [_visited(), _visited()])
    assert added == 4 and len(joined) == 7  # two files x the two decisions of "put a on b"
    assert "put c in d" not in {joined.instruction(i) for i in range(len(joined))}
    assert joined.histories.shape[1:] == (2, 2) and js.shape == (7, 2, 3, 2)
    plain, none, added = add_visited(expert, None, None, [_visited()])
    assert added == 4 and none is None and len(plain) == 7  # no validation: every decision stays


def test_a_collection_job_run_in_this_process_gives_the_callers_thread_count_back(monkeypatch):
    """With one worker the demo runs its collection jobs in its own process: each at one torch thread, and the
    thread count the demo fixed for its later stages is back afterwards."""
    import cover.eval.visited as visited_module
    from cover.eval.stages.verifier import _collect_job
    from cover.policies.flow import FlowPolicy

    seen = []
    monkeypatch.setattr(FlowPolicy, "from_pretrained", classmethod(lambda cls, path: path))
    monkeypatch.setattr(visited_module, "collect_training_visited",
                        lambda policy, bank, cfg, first: seen.append((policy, cfg.episodes, first,
                                                                      torch.get_num_threads())) or "states")
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert _collect_job(("policy_dir", {}, VisitedConfig(episodes=50), 25, 7)) == "states"
        assert seen == [("policy_dir", 7, 25, 1)]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
