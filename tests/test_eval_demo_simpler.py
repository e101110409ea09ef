"""`cover demo --preset simpler_smoke`: the whole pipeline on SIMPLER (ManiSkill 3) scenes, end to end.

Runs the CLI in its own process: ManiSkill reads its asset root once per process, and other tests in this session
import it with theirs. The assets come from `../shared/simpler/ManiSkill2_real2sim` next to the clone (or
$COVER_SIMPLER_SOURCE); without them the test fails with the folder's name, never skips.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SOURCE = Path(os.environ.get("COVER_SIMPLER_SOURCE", Path(__file__).resolve().parents[1] / ".." / "shared" / "simpler" / "ManiSkill2_real2sim"))


def test_simpler_demo_runs_every_stage_on_simpler_tasks(tmp_path):
    if not (SOURCE / "data" / "custom").is_dir():
        pytest.fail(f"the SIMPLER asset copy {SOURCE.resolve()} is missing (set COVER_SIMPLER_SOURCE to a SIMPLER checkout)")
    from cover.sim.simpler.assets import layout_assets

    root = tmp_path / "assets"
    layout_assets(SOURCE, root)
    out = tmp_path / "demo"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("MS_ASSET_DIR", None)  # the flag, not the environment, names the root
    run = subprocess.run(
        [sys.executable, "-m", "cover", "demo", "--preset", "simpler_smoke", "--out", str(out),
         "--simpler-assets", str(root)],
        capture_output=True, text=True, env=env, timeout=900,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    for stage in ("data", "policies", "verifier", "offline", "scaling", "closed_loop", "report"):
        assert stage in manifest, f"stage {stage} missing from the manifest"
    assert manifest["data"]["source"]["kind"] == "simpler"
    # scene labels on SIMPLER's catalogue: the tower trained on them, the verifier had counterfactual negatives
    assert manifest["tower"]["dir"] and manifest["tower"]["val_error"] is not None, manifest["tower"]
    tower = json.loads((Path(manifest["tower"]["dir"]) / "config.json").read_text())
    assert tower["data"]["classes"] == 10  # SIMPLER's 9 models + the gripper
    # the training scenes are SIMPLER's robot and objects, never an evaluation instruction of the OOD variants
    train_tasks = set(json.loads((out / "data" / "rephrase_bank.json").read_text()))
    assert "put the yellow block on the plate" not in train_tasks
    results = json.loads((out / "closed_loop" / "results.json").read_text())
    from cover.eval.demo_config import SIMPLER_SMOKE

    for name, row in results["rows"].items():
        assert set(row["tasks"]) == set(SIMPLER_SMOKE.closed_loop.tasks), name
        assert 0.0 <= row["id_avg"] <= 100.0 and 0.0 <= row["ood_avg"] <= 100.0  # carrot ID, eggplant_on_plate OOD
    episodes = [json.loads(line) for line in (out / "closed_loop" / "episodes.jsonl").read_text().splitlines()]
    red = {e["instruction"] for e in episodes if e["task"] == "simpler/eggplant_on_plate"}
    assert red == {"Lay the purple vegetable down on the ceramic platter."}  # the OOD variant's red-team entry
    assert "simpler/carrot_on_plate" in (out / "report.md").read_text()
    videos = sorted(p.name for p in (out / "closed_loop" / "videos").iterdir())
    assert videos and all(n.endswith(".mp4") for n in videos)  # the task's "/" is not a folder
    assert any(n.startswith("base__simpler-carrot_on_plate__") for n in videos)


def test_simpler_preset_refuses_what_unlabelled_simpler_data_cannot_give():
    from cover.eval.demo_config import SIMPLER
    from cover.training.negatives import NegativesConfig

    with pytest.raises(ValueError, match="tower_preset must be ''.*simpler_scene_labels"):
        dataclasses.replace(SIMPLER, tower_preset="demo")
    with pytest.raises(ValueError, match="counterfactual must be 0"):
        dataclasses.replace(SIMPLER, negatives=NegativesConfig(counterfactual=2, policy=4))
    # with the scene labels recorded, both are allowed
    labelled = dataclasses.replace(SIMPLER, simpler_scene_labels=True, tower_preset="demo",
                                   negatives=NegativesConfig(counterfactual=2, policy=4))
    assert labelled.tower_preset == "demo"
    with pytest.raises(ValueError, match="simpler/... tasks"):
        import cover.eval.closed_loop as cl

        dataclasses.replace(SIMPLER, closed_loop=cl.FULL)
