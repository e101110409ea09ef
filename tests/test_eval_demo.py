"""The demo end to end (smoke preset: every stage runs and the report's closed-loop table is complete) and the quick
preset's bit-for-bit reproducibility."""

import dataclasses
import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere in this process
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from cover.eval.report import ID_TASKS, OOD_TASKS, ROW_LABELS, ROWS  # noqa: E402

pytest.importorskip("mujoco")


def test_demo_smoke_end_to_end(tmp_path, capsys, caplog):
    from cover.eval.demo import main

    out = tmp_path / "demo"
    main(["--preset", "smoke", "--out", str(out)])
    printed = capsys.readouterr().out
    assert "report:" in printed and "total wall time" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    for stage in ("data", "policies", "verifier", "offline", "scaling", "closed_loop", "compute", "report"):
        assert stage in manifest, f"stage {stage} missing from the manifest"
    report = (out / "report.md").read_text()
    import torch

    env = manifest["environment"]  # what a second same-seed run must match to repeat these numbers bit for bit
    assert env["packages"]["torch"] == torch.__version__ and env["cpu_count"] == os.cpu_count()
    assert f"torch kernels {env['torch_cpu_capability']}" in report.split("## Run")[1].split("##")[0]
    table = report.split("## Closed loop")[1].split("##")[0]
    for row in ROWS:
        assert ROW_LABELS[row] in table
    for task in ID_TASKS + OOD_TASKS:
        assert task in table
    results = json.loads((out / "closed_loop" / "results.json").read_text())
    assert set(results["rows"]) == set(ROWS)
    for r in results["rows"].values():
        assert set(r["tasks"]) == set(ID_TASKS + OOD_TASKS)
        assert 0.0 <= r["id_avg"] <= 100.0 and 0.0 <= r["ood_avg"] <= 100.0
    assert list((out / "closed_loop" / "videos").glob("*.mp4")), "no rollout videos were saved"
    for name in ("scaling/scaling.png", "offline/offline.json", "compute/compute.json", "data/config.json"):
        assert (out / name).is_file(), name
    offline = json.loads((out / "offline" / "offline.json").read_text())
    assert 0.0 <= offline["top1_retrieval"] <= 1.0 and offline["pool_size"] == 16
    visited = offline["visited"]  # one base rollout per red-team task, at most 2 decisions each
    assert 7 <= visited["decisions"] <= 14 and (out / "offline" / "visited.npz").is_file()
    assert set(visited) >= {"executed", "none"} and "G, Alg. 2" in report.split("## Offline verifier metrics")[1]
    assert -10 < visited["executed"]["normalised"]["gap_closure"] < 10 and "normalised units" in report
    # the verifier also trained at the base policy's own states on the training mix: 2 rollouts of <= 2 decisions
    trained_at = manifest["verifier"]["visited"]
    assert trained_at["rollouts"] == 2 and 2 <= trained_at["decisions"] <= 4
    assert 0 < trained_at["windows"] <= trained_at["decisions"] and (out / "verifier" / "train_visited.npz").is_file()
    assert f"{trained_at['windows']} windows at the base policy's own states" in report
    # the verifier's extra expert demos: only windows of the policy data's templates, all of them trained on
    from cover.data.windows import WindowDataset
    from cover.eval.demo_config import SMOKE

    extra = manifest["data"]["verifier_extra"]
    assert extra["generated_episodes"] == SMOKE.verifier_extra_episodes
    assert 0 < extra["windows"] < extra["generated_windows"], extra
    kept = WindowDataset.load(extra["file"])
    policy_templates = set(WindowDataset.load(manifest["data"]["train"]).tasks)
    assert len(kept) == extra["windows"] and {kept.instruction(i) for i in range(len(kept))} <= policy_templates
    v = manifest["verifier"]
    # and the DAgger windows of the expert demos' templates (counted here from the saved DAgger data)
    dagger_data = WindowDataset.load(manifest["dagger"]["file"])
    of_templates = sum(dagger_data.instruction(i) in policy_templates for i in range(len(dagger_data)))
    assert v["dagger_windows"] == of_templates > 0, (v["dagger_windows"], of_templates)
    assert v["train_windows"] + v["val_windows"] == (
        manifest["data"]["train_windows"] + extra["windows"] + trained_at["windows"] + of_templates
    ), (v, extra, trained_at)
    assert f"{of_templates} of the policies' DAgger windows" in report
    assert f"{extra['windows']} windows of {extra['episodes']} more expert episodes" in report
    compute = json.loads((out / "compute" / "compute.json").read_text())
    assert compute[0]["relative"] == pytest.approx(1.0) and all(c["total_flops"] > 0 for c in compute)
    # DAgger: two rounds of 3 driven episodes, one window per frame each recorded; round 1's driver trained on
    # the expert windows plus round 0's; both policies on the expert windows plus every round's
    dagger = manifest["dagger"]
    rounds = dagger["rounds"]
    assert [r["episodes"] for r in rounds] == [SMOKE.policy_dagger_episodes] * 2
    for r in rounds:
        info = json.loads((Path(r["root"]) / "meta" / "info.json").read_text())
        assert info["total_episodes"] == r["episodes"] and r["windows"] == info["total_frames"] > 0, (r, info)
        assert (Path(r["driver"]) / "model.safetensors").is_file()
    n_train = manifest["data"]["train_windows"]
    assert [r["trained_on_windows"] for r in rounds] == [n_train, n_train + rounds[0]["windows"]]
    assert dagger["windows"] == rounds[0]["windows"] + rounds[1]["windows"] == len(WindowDataset.load(dagger["file"]))
    assert dagger["policy_data"] == [manifest["data"]["train"], dagger["file"]]  # joined in memory, not copied
    assert not (out / "data" / "policy_train.npz").exists()
    for name in ("base", "inst_aug"):
        t = manifest["policies"][name]["training"]
        assert n_train < t["train_windows"] + t["val_windows"] <= n_train + dagger["windows"], (name, t)
    assert [c["name"].split(",")[0] for c in compute].count("DAgger driver policy") == 2
    assert f"plus {dagger['windows']} DAgger windows" in report
    scaling = json.loads((out / "scaling" / "scaling.json").read_text())
    assert set(scaling["fits_k"]) == {"repeated", "gaussian", "rephrase", "hybrid"}

    # `cover eval closed-loop --instructions FILE` on the demo's checkpoints, CoVer with offline rephrases
    from cover.eval.cli import closed_loop

    ins = tmp_path / "ins.json"
    ins.write_text(json.dumps({"carrot_on_plate": ["place the orange vegetable onto the dish"]}))
    cl_out = tmp_path / "cl"
    closed_loop([
        "--artifacts", str(out), "--out", str(cl_out), "--instructions", str(ins), "--rows", "base", "base+cover",
        "--tasks", "carrot_on_plate", "--episodes", "1", "--seeds", "0", "--max-chunks", "2", "--workers", "0",
        "--num-rephrases", "3", "--num-samples", "2", "--videos-per-cell", "0",
    ])
    res = json.loads((cl_out / "results.json").read_text())
    assert set(res["rows"]) == {"base", "base+cover"} and "carrot_on_plate" in res["rows"]["base+cover"]["tasks"]
    printed = capsys.readouterr().out
    assert "base+cover" in printed and list(res["comparisons"]) == ["base+cover - base"]
    assert "paired differences" in printed and "base + CoVer − base (π0)" in printed

    # --verifier deploys another verifier on the same checkpoints and layouts: perturbed weights, other scores
    import torch

    from cover.ensemble import load_verifier
    from cover.eval.closed_loop import load_episodes

    other = load_verifier(out / "verifier" / "verifier")
    with torch.no_grad():
        for param in other.parameters():
            param.add_(0.05 * torch.randn_like(param))
    other.save_pretrained(tmp_path / "other_verifier")
    cl_args = [
        "--artifacts", str(out), "--instructions", str(ins), "--rows", "base+cover", "--tasks", "carrot_on_plate",
        "--episodes", "1", "--seeds", "0", "--max-chunks", "2", "--workers", "0", "--num-rephrases", "3",
        "--num-samples", "2", "--videos-per-cell", "0",
    ]
    closed_loop([*cl_args, "--out", str(tmp_path / "cl_other"), "--verifier", str(tmp_path / "other_verifier")])
    before = next(e for e in load_episodes(cl_out / "episodes.jsonl") if e.row == "base+cover").scores
    after = load_episodes(tmp_path / "cl_other" / "episodes.jsonl")[0].scores
    assert before and after and before != after, (before, after)
    with pytest.raises(SystemExit, match="not a verifier folder"):
        closed_loop([*cl_args, "--out", str(tmp_path / "cl_bad"), "--verifier", str(tmp_path)])
    # --policy deploys another base policy (here the instruction-augmented one): other candidates, other scores
    closed_loop([*cl_args, "--out", str(tmp_path / "cl_policy"), "--policy", str(out / "policies" / "inst_aug")])
    swapped = load_episodes(tmp_path / "cl_policy" / "episodes.jsonl")[0].scores
    assert swapped and swapped != before, (before, swapped)
    with pytest.raises(SystemExit, match="not a policy folder"):
        closed_loop([*cl_args, "--out", str(tmp_path / "cl_bad"), "--policy", str(tmp_path)])

    assert "## Base policies" in report and "| base |" in report.split("## Base policies")[1]

    # `cover eval scaling --heldout DIR` draws its tuples from another dataset of unseen episodes
    from cover.eval.cli import scaling, sweeps

    scaling([
        "--artifacts", str(out), "--out", str(tmp_path / "sc"), "--heldout", str(out / "data" / "lerobot_heldout"),
        "--num-tuples", "5", "--ks", "1", "2",
    ])
    sc = json.loads((tmp_path / "sc" / "scaling.json").read_text())
    assert sc["ks"] == [1, 2] and sc["num_tuples"] == 5, {k: sc[k] for k in ("ks", "num_tuples")}

    # `cover eval sweeps` with per-axis overrides runs only what was asked
    sweeps([
        "--artifacts", str(out), "--out", str(tmp_path / "sw"), "--axes", "ensemble_size", "--ensemble-sizes", "1",
        "2", "--base-steps", "3",
    ])
    sw = json.loads((tmp_path / "sw" / "sweeps.json").read_text())
    assert list(sw) == ["ensemble_size"] and [n for n, _ in sw["ensemble_size"]] == [1, 2]
    with pytest.raises(SystemExit, match="quick or full"):
        sweeps(["--artifacts", str(out), "--preset", "huge"])

    # the verifier sweeps run on the demo's data and land in the regenerated report
    from cover.eval.stages.sweeps import sweeps_from_manifest
    from cover.eval.sweeps import SweepConfig

    tiny = SweepConfig(
        multiplicities=(2,), model_sizes=("tiny",), batch_sizes=(8,), epochs=(1,), ensemble_sizes=(1, 2),
        base_steps=3, base_batch_size=8,
    )
    sweeps = sweeps_from_manifest(manifest, tiny, out / "sweeps")
    assert [n for n, _ in sweeps["ensemble_size"]] == [1, 2]
    assert all(0.0 <= acc <= 1.0 for vals in sweeps.values() for _, acc in vals)
    # resuming where the finished stages ran with another torch: the warning names the package and both versions
    on_disk = json.loads((out / "manifest.json").read_text())
    on_disk["environment"]["packages"]["torch"] = "0.0.0"
    (out / "manifest.json").write_text(json.dumps(on_disk))
    with caplog.at_level("WARNING", logger="cover.eval.pipeline"):
        main(["--preset", "smoke", "--out", str(out), "--resume"])
    assert f"torch: 0.0.0 -> {torch.__version__}" in caplog.text
    assert json.loads((out / "manifest.json").read_text())["environment"]["packages"]["torch"] == torch.__version__
    assert "Verifier scaling sweeps" in (out / "report.md").read_text()

    # the full preset's recipe (mirrored pairs, no visited windows) through the demo's verifier stage
    import dataclasses

    from cover.eval.demo_config import FULL
    from cover.eval.manifest import load_manifest, state_from_manifest
    from cover.eval.progress import Hooks
    from cover.eval.stages import verifier as verifier_stage

    state = state_from_manifest(load_manifest(out), out)
    assert len(state.verifier_extra) == extra["windows"]
    assert len(state.dagger) == manifest["dagger"]["windows"]  # a resumed run reloads the policies' DAgger data
    # the full preset's verifier recipe through the stage: mirrored pairs and the grounding loss
    mirrored = dataclasses.replace(SMOKE, out=str(out), negatives=FULL.negatives, verifier_visited=None,
                                   verifier_grounding=FULL.verifier_grounding)
    verifier_stage.run(mirrored, state, Hooks())
    v = state.manifest["verifier"]
    assert v["negatives"]["mirror"] == FULL.negatives.mirror > 0
    assert v["grounding"] == FULL.verifier_grounding > 0
    assert 0 < v["training"]["mirror_windows"] <= v["train_windows"]
    assert v["train_windows"] + v["val_windows"] == (
        manifest["data"]["train_windows"] + extra["windows"] + manifest["verifier"]["dagger_windows"])
    assert v["dagger_windows"] == manifest["verifier"]["dagger_windows"] > 0
    with pytest.raises(ValueError, match="verifier_visited to None"):
        dataclasses.replace(mirrored, verifier_visited=SMOKE.verifier_visited)
    with pytest.raises(ValueError, match="verifier_visited to None or verifier_grounding to 0"):
        dataclasses.replace(mirrored, negatives=SMOKE.negatives, verifier_visited=SMOKE.verifier_visited)
    # its training compute counts every row a step trained on: the batch's pairs and its mirrored pairs
    from cover.eval.stages.compute import compute_costs

    cost = next(c for c in compute_costs(state) if c["name"] == "CoVer verifier")
    batch = SMOKE.verifier_batch_size
    assert cost["samples_seen"] == SMOKE.verifier_steps * (batch + round(FULL.negatives.mirror * batch)) * SMOKE.ensemble


