import json

import numpy as np
import pytest

from cover.eval.closed_loop import ClosedLoopConfig, load_episodes, plot_scores_over_time, run_closed_loop
from cover.eval.report import ID_TASKS, OOD_TASKS, ROWS, closed_loop_markdown

# Row strength: probability-like push toward success; "base+cover" should win, "gaussian+verifier" lose.
_STRENGTH = {r: i / (len(ROWS) - 1) for i, r in enumerate(ROWS)}


class _FakeEnv:
    """Success once the summed first action coordinate passes a seed-dependent goal within 10 steps."""

    def reset(self, seed=None):
        self.goal = 1.0 + (seed % 7) * 0.5
        self.pos, self.t = 0.0, 0
        return self._obs(), {"success": False}

    def _obs(self):
        return {"image": np.zeros((8, 8, 3), np.uint8), "state": np.array([self.pos], np.float32)}

    def step(self, action):
        self.pos += float(action[0])
        self.t += 1
        ok = self.pos >= self.goal
        return self._obs(), float(ok), ok, self.t >= 10, {"success": ok}


class _FakeAgent:
    def __init__(self, push):
        self.push = push

    def infer(self, obs):
        return {"actions": np.full((2, 7), self.push, np.float32), "score": self.push}

    def reset(self):
        pass

    @property
    def metadata(self):
        return {}


class _Agents:
    def build(self, row, task, instruction, seed):
        assert instruction.startswith(task)
        return _FakeAgent(0.45 * _STRENGTH[row])


class _Envs:
    def make(self, task):
        return _FakeEnv()


def _instructions():
    return {t: [f"{t} red-team", f"{t} other"] for t in ID_TASKS + OOD_TASKS}


@pytest.mark.parametrize("workers", [0, 2])
def test_closed_loop_json_shape_and_ordering(tmp_path, workers):
    cfg = ClosedLoopConfig(episodes=4, seeds=(0, 1, 2), workers=workers, videos_per_cell=0)
    res = run_closed_loop(cfg, _Agents(), _instructions(), tmp_path, env_factory=_Envs())
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert set(on_disk["rows"]) == set(ROWS)
    for row in ROWS:
        r = on_disk["rows"][row]
        assert set(r) == {"id_avg", "ood_avg", "id_ci95", "ood_ci95", "tasks"}
        assert set(r["tasks"]) == set(ID_TASKS + OOD_TASKS)
        for v in r["tasks"].values():
            assert set(v) == {"mean", "std", "successes", "n", "ci95"} and 0.0 <= v["mean"] <= 100.0
            assert v["n"] == 2 * 3 * 4 and v["mean"] == pytest.approx(100.0 * v["successes"] / v["n"])
            assert v["ci95"][0] <= v["mean"] <= v["ci95"][1]
        assert r["id_ci95"][0] <= r["id_avg"] <= r["id_ci95"][1]
        assert r["id_avg"] == pytest.approx(np.mean([r["tasks"][t]["mean"] for t in ID_TASKS]))
    rows = res["rows"]
    assert rows["base_rephrase+cover"]["id_avg"] > rows["base"]["id_avg"] + 15
    assert rows["base"]["id_avg"] == 0.0  # zero push never reaches the goal
    assert rows["base"]["id_ci95"] == [0.0, 0.0]  # paired resamples of all-failures cannot move
    gain = res["comparisons"]["base+cover - base"]["id"]
    assert gain["significant"] and gain["low"] > 0 and gain["estimate"] == pytest.approx(rows["base+cover"]["id_avg"])
    eps = load_episodes(tmp_path / "episodes.jsonl")
    assert len(eps) == len(ROWS) * 7 * 2 * 3 * 4
    assert all(e.decisions >= 1 for e in eps)
    assert res["decisions_per_second"]["base"] > 0
    md = closed_loop_markdown(on_disk)
    for t in ID_TASKS + OOD_TASKS:
        assert t in md
    assert "41.5" in md  # the paper's base ID average printed beside ours
    assert plot_scores_over_time(eps, tmp_path / "scores.png")
    assert (tmp_path / "scores.png").stat().st_size > 1000


class _FailingAgents(_Agents):
    """Builds agents until the OOD task tennis_in_basket, whose agent cannot boot."""

    def build(self, row, task, instruction, seed):
        if task == "tennis_in_basket":
            raise ValueError("rephrase_index 7 but boot produced only 7 distinct rephrases")
        return super().build(row, task, instruction, seed)


