"""`cover train verifier`: the thin CLI over train_verifier, and the data sources it accepts."""

from __future__ import annotations

import json

import pytest

from cover.cli import main
from cover.data.synthetic import make_synthetic, preset
from cover.ensemble import VerifierEnsemble, load_verifier
from cover.training.sources import load_bank, load_source

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_cli_trains_an_ensemble_on_a_saved_dataset(tmp_path, capsys):
    data = make_synthetic(preset("tiny"))
    data.save(tmp_path / "windows.npz")
    bank = {t: [f"please {t}"] for t in data.tasks}
    (tmp_path / "bank.json").write_text(json.dumps(bank))
    main([
        "train", "verifier", "--preset", "debug", "--data", str(tmp_path / "windows.npz"),
        "--rephrase-bank", str(tmp_path / "bank.json"), "--out", str(tmp_path / "out"), "--ensemble", "2",
        "--val-fraction", "0.25", "--cache-dir", str(tmp_path / "cache"), "--tensorboard", "False",
    ])  # fmt: skip
    printed = json.loads(capsys.readouterr().out)
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert printed == result and len(result["members"]) == 2 and result["train_pairs"] == 2 * 72
    assert isinstance(load_verifier(tmp_path / "out" / "verifier"), VerifierEnsemble)
    saved = json.loads((tmp_path / "out" / "train_config.json").read_text())
    assert saved["ensemble"] == 2 and saved["steps"] == 4  # the resolved config sits next to the artifact


def test_sources_name_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="LeRobot v3.0 folder"):
        load_source(str(tmp_path / "nowhere"), 6, 4)
    synthetic = load_source("synthetic", history=3, chunk=2, synthetic_preset="tiny")
    assert synthetic.histories.shape[1:] == (3, 7) and synthetic.chunks.shape[1:] == (2, 7)
    assert load_bank(None, "synthetic") and load_bank(None, str(tmp_path)) is None


def test_cli_trains_with_same_scene_negatives_template_split_and_score_ensemble(tmp_path, capsys):
    data = make_synthetic(preset("tiny"))
    data.save(tmp_path / "windows.npz")
    main([
        "train", "verifier", "--preset", "debug", "--data", str(tmp_path / "windows.npz"), "--out", str(tmp_path / "out"),
        "--ensemble", "2", "--ensemble-combine", "scores", "--val-split", "template", "--val-fraction", "0.3",
        "--negatives.time-shift", "2", "--negatives.rank-weight", "0.5", "--cache-dir", str(tmp_path / "cache"),
        "--tensorboard", "False",
    ])  # fmt: skip
    capsys.readouterr()
    saved = json.loads((tmp_path / "out" / "train_config.json").read_text())
    assert saved["negatives"]["time_shift"] == 2 and saved["ensemble_combine"] == "scores"
    assert saved["negatives"]["rank_weight"] == 0.5
    assert load_verifier(tmp_path / "out" / "verifier").combine == "scores"
    with pytest.raises(SystemExit, match="needs --policy"):
        main([
            "train", "verifier", "--preset", "debug", "--data", str(tmp_path / "windows.npz"), "--out",
            str(tmp_path / "out2"), "--negatives.policy", "2", "--cache-dir", str(tmp_path / "cache"),
        ])  # fmt: skip


def test_cli_proprio_sizes_the_state_input_from_the_data(tmp_path):
    data = make_synthetic(preset("tiny"))
    data.save(tmp_path / "windows.npz")
    main([
        "train", "verifier", "--preset", "debug", "--data", str(tmp_path / "windows.npz"), "--proprio",
        "--out", str(tmp_path / "out"), "--val-fraction", "0", "--cache-dir", str(tmp_path / "cache"),
        "--tensorboard", "False",
    ])  # fmt: skip
    v = load_verifier(tmp_path / "out" / "verifier")
    assert v.state_dim == data.states.shape[1] > 0
    saved = json.loads((tmp_path / "out" / "train_config.json").read_text())
    assert saved["verifier"]["state_dim"] == data.states.shape[1]


def test_cli_trains_with_mirrored_pairs_and_names_data_that_cannot_have_them(tmp_path, capsys):
    """`--negatives.mirror` reaches the saved config and trains on windows whose counterfactuals record their
    task; on data without counterfactual chunks the error says how to get them."""
    import numpy as np

    from cover.sim.objects import OBJECTS

    names = list(OBJECTS)
    data = make_synthetic(preset("tiny"))
    data.save(tmp_path / "plain.npz")
    n, t, a = data.chunks.shape
    data.objects = np.zeros((n, len(names) + 1, 6), np.float32)
    data.counterfactuals = np.random.default_rng(0).normal(size=(n, 2, t, a)).astype(np.float32)
    data.counterfactual_mask = np.ones((n, 2), bool)
    data.counterfactual_objects = np.tile(np.array([[names.index("zucchini"), names.index("plate")], [-1, -1]]), (n, 1, 1))
    data.validate()
    data.save(tmp_path / "labelled.npz")
    common = ["train", "verifier", "--preset", "debug", "--cache-dir", str(tmp_path / "cache"), "--tensorboard", "False",
              "--negatives.mirror", "0.25"]
    main([*common, "--data", str(tmp_path / "labelled.npz"), "--out", str(tmp_path / "out")])
    capsys.readouterr()
    saved = json.loads((tmp_path / "out" / "train_config.json").read_text())
    assert saved["negatives"]["mirror"] == 0.25
    with pytest.raises(ValueError, match="scene-labels"):
        main([*common, "--data", str(tmp_path / "plain.npz"), "--out", str(tmp_path / "out2")])


def test_cli_grounding_reaches_the_config_and_names_data_without_scene_labels(tmp_path, capsys):
    data = make_synthetic(preset("tiny"))
    data.save(tmp_path / "plain.npz")
    common = ["train", "verifier", "--preset", "debug", "--cache-dir", str(tmp_path / "cache"), "--tensorboard", "False",
              "--grounding", "0.5", "--data", str(tmp_path / "plain.npz")]
    with pytest.raises(ValueError, match="scene-labels"):
        main([*common, "--out", str(tmp_path / "out")])
    saved = json.loads((tmp_path / "out" / "train_config.json").read_text())
    assert saved["grounding"] == 0.5