def _weights(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("model.safetensors"))}


def test_quick_preset_twice_with_the_same_seed_is_bit_identical(tmp_path):
    """`make demo-quick` (about 2 min here) twice with the same seed and thread count, both at once, so each run
    shares the cores with the other: identical policy, tower and verifier weights, per-episode closed-loop results,
    offline, scaling and compute JSON. Results must not depend on how busy the machine is."""
    import subprocess
    import sys

    a, b = tmp_path / "quick", tmp_path / "quick_again"
    runs = [
        subprocess.Popen([sys.executable, "-m", "cover", "demo", "--preset", "quick", "--out", str(d)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for d in (a, b)
    ]
    for run in runs:
        printed, _ = run.communicate(timeout=900)
        assert run.returncode == 0, printed[-3000:]
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["preset"] == "quick"
    _assert_same_run(a, b)

    # the tower trained beside the two policies (a third process): the weights of a run in this process alone
    from cover.backbones.tower import pretrain_tower
    from cover.data.windows import WindowDataset
    from cover.eval.demo_config import QUICK
    from cover.eval.stages.tower import tower_config
    from cover.threads import torch_threads

    assert manifest["tower"]["trained_beside"] == "policies" and manifest["tower"]["seconds"] > 0
    with torch_threads(manifest["torch_threads"]):
        pretrain_tower(WindowDataset.load(manifest["data"]["train"]), tmp_path / "alone", tower_config(QUICK))
    assert _weights(tmp_path / "alone") == _weights(a / "tower"), "the tower trained beside the policies differs"


def _assert_same_run(a, b):
    for sub in ("policies/base", "policies/inst_aug", "tower", "verifier"):
        wa, wb = _weights(a / sub), _weights(b / sub)
        assert wa and wa.keys() == wb.keys(), sub
        assert all(wa[k] == wb[k] for k in wa), f"{sub}: weights differ between two runs with the same seed"
    ra, rb = (json.loads((d / "closed_loop" / "results.json").read_text()) for d in (a, b))
    assert ra["rows"] == rb["rows"]
    # per episode everything but the measured decision time (and the video's path) must match
    ea, eb = ((d / "closed_loop" / "episodes.jsonl").read_text().splitlines() for d in (a, b))
    strip = lambda line: {k: v for k, v in json.loads(line).items() if k not in ("decision_time_s", "video")}  # noqa: E731
    assert [strip(x) for x in ea] == [strip(x) for x in eb]
    for name in ("offline/offline.json", "scaling/scaling.json", "compute/compute.json"):
        assert (a / name).read_text() == (b / name).read_text(), name


def test_demo_config_dagger_errors_name_the_problem():
    from cover.eval.demo_config import SIMPLER_SMOKE, SMOKE

    with pytest.raises(ValueError, match="policy_dagger_rounds needs data_source 'sim'"):
        dataclasses.replace(SIMPLER_SMOKE, policy_dagger_rounds=1)
    with pytest.raises(ValueError, match=r"policy_dagger_share must be in \(0, 1\], got 0.0"):
        dataclasses.replace(SMOKE, policy_dagger_share=0.0)
    with pytest.raises(ValueError, match="must be >= 0, got 1 and -1"):
        dataclasses.replace(SMOKE, policy_dagger_rounds=1, policy_dagger_episodes=-1)
    with pytest.raises(ValueError, match="verifier_dagger trains the verifier on the DAgger rounds' windows"):
        dataclasses.replace(SMOKE, policy_dagger_rounds=0)


def test_demo_config_refuses_more_policy_slots_than_samples():
    import dataclasses

    from cover.eval.demo_config import QUICK

    with pytest.raises(ValueError, match="policy_negative_samples >= that"):
        dataclasses.replace(QUICK, policy_negative_samples=4)  # the ranked recipe ranks 8 policy slots


def test_demo_config_refuses_visited_training_with_fewer_candidates_than_policy_slots():
    import dataclasses

    from cover.eval.demo_config import QUICK
    from cover.eval.visited import VisitedConfig

    with pytest.raises(ValueError, match="K·M = 4 candidates per decision"):
        dataclasses.replace(QUICK, verifier_grounding=0.0, verifier_visited=VisitedConfig(num_rephrases=2, num_samples=2))


def test_visited_rollouts_flag_turns_on_visited_training_and_slot_ranking():
    from cover.eval.demo import DemoArgs, config_from_args
    from cover.eval.demo_config import FULL, QUICK, RANKED_NEGATIVES, SMOKE

    assert FULL.verifier_visited is None and FULL.negatives.rank_true  # the preset as it ships
    on = config_from_args(DemoArgs(preset="full", visited_rollouts=800))
    assert on.verifier_visited is not None and on.verifier_visited.episodes == 800
    assert on.negatives.rank_true is False
    # the full preset's mirrored pairs need counterfactual tasks visited windows lack: the recipe measured with them
    assert FULL.negatives.mirror > 0 and on.negatives.mirror == 0
    assert on.negatives.policy == RANKED_NEGATIVES.policy and on.negatives.rank_weight == RANKED_NEGATIVES.rank_weight
    assert (on.verifier_batch_size, on.ensemble, on.verifier_extra_episodes) == (128, 2, 0)
    assert on.verifier_visited.num_rephrases == 8 and on.verifier_visited.num_samples == 5
    # a preset without mirrors keeps its recipe, only the slot ranking changes
    quick = config_from_args(DemoArgs(preset="quick", visited_rollouts=5))
    assert quick.negatives == dataclasses.replace(QUICK.negatives, rank_true=False)
    # visited windows carry no scene labels: the grounding loss goes off with them, on either preset
    assert QUICK.verifier_grounding > 0 and FULL.verifier_grounding > 0
    assert quick.verifier_grounding == 0 and on.verifier_grounding == 0
    assert quick.verifier_batch_size == QUICK.verifier_batch_size
    # the smoke preset's own sizes stay, only the count changes
    smoke = config_from_args(DemoArgs(preset="smoke", visited_rollouts=3))
    assert smoke.verifier_visited.episodes == 3 and smoke.verifier_visited.num_samples == SMOKE.verifier_visited.num_samples
    off = config_from_args(DemoArgs(preset="smoke", visited_rollouts=0))
    assert off.verifier_visited is None and off.negatives == SMOKE.negatives
    assert config_from_args(DemoArgs(preset="smoke")).verifier_visited == SMOKE.verifier_visited


def test_visited_rollouts_flag_errors_name_the_problem():
    from cover.eval.demo import DemoArgs, config_from_args

    with pytest.raises(SystemExit, match="--visited-rollouts must be >= 0"):
        config_from_args(DemoArgs(preset="full", visited_rollouts=-2))
    with pytest.raises(SystemExit, match="verifier_visited must be None"):
        config_from_args(DemoArgs(preset="simpler", visited_rollouts=10))


def test_dagger_rounds_flag_sets_the_rounds_and_names_bad_values():
    from cover.eval.demo import DemoArgs, config_from_args
    from cover.eval.demo_config import FULL, SMOKE

    assert config_from_args(DemoArgs(preset="full", dagger_rounds=2)).policy_dagger_rounds == 2
    none = config_from_args(DemoArgs(preset="smoke", dagger_rounds=0))  # and no DAgger windows for the verifier
    assert (none.policy_dagger_rounds, none.verifier_dagger) == (0, False) and SMOKE.verifier_dagger
    with pytest.raises(SystemExit, match="set policy_dagger_rounds > 0 or verifier_dagger False"):
        config_from_args(DemoArgs(preset="smoke", dagger_rounds=0, verifier_dagger=True))
    assert config_from_args(DemoArgs(preset="smoke")).policy_dagger_rounds == SMOKE.policy_dagger_rounds
    assert config_from_args(DemoArgs(preset="full")).policy_dagger_rounds == FULL.policy_dagger_rounds
    assert (FULL.policy_dagger_rounds, FULL.verifier_dagger) == (1, True)  # the preset as it ships
    expert_only = config_from_args(DemoArgs(preset="full", dagger_rounds=0))  # the earlier default recipe
    assert (expert_only.policy_dagger_rounds, expert_only.verifier_dagger) == (0, False)
    policy_only = config_from_args(DemoArgs(preset="full", no_verifier_dagger=True))
    assert (policy_only.policy_dagger_rounds, policy_only.verifier_dagger) == (1, False)
    both = config_from_args(DemoArgs(preset="full", dagger_rounds=1, verifier_dagger=True))
    assert (both.policy_dagger_rounds, both.verifier_dagger) == (1, True)
    assert not config_from_args(DemoArgs(preset="smoke", no_verifier_dagger=True)).verifier_dagger
    with pytest.raises(SystemExit, match="contradict each other"):
        config_from_args(DemoArgs(preset="full", dagger_rounds=1, verifier_dagger=True, no_verifier_dagger=True))
    with pytest.raises(SystemExit, match="--dagger-rounds must be >= 0"):
        config_from_args(DemoArgs(preset="full", dagger_rounds=-2))
    with pytest.raises(SystemExit, match="policy_dagger_rounds needs data_source 'sim'"):
        config_from_args(DemoArgs(preset="simpler", dagger_rounds=1))


def test_the_readme_dagger_command_line_parses_to_both_dagger_settings():
    import tyro

    from cover.eval.demo import DemoArgs, config_from_args

    argv = ["--preset", "full", "--dagger-rounds", "1", "--verifier-dagger"]  # as README.md writes it
    cfg = config_from_args(tyro.cli(DemoArgs, args=argv))
    assert (cfg.policy_dagger_rounds, cfg.verifier_dagger) == (1, True)
    off = config_from_args(tyro.cli(DemoArgs, args=["--preset", "smoke", "--no-verifier-dagger"]))
    assert (off.policy_dagger_rounds, off.verifier_dagger) == (2, False)


def test_grip_perturbation_reaches_the_training_demos_and_not_the_heldout_ones(tmp_path, monkeypatch):
    from cover.eval.demo_config import DemoConfig
    from cover.eval.progress import Hooks
    from cover.eval.stages.data import _sim_data

    calls = []

    class Recorded(Exception):
        pass

    def record(root, episodes, **kwargs):
        calls.append((episodes, kwargs))
        if len(calls) == 2:
            raise Recorded

    monkeypatch.setattr("cover.data.generate.generate_dataset", record)
    with pytest.raises(Recorded):
        _sim_data(DemoConfig(episodes=5, heldout_episodes=3, grip_perturbation=0.1), tmp_path, Hooks())
    (train_n, train), (held_n, held) = calls
    assert (train_n, train["split"], train["grip_perturbation"]) == (5, "train", 0.1)
    assert (held_n, held["split"], held["grip_perturbation"]) == (3, "eval", 0.0)  # the expert's clean paths
    with pytest.raises(ValueError, match="grip_perturbation must be 0"):
        DemoConfig(data_source="simpler", grip_perturbation=0.1)


def test_until_stops_after_the_named_stage_and_an_unknown_one_is_named(tmp_path, monkeypatch):
    """`cover demo --until tower` runs the stages up to and including the tower, none after it (nor the report)."""
    from cover.eval import pipeline
    from cover.eval.demo import DemoArgs, config_from_args
    from cover.eval.stages import Stage

    ran = []
    fake = tuple(Stage(n, lambda cfg, state, hooks, n=n: ran.append(n), always=n == "report")
                 for n in ("data", "policies", "tower", "verifier", "report"))
    monkeypatch.setattr(pipeline, "STAGES", fake)
    cfg = config_from_args(DemoArgs(preset="smoke", out=str(tmp_path / "a"), until="tower"))
    manifest = pipeline.run_demo(cfg)
    assert ran == ["data", "policies", "tower"]
    assert set(manifest["timings_s"]) == {"data", "policies", "tower"}
    with pytest.raises(ValueError, match=r"unknown until_stage 'towers'; stages: \['data', 'policies', 'tower'"):
        pipeline.run_demo(dataclasses.replace(cfg, until_stage="towers"))

    # resumed in a folder whose manifest names an old report: stopping before the report drops that entry
    from cover.eval.manifest import DemoState

    old = {"preset": "smoke", "data": {}, "report": "stale/report.md", "timings_s": {"data": 1.0}}
    (tmp_path / "a" / "manifest.json").write_text(json.dumps(old))
    monkeypatch.setattr(pipeline, "state_from_manifest", lambda m, out: DemoState(out=tmp_path / "a", manifest=m))
    ran.clear()
    manifest = pipeline.run_demo(dataclasses.replace(cfg, resume=True, from_stage="policies", until_stage="verifier"))
    assert ran == ["policies", "tower", "verifier"] and "report" not in manifest


def test_a_stage_beside_another_gets_its_job_there_when_both_run_in_the_same_call(tmp_path, monkeypatch):
    """`Stage.beside`: the tower's job reaches the policies stage when both run; not when the run stops before
    the tower, nor when the policies are already done (resume from the tower: it trains in its own stage)."""
    from cover.eval import pipeline
    from cover.eval.demo import DemoArgs, config_from_args
    from cover.eval.manifest import DemoState
    from cover.eval.stages import Stage

    seen, made = [], []

    def policies(cfg, state, hooks):
        seen.append(dict(state.beside))
        state.beside_done.update({name: f"ran {job}" for name, job in state.beside.items()})

    def tower(cfg, state, hooks):
        seen.append(("tower", state.beside_done.pop("tower", "trained here")))

    def job(cfg, state):
        made.append(1)
        return "tower job"

    fake = (Stage("data", lambda cfg, state, hooks: None), Stage("policies", policies),
            Stage("tower", tower, beside="policies", job=job), Stage("report", lambda cfg, state, hooks: None, always=True))
    monkeypatch.setattr(pipeline, "STAGES", fake)
    cfg = config_from_args(DemoArgs(preset="smoke", out=str(tmp_path / "a")))
    pipeline.run_demo(cfg)
    assert seen == [{"tower": "tower job"}, ("tower", "ran tower job")]

    seen.clear()
    pipeline.run_demo(dataclasses.replace(cfg, until_stage="policies"))
    assert seen == [{}]  # the tower does not run in this call: no job for it

    seen.clear()
    made.clear()
    monkeypatch.setattr(pipeline, "state_from_manifest", lambda m, out: DemoState(out=tmp_path / "a", manifest=m))
    old = {"preset": "smoke", "data": {}, "timings_s": {"data": 1.0, "policies": 2.0, "tower": 3.0}}
    (tmp_path / "a" / "manifest.json").write_text(json.dumps(old))
    pipeline.run_demo(dataclasses.replace(cfg, resume=True, from_stage="tower"))
    assert seen == [("tower", "trained here")] and not made

    # a stage that leaves its job unrun (one process, policy_workers 1): the next stage starts without it
    seen.clear()
    looked = []
    fake = (Stage("data", lambda cfg, state, hooks: None), Stage("policies", lambda cfg, state, hooks: None),
            Stage("tower", lambda cfg, state, hooks: looked.append((dict(state.beside), dict(state.beside_done))),
                  beside="policies", job=job), Stage("report", lambda cfg, state, hooks: None, always=True))
    monkeypatch.setattr(pipeline, "STAGES", fake)
    pipeline.run_demo(dataclasses.replace(cfg, out=str(tmp_path / "b")))
    assert made and looked == [({}, {})]


def test_simpler_scene_labels_flag_turns_on_the_labels_and_the_tower_on_simpler_only():
    from cover.eval.demo import DemoArgs, config_from_args
    from cover.eval.demo_config import FULL

    cfg = config_from_args(DemoArgs(preset="simpler", simpler_scene_labels=True))
    assert cfg.simpler_scene_labels and cfg.tower_preset == FULL.tower_preset and cfg.verifier_image_size == 128
    assert cfg.negatives.counterfactual == 0  # the preset's verifier recipe stays as it is
    assert not config_from_args(DemoArgs(preset="simpler")).simpler_scene_labels
    with pytest.raises(SystemExit, match="needs a simpler preset"):
        config_from_args(DemoArgs(preset="full", simpler_scene_labels=True))