def test_a_failed_run_keeps_its_finished_episodes_apart_and_a_later_run_supersedes_them(tmp_path):
    from cover.eval.closed_loop import PARTIAL_EPISODES

    cfg = ClosedLoopConfig(rows=("base",), episodes=2, seeds=(0,), workers=0, videos_per_cell=0)
    with pytest.raises(ValueError, match="boot produced only 7"):
        run_closed_loop(cfg, _FailingAgents(), _instructions(), tmp_path, env_factory=_Envs())
    assert not (tmp_path / "results.json").exists() and not (tmp_path / "episodes.jsonl").exists()
    kept = load_episodes(tmp_path / PARTIAL_EPISODES)
    # the tasks before tennis_in_basket (task-major order), 2 instructions x 2 episodes each
    assert sorted({e.task for e in kept}) == sorted(set(ID_TASKS + OOD_TASKS) - {"tennis_in_basket"})
    assert len(kept) == 6 * 2 * 2
    run_closed_loop(cfg, _Agents(), _instructions(), tmp_path, env_factory=_Envs())
    assert (tmp_path / "results.json").exists() and not (tmp_path / PARTIAL_EPISODES).exists()


def test_every_row_is_compared_with_base_and_extra_pairs_by_hand(tmp_path):
    from types import SimpleNamespace

    from cover.eval.closed_loop import compare_rows, comparison_pairs

    cfg = ClosedLoopConfig(rows=("base", "base+cover", "oracle"), tasks=("carrot_on_plate", "redbull_on_plate"),
                           comparisons=(("oracle", "base+cover"), ("base+cover", "base")), bootstrap_resamples=200)
    assert comparison_pairs(cfg) == [("oracle", "base+cover"), ("base+cover", "base"), ("oracle", "base")]
    assert comparison_pairs(ClosedLoopConfig(rows=("base+cover", "oracle"), comparisons=())) == []
    won = {"base": [1, 0, 0, 0], "base+cover": [1, 1, 0, 0], "oracle": [1, 1, 1, 0]}  # per layout, both tasks
    episodes = [SimpleNamespace(row=r, task=t, instruction="i", seed=0, episode=e, success=bool(ok), ending=None)
                for r, outcome in won.items() for t in cfg.tasks for e, ok in enumerate(outcome)]
    out = compare_rows(episodes, cfg)
    assert list(out) == ["oracle - base+cover", "base+cover - base", "oracle - base"]
    assert out["oracle - base"]["id"]["estimate"] == pytest.approx(50.0)  # 75 % - 25 %
    assert out["oracle - base+cover"]["ood"]["estimate"] == pytest.approx(25.0)


def test_cli_compare_specs_are_parsed_and_checked():
    from cover.eval.cli import parse_comparisons

    rows = ("base", "base+cover", "base+cover_boot")
    assert parse_comparisons(("base+cover_boot:base+cover",), rows) == (("base+cover_boot", "base+cover"),)
    with pytest.raises(SystemExit, match="write ROW_A:ROW_B"):
        parse_comparisons(("base+cover_boot",), rows)
    with pytest.raises(SystemExit, match="oracle not among --rows"):
        parse_comparisons(("oracle:base",), rows)


def test_closed_loop_names_missing_task(tmp_path):
    cfg = ClosedLoopConfig(episodes=1, seeds=(0,), workers=0, videos_per_cell=0)
    with pytest.raises(ValueError, match="no instructions for task 'carrot_on_plate'"):
        run_closed_loop(cfg, _Agents(), {"x": ["y"]}, tmp_path, env_factory=_Envs())


class _ReferenceAgent:
    """Executes the privileged reference it is handed (or asks for none) and keeps every observation."""

    def __init__(self, steps):
        self.privileged_reference_steps = steps
        self.seen = []

    def infer(self, obs):
        from cover.inference.verified import EXPERT_CHUNK_KEY

        self.seen.append(obs)
        actions = obs.get(EXPERT_CHUNK_KEY, np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32), (3, 1)))
        return {"actions": actions, "k": len(self.seen) % 2}

    def reset(self):
        self.seen = []


def test_the_harness_hands_the_expert_chunk_only_to_agents_that_ask_for_it():
    """The reference equals the expert chunk computed independently at each decision state (replayed in a
    second env), so an agent executing it solves the task; an agent that does not ask sees no privileged key."""
    pytest.importorskip("mujoco")
    from cover.eval.closed_loop import run_episodes
    from cover.inference.verified import EXPERT_CHUNK_KEY
    from cover.sim.env import TabletopEnv
    from cover.sim.expert import expert_chunk

    asks, plain = _ReferenceAgent(3), _ReferenceAgent(0)
    envs = [TabletopEnv("carrot_on_plate", image_size=32) for _ in range(2)]
    replay = TabletopEnv("carrot_on_plate", render_observations=False)
    try:
        done = run_episodes([asks, plain], envs, "put carrot on plate", [7, 7], max_chunks=15)
        assert done[0].success and not done[1].success
        assert done[0].rephrases == [(i + 1) % 2 for i in range(done[0].decisions)]
        assert all(EXPERT_CHUNK_KEY not in o for o in plain.seen)
        state = replay.reset(seed=7)[0]["state"]
        for obs in asks.seen:
            np.testing.assert_array_equal(obs["observation/state"], state)
            np.testing.assert_array_equal(obs[EXPERT_CHUNK_KEY], expert_chunk(replay, 3))
            for a in obs[EXPERT_CHUNK_KEY]:
                state = replay.step(a)[0]["state"]
    finally:
        for e in (*envs, replay):
            e.close()


def test_first_choice_replay_values_rules_by_hand():
    from types import SimpleNamespace

    from cover.eval.diagnostics import first_choice_markdown, first_choice_outcomes, rephrase_outcomes

    ep = lambda row, task, e, ok: SimpleNamespace(row=row, task=task, instruction="i", seed=0, episode=e,  # noqa: E731
                                                  success=ok)
    # carrot: rephrase 1 succeeds at layout 0, rephrase 0 at layout 1; redbull: only rephrase 1, at layout 0
    won = {("carrot_on_plate", 0): 1, ("carrot_on_plate", 1): 0, ("redbull_on_plate", 0): 1}
    episodes = [ep(f"rephrase_{k}", t, e, won.get((t, e)) == k)
                for t in ("carrot_on_plate", "redbull_on_plate") for e in (0, 1) for k in (0, 1)]
    episodes.append(ep("base", "carrot_on_plate", 0, True))  # other rows are ignored
    outcomes = rephrase_outcomes(episodes)
    assert outcomes[("carrot_on_plate", "i", 0, 0)].tolist() == [0.0, 1.0]
    lay = sorted(outcomes)
    always0 = {x: 0 for x in lay}
    assert first_choice_outcomes(outcomes, always0) == {"carrot_on_plate": [0.0, 1.0], "redbull_on_plate": [0.0, 0.0]}
    uniform = {x: np.array([0.5, 0.5]) for x in lay}
    assert first_choice_outcomes(outcomes, uniform)["redbull_on_plate"] == [0.5, 0.0]
    best = {x: int(np.argmax(outcomes[x])) for x in lay}
    lines = first_choice_markdown(outcomes, {"k0": always0, "best": best}, reference="k0").splitlines()
    assert lines[2] == "| k0 | 50 | 0 | 50.0 | – | 0.0 | – |"
    assert lines[3].startswith("| best | 100 | 50 | 100.0 | +50.0 [+0.0, +100.0] | 50.0 | +50.0 [")
    with pytest.raises(ValueError, match=r"no outcome for rephrase k = \[1\]"):
        rephrase_outcomes(episodes[:-2])  # redbull layout 1 lost its rephrase_1 episode
    with pytest.raises(ValueError, match="no rephrase_<k> rows"):
        rephrase_outcomes(episodes[-1:])
    with pytest.raises(ValueError, match="outside the K = 2 rephrases"):
        first_choice_outcomes(outcomes, {x: 2 for x in lay})
    with pytest.raises(KeyError, match="no pick for layout"):
        first_choice_outcomes(outcomes, {lay[0]: 0})


def test_oracle_rephrase_table_by_hand():
    from types import SimpleNamespace

    from cover.eval.diagnostics import oracle_rephrase_markdown

    cell = lambda v: {"mean": v, "std": 0.0}  # noqa: E731
    results = {"rows": {
        "base+cover": {"tasks": {"carrot_on_plate": cell(50.0), "redbull_on_plate": cell(20.0)}},
        "rephrase_0": {"tasks": {"carrot_on_plate": cell(40.0), "redbull_on_plate": cell(0.0)}},
        "rephrase_1": {"tasks": {"carrot_on_plate": cell(80.0), "redbull_on_plate": cell(30.0)}},
        "rephrase_2": {"tasks": {"carrot_on_plate": cell(75.0), "redbull_on_plate": cell(60.0)}},
    }}
    ep = lambda task, ks: SimpleNamespace(row="base+cover", task=task, rephrases=ks)  # noqa: E731
    episodes = [ep("carrot_on_plate", [2, 2, 0]), ep("carrot_on_plate", [2, 1]),  # k = 2 on 3 of 5 decisions
                ep("redbull_on_plate", [1, 1, 2])]
    lines = oracle_rephrase_markdown(results, episodes).splitlines()
    assert lines[2] == "| carrot_on_plate | 1 | 80.0 | 65.0 | 2 (60 % of decisions) | 75.0 | yes |"
    assert lines[3] == "| redbull_on_plate | 2 | 60.0 | 30.0 | 1 (67 % of decisions) | 30.0 | no |"
    assert oracle_rephrase_markdown({"rows": {"base": results["rows"]["base+cover"]}}, episodes) == ""


def test_diagnostic_rows_run_end_to_end_in_the_simulator(tmp_path, one_torch_thread):
    """CoverAgents builds the oracle, rephrase_<k> and base+consistency rows and they run in lockstep over the
    MuJoCo suite (the oracle through the harness's privileged hook); rephrase_2 keeps rephrase 2 at every
    decision; base+consistency runs without a verifier."""
    pytest.importorskip("mujoco")
    import torch

    from cover.data.windows import ActionStats
    from cover.eval.agents import CoverAgents, row_spec
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.verifier import Verifier, VerifierConfig

    assert row_spec("oracle") == ("base", "oracle", -1) and row_spec("rephrase_3") == ("base", "random_rephrase", 3)
    with pytest.raises(ValueError, match="rephrase_<k>"):
        row_spec("rephrase_x")
    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=7)
    stats = ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32))
    FlowPolicy(cfg, stats, ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32))).save_pretrained(tmp_path / "p")
    Verifier(VerifierConfig.preset("debug")).save_pretrained(tmp_path / "v")  # warm() fills its text cache
    ins = "put carrot on plate"
    agents = CoverAgents({"base": str(tmp_path / "p"), "inst_aug": str(tmp_path / "p")}, str(tmp_path / "v"),
                         num_rephrases=3, num_samples=2,
                         fixed_rephrases={ins: ["place the carrot on the plate", "move the carrot onto the dish"]})
    with pytest.raises(ValueError, match="K = 3"):
        agents.build("rephrase_3", "carrot_on_plate", ins, 0)
    samples, margin = (agents.build(r, "carrot_on_plate", ins, 0).config for r in ("base+cover_samples", "base+cover_margin"))
    assert (samples.mode, samples.num_rephrases, samples.num_samples, samples.rephrase_margin) == ("cover", 1, 2, 0.0)
    assert (margin.mode, margin.num_rephrases, margin.rephrase_margin) == ("cover", 3, 1.645)
    template = agents.build("base+template", "carrot_on_plate", ins, 0)
    assert (template.config.mode, template.config.num_rephrases, template.config.rephrase_index) == (
        "random_rephrase", 2, 1)
    assert template._source.rephrase_set("place the orange carrot onto the plate", 2)[1] == "put carrot on plate"
    readings = agents.build("base+cover_template", "carrot_on_plate", ins, 0)
    assert readings.config.mode == "cover" and readings._source.rephrase_set(ins, 3) == [ins, ins]  # no other reading
    consistency = agents.build("base+consistency", "carrot_on_plate", ins, 0)
    assert consistency.verifier is None and consistency.config.mode == "consistency"
    rows = ("oracle", "rephrase_2", "base+consistency")
    closed = ClosedLoopConfig(rows=rows, tasks=("carrot_on_plate",), episodes=2, seeds=(0,),
                              workers=0, videos_per_cell=0, max_chunks=2)
    results = run_closed_loop(closed, agents, {"carrot_on_plate": [ins]}, tmp_path / "out")
    assert set(results["rows"]) == set(rows)
    episodes = load_episodes(tmp_path / "out/episodes.jsonl")
    assert {e.row for e in episodes} == set(rows) and all(e.decisions == 2 for e in episodes)
    # the verifier-free row chooses among cover's phrasings, by scores of its own (negative mean RMSEs)
    assert all(set(e.rephrases) <= {0, 1, 2} and max(e.scores) < 0 for e in episodes if e.row == "base+consistency")
    assert all(e.rephrases == [2, 2] for e in episodes if e.row == "rephrase_2")
    assert all(len(e.rephrases) == 2 and set(e.rephrases) <= {0, 1, 2} for e in episodes if e.row == "oracle")


def test_warm_caches_every_rephrase_the_rows_boot_so_booting_computes_no_text(tmp_path, one_torch_thread):
    """After `CoverAgents.warm`, booting any row computes no text feature: the offline rephraser's set of an
    instruction without paper rephrases, the template readings and the paper set are all in both caches already
    (were they computed at boot instead, their features would depend on which cell a worker ran first)."""
    import torch

    from cover.data.windows import ActionStats
    from cover.eval.agents import ROW_SPECS, CoverAgents, _load_policy, _load_verifier
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.verifier import Verifier, VerifierConfig

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=7)
    stats = ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32))
    FlowPolicy(cfg, stats, ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32))).save_pretrained(tmp_path / "p")
    Verifier(VerifierConfig.preset("debug")).save_pretrained(tmp_path / "v")
    paper, untuned = "put carrot on plate", "the fuzzy yellow ball goes in the basket"
    agents = CoverAgents({"base": str(tmp_path / "p"), "inst_aug": str(tmp_path / "p")}, str(tmp_path / "v"),
                         num_rephrases=4, num_samples=2,
                         fixed_rephrases={paper: ["place the carrot on the plate", "move the carrot onto the dish"]})
    agents.warm([paper, untuned])
    policy_cache, verifier_cache = _load_policy(str(tmp_path / "p")).text._cache, _load_verifier(str(tmp_path / "v")).text_cache
    warmed = (len(policy_cache), len(verifier_cache))
    booted = set()
    for row in ROW_SPECS:
        for ins in (paper, untuned):
            agent = agents.build(row, "tennis_ball_in_basket", ins, 0)
            agent._boot(ins, None)
            booted.update(agent.rephrases)
    assert {paper, untuned, "place the carrot on the plate"} <= booted and len(booted) > 8  # offline sets, templates
    assert all(t in policy_cache and t in verifier_cache for t in booted)
    assert (len(policy_cache), len(verifier_cache)) == warmed, "a boot computed text features warm() had not"


def test_flow_steps_replace_the_policys_sampling_steps_and_only_them(tmp_path):
    """CoverAgents(flow_steps=n) samples with n Euler steps: the same chunk as the checkpoint's own policy
    integrated with n steps by hand, another than with its own steps; the cached default policy is untouched."""
    import torch

    from cover.data.windows import ActionStats
    from cover.eval.agents import CoverAgents
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=7)
    stats = ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32))
    policy = FlowPolicy(cfg, stats, ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32)))
    with torch.no_grad():  # a velocity field that varies along the path (fresh output layers are zero)
        for param in policy.net.parameters():
            param.add_(0.2 * torch.randn_like(param))
    policy.save_pretrained(tmp_path / "p")
    folders = {"base": str(tmp_path / "p"), "inst_aug": str(tmp_path / "p")}
    fast = CoverAgents(folders, "", flow_steps=2).build("base", "carrot_on_plate", "put carrot on plate").policy
    own = CoverAgents(folders, "").build("base", "carrot_on_plate", "put carrot on plate").policy
    assert fast.config.num_steps == 2 and own.config.num_steps == cfg.num_steps != 2
    image = torch.zeros(1, cfg.image_size, cfg.image_size, 3, dtype=torch.uint8)
    state, noise = torch.zeros(1, 7), torch.randn(1, cfg.chunk_size, 7)
    by_hand = FlowPolicy.from_pretrained(tmp_path / "p")
    by_hand.config = by_hand.config.replace(num_steps=2)
    got = fast.sample_chunks(image, state, ["put carrot on plate"], noise=noise)
    torch.testing.assert_close(got, by_hand.sample_chunks(image, state, ["put carrot on plate"], noise=noise))
    assert not torch.allclose(got, own.sample_chunks(image, state, ["put carrot on plate"], noise=noise))
    with pytest.raises(ValueError, match="flow_steps must be >= 0"):
        CoverAgents(folders, "", flow_steps=-1)


def test_bf16_sampling_stays_near_fp32_and_leaves_the_default_policy_alone(tmp_path):
    """CoverAgents(bf16=True) samples under bf16 autocast: chunks within bf16 rounding of fp32's under the same
    noise, yet not bit-identical (the autocast really ran); the cached fp32 policy keeps sampling in fp32."""
    import torch

    from cover.data.windows import ActionStats
    from cover.eval.agents import CoverAgents
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=7)
    stats = ActionStats(np.zeros(7, np.float32), np.full(7, 0.02, np.float32))
    policy = FlowPolicy(cfg, stats, ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32)))
    with torch.no_grad():
        for param in policy.net.parameters():
            param.add_(0.2 * torch.randn_like(param))
    policy.save_pretrained(tmp_path / "p")
    folders = {"base": str(tmp_path / "p"), "inst_aug": str(tmp_path / "p")}
    half = CoverAgents(folders, "", bf16=True).build("base", "carrot_on_plate", "put carrot on plate").policy
    full = CoverAgents(folders, "").build("base", "carrot_on_plate", "put carrot on plate").policy
    assert half.sampling_bf16 and not full.sampling_bf16 and half is not full
    image = torch.randint(0, 255, (4, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
    state, noise = torch.randn(4, 7), torch.randn(4, cfg.chunk_size, 7)
    reference = FlowPolicy.from_pretrained(tmp_path / "p").sample_chunks(image, state, ["put carrot"] * 4, noise=noise)
    got = half.sample_chunks(image, state, ["put carrot"] * 4, noise=noise)
    assert got.dtype == torch.float32 and not torch.equal(got, reference)
    drift = float(((got - reference) / 0.02).pow(2).mean().sqrt())  # normalised units
    scale = float((reference / 0.02).pow(2).mean().sqrt())
    assert drift < 0.05 * scale, (drift, scale)
    torch.testing.assert_close(full.sample_chunks(image, state, ["put carrot"] * 4, noise=noise), reference)


def test_closed_loop_cli_defaults_to_the_tasks_the_demo_ran(tmp_path):
    """A SIMPLER demo's folder runs its simpler/... tasks unless --tasks says otherwise; a folder whose config
    names none runs the embedded seven."""
    import json

    from cover.eval.cli import demo_tasks
    from cover.eval.report import ID_TASKS, OOD_TASKS

    (tmp_path / "simpler").mkdir()
    (tmp_path / "simpler" / "demo_config.json").write_text(
        json.dumps({"closed_loop": {"tasks": ["simpler/carrot_on_plate", "simpler/eggplant_on_plate"]}}))
    assert demo_tasks(tmp_path / "simpler") == ("simpler/carrot_on_plate", "simpler/eggplant_on_plate")
    assert demo_tasks(tmp_path / "nothing") == ID_TASKS + OOD_TASKS


def test_closed_loop_cli_finds_the_simpler_assets_the_demo_ran_with(tmp_path):
    """--simpler-assets, else $MS_ASSET_DIR, else the demo's own root: `cover eval closed-loop --artifacts DIR`
    on a SIMPLER demo needs no environment variable."""
    import json

    from cover.eval.cli import simpler_asset_root

    (tmp_path / "demo_config.json").write_text(json.dumps({"simpler_assets": "/data/demo_root"}))
    assert simpler_asset_root("", tmp_path, {}) == "/data/demo_root"
    assert simpler_asset_root("", tmp_path, {"MS_ASSET_DIR": "/data/env_root"}) == "/data/env_root"
    assert simpler_asset_root("/data/flag", tmp_path, {"MS_ASSET_DIR": "/data/env_root"}) == "/data/flag"
    assert simpler_asset_root("", tmp_path / "no_demo", {}) is None


@pytest.mark.parametrize(
    "success, target, closes, grasps, expected",
    [
        (True, "carrot", [], [], "success"),
        (True, None, [], [], None),  # a success is an ending only where the env names the target
        (False, None, ["carrot"], ["carrot"], None),  # the env does not say what the target is
        (False, "carrot", ["carrot", "zucchini"], ["carrot", "zucchini"], "target_not_placed"),
        (False, "carrot", ["zucchini", "carrot"], ["zucchini", "carrot"], "wrong_object_grasped"),
        (False, "carrot", ["zucchini", "carrot"], ["carrot"], "target_not_placed"),  # the first grasp decides
        (False, "carrot", ["carrot", "zucchini"], [], "target_missed"),
        (False, "carrot", ["zucchini", "carrot"], [], "closed_near_other"),  # with no grasp, the first close
        (False, "carrot", [], [], "never_closed"),
    ],
)
def test_episode_ending_by_hand(success, target, closes, grasps, expected):
    from cover.eval.closed_loop import episode_ending

    assert episode_ending(success, target, closes, grasps) == expected


def test_a_rollout_counts_each_new_grasp_once():
    from cover.eval.closed_loop import Rollout

    r = Rollout()
    for info in [{"target": "carrot", "grasped": None, "closed_near": None},
                 {"target": "carrot", "grasped": "zucchini", "closed_near": "zucchini"},
                 {"target": "carrot", "grasped": "zucchini", "closed_near": None},
                 {"target": "carrot", "grasped": None, "closed_near": None},
                 {"target": "carrot", "grasped": "carrot", "closed_near": "carrot"},
                 {"target": "carrot", "grasped": "carrot", "closed_near": None}]:
        r.observe(info)
    assert r.grasps == ["zucchini", "carrot"] and r.closes == ["zucchini", "carrot"]
    assert r.ending == "wrong_object_grasped"
    plain = Rollout()
    plain.observe({"success": False})  # an env that reports none of it (SIMPLER, a user's)
    assert plain.ending is None


class _ScriptAgent:
    """Test-only agent with a handle on its env: the scripted expert toward `task` (a TaskSpec), or a fixed
    action every step."""

    def __init__(self, env, task=None, action=None):
        self.env, self.task, self.action = env, task, action

    def infer(self, obs):
        from cover.sim.expert import imagine_chunk

        if self.task is not None:
            return {"actions": imagine_chunk(self.env.unwrapped, self.task, 4)}
        return {"actions": np.tile(self.action, (4, 1))}

    def reset(self):
        pass

    @property
    def metadata(self):
        return {}


def test_episode_endings_in_the_simulator_and_their_shares(tmp_path):
    """The expert succeeds; the expert for the distractor grasps the wrong object; closing at home is judged by
    the object nearest the gripper there (computed here from the grasp points); holding open never closes. The
    row's "success" share equals its success average."""
    import math

    from cover.eval.closed_loop import EpisodeResult, aggregate, run_episodes
    from cover.sim.env import EnvConfig, TabletopEnv
    from cover.sim.tasks import TaskSpec, get_task

    task = get_task("redbull_on_plate")
    distractor = TaskSpec("coke_on_plate", "coke_can", "plate", "on")
    envs = [TabletopEnv("redbull_on_plate", config=EnvConfig(render_observations=False)) for _ in range(4)]
    close, hold = np.array([0, 0, 0, 0, 0, 0, 0.0], np.float32), np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32)
    agents = [_ScriptAgent(envs[0], task), _ScriptAgent(envs[1], distractor), _ScriptAgent(envs[2], action=close),
              _ScriptAgent(envs[3], action=hold)]
    try:
        envs[2].reset(seed=5)
        nearest = min(("redbull_can", "coke_can"), key=lambda n: math.hypot(
            *(envs[2].scene.grasp_point(n)[:2] - envs[2].ee_pos[:2])))
        out = run_episodes(agents, envs, "put the red bull on the plate", [5, 5, 5, 5], max_chunks=40)
    finally:
        for e in envs:
            e.close()
    expected_close = "target_missed" if nearest == "redbull_can" else "closed_near_other"
    assert [r.ending for r in out] == ["success", "wrong_object_grasped", expected_close, "never_closed"]
    assert out[1].grasps == ["coke_can"] and not out[1].success
    results = [EpisodeResult("base", "redbull_on_plate", "i", 0, e, r.success, r.steps, r.decisions, 0.0,
                             ending=r.ending) for e, r in enumerate(out)]
    cfg = ClosedLoopConfig(rows=("base",), tasks=("redbull_on_plate",), episodes=4, seeds=(0,),
                           bootstrap_resamples=100)
    row = aggregate(results, cfg)["rows"]["base"]
    shares = row["endings"]["ood"]
    assert shares["success"] == pytest.approx(row["ood_avg"]) == 25.0
    assert shares["wrong_object_grasped"] == shares["never_closed"] == 25.0 and sum(shares.values()) == 100.0
    assert "id" not in row["endings"]


def test_endings_table_sums_the_wrong_object_and_the_fumbled_endings_by_hand():
    from cover.eval.report import endings_markdown

    shares = {"success": 30.0, "wrong_object_grasped": 5.0, "closed_near_other": 15.0, "target_missed": 40.0,
              "target_not_placed": 2.5, "never_closed": 7.5}
    table = endings_markdown({"rows": {"base": {"endings": {"ood": shares}}, "base+cover": {}}})
    lines = table.splitlines()
    assert len(lines) == 3 and "wrong object (sum)" in lines[0] and "right object, fumbled (sum)" in lines[0]
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert cells[1] == "OOD" and cells[2:] == ["30.0", "5.0", "15.0", "40.0", "2.5", "7.5", "20.0", "42.5"]
    assert endings_markdown({"rows": {"base": {}}}) == ""


def test_paired_differences_of_ending_shares_by_hand():
    """Row A goes for the wrong object on 2 of 4 layouts where B did on 3; A fumbles 1 where B fumbled 0. The
    paired estimates are the hand-computed share differences; rows without endings get none."""
    from cover.eval.closed_loop import EpisodeResult, compare_rows
    from cover.eval.report import ending_comparisons_markdown

    ends = {"a": ["success", "closed_near_other", "wrong_object_grasped", "target_missed"],
            "b": ["closed_near_other", "closed_near_other", "wrong_object_grasped", "success"]}
    eps = [EpisodeResult(row, "tennis_in_basket", "i", 0, e, x == "success", 1, 1, 0.0, ending=x)
           for row, xs in ends.items() for e, x in enumerate(xs)]
    eps += [EpisodeResult("c", "tennis_in_basket", "i", 0, e, False, 1, 1, 0.0) for e in range(4)]
    cfg = ClosedLoopConfig(rows=("a", "b", "c"), tasks=("tennis_in_basket",), episodes=4, seeds=(0,),
                           comparisons=(("a", "b"), ("a", "c")), compare_to_base=False, bootstrap_resamples=200)
    out = compare_rows(eps, cfg)
    assert out["a - b"]["ood"]["estimate"] == pytest.approx(0.0)  # one success each
    assert out["a - b"]["endings"]["wrong_object"]["ood"]["estimate"] == pytest.approx(100.0 * (2 - 3) / 4)
    assert out["a - b"]["endings"]["fumbled"]["ood"]["estimate"] == pytest.approx(100.0 * (1 - 0) / 4)
    assert "id" not in out["a - b"]["endings"]["fumbled"] and "endings" not in out["a - c"]
    table = ending_comparisons_markdown({"comparisons": out})
    assert "| a − b | wrong object | OOD | -25.0 |" in table and "right object, fumbled" in table


def _episode(row, task, seed, episode, success, ending=None, instruction="do it"):
    from cover.eval.closed_loop import EpisodeResult

    return EpisodeResult(row=row, task=task, instruction=instruction, seed=seed, episode=episode, success=success,
                         steps=1, decisions=1, decision_time_s=0.0, ending=ending)


def test_pair_runs_pairs_two_runs_over_their_shared_layouts(tmp_path, capsys):
    """Hand case: run A's row beats run B's row by 2 of 4 ID layouts and loses 1 of 2 OOD layouts; one layout
    only A ran is left unpaired; other rows of either run are ignored."""
    from cover.eval.cli import pair
    from cover.eval.closed_loop import pair_runs

    id_task, ood_task = ID_TASKS[0], OOD_TASKS[0]
    a = [_episode("base+cover", id_task, 0, e, s, "success" if s else "target_missed")
         for e, s in enumerate([True, True, True, False, True])]  # episode 4: B never ran it
    a += [_episode("base+cover", ood_task, 0, e, s, "success" if s else "wrong_object_grasped")
          for e, s in enumerate([False, True])]
    a += [_episode("base", id_task, 0, e, False) for e in range(4)]  # another row of run A: not paired
    b = [_episode("base", id_task, 0, e, s, "success" if s else "target_missed")
         for e, s in enumerate([True, False, False, False])]
    b += [_episode("base", ood_task, 0, e, True, "success") for e in range(2)]
    out = pair_runs(a, "base+cover", b, "base", resamples=200)
    assert out["shared"] == {id_task: 4, ood_task: 2} and out["unpaired"] == {"A": 1, "B": 0}
    diff = out["comparisons"]["A - B"]
    assert diff["id"]["estimate"] == pytest.approx(100 * (3 / 4 - 1 / 4))  # episode 4 left out
    assert diff["ood"]["estimate"] == pytest.approx(100 * (1 / 2 - 1))
    assert diff["endings"]["wrong_object"]["ood"]["estimate"] == pytest.approx(50.0)  # one wrong_object_grasped vs none
    with pytest.raises(ValueError, match="no episode of row 'oracle'.*'base', 'base\\+cover'"):
        pair_runs(a, "oracle", b, "base")
    other = [_episode("base", id_task, 0, e, True, instruction="something else") for e in range(4)]
    with pytest.raises(ValueError, match="share no layout"):
        pair_runs(a, "base+cover", other, "base")

    # the CLI reads two closed-loop folders and prints the table
    import dataclasses

    for name, eps in (("a", a), ("b", b)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "episodes.jsonl").write_text("".join(json.dumps(dataclasses.asdict(e)) + "\n" for e in eps))
    pair(["--a", str(tmp_path / "a"), "--b", str(tmp_path / "b"), "--out", str(tmp_path / "pair.json")])
    printed = capsys.readouterr().out
    assert "A base+cover − B base" in printed and "+50.0" in printed and "unpaired: A 1, B 0" in printed
    assert json.loads((tmp_path / "pair.json").read_text())["shared"] == {id_task: 4, ood_task: 2}
    with pytest.raises(SystemExit, match="no episodes.jsonl"):
        pair(["--a", str(tmp_path), "--b", str(tmp_path / "b")])


class _SeeingAgent(_ScriptAgent):
    """The scripted expert that also keeps every image it is handed."""

    def __init__(self, env, task):
        super().__init__(env, task)
        self.seen: list[np.ndarray] = []

    def infer(self, obs):
        self.seen.append(np.array(obs["observation/image"]))
        return super().infer(obs)


def test_inside_a_chunk_the_camera_is_off_and_the_rollout_and_decisions_are_unchanged(tabletop_renders):
    """The harness renders one frame per chunk (the one the next decision reads) instead of one per step. An env
    it cannot switch renders every step; both give the same steps, success and the same images at every
    decision; the env's camera is back on afterwards; a recorded episode keeps every frame."""
    from cover.eval.closed_loop import EveryFrame, image_switch, run_episodes
    from cover.sim.env import TabletopEnv
    from cover.sim.tasks import get_task

    renders = tabletop_renders
    task = get_task("carrot_on_plate")
    runs = {}
    for name in ("switched", "plain", "recorded"):
        env = TabletopEnv("carrot_on_plate", image_size=32)
        agent = _SeeingAgent(env, task)
        renders["n"] = 0
        try:
            target = EveryFrame(env) if name == "plain" else env
            (r,) = run_episodes([agent], [target], task.instruction, [3], max_chunks=6,
                                keep_frames=[name == "recorded"])
            assert env.observe_images and image_switch(env) is env
        finally:
            env.close()
        runs[name] = (r, agent.seen, renders["n"])
    (a, seen_a, n_a), (b, seen_b, n_b), (c, _, n_c) = runs["switched"], runs["plain"], runs["recorded"]
    assert (a.success, a.steps, a.decisions) == (b.success, b.steps, b.decisions) == (c.success, c.steps, c.decisions)
    assert a.success and a.decisions == 5 and a.steps == 18  # the expert succeeds on the 5th chunk's 2nd step
    assert len(seen_a) == len(seen_b) == 5 and all(np.array_equal(x, y) for x, y in zip(seen_a, seen_b))
    assert all(x.std() > 5 for x in seen_a)  # every decision saw a rendered frame
    assert n_b == n_c == 1 + 18  # reset + every step
    assert n_a == 1 + 4  # reset + the last step of each of the 4 chunks a decision followed
    assert len(c.frames) == 19 and all(f.std() > 5 for f in c.frames)
