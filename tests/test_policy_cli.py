"""`cover train policy`: the thin CLI end to end, with the real pretrained MiniLM tower."""

from __future__ import annotations

import json

import pytest
import torch

import cover.data.lerobot as lerobot_data
from cover.cli import main
from cover.policies.flow import FlowPolicy
from test_policy_flow import TASKS, make_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread_per_module")


def test_train_policy_cli_with_rephrase_bank(tmp_path, monkeypatch, capsys) -> None:
    calls = []

    def fake_load_windows(root, history, chunk):
        calls.append((str(root), history, chunk))
        return make_dataset(n_episodes=6, length=3)

    monkeypatch.setattr(lerobot_data, "load_windows", fake_load_windows)
    bank = tmp_path / "bank.json"
    bank.write_text(json.dumps({TASKS[0]: ["move the red cube left"], TASKS[1]: ["blue cube to the right"]}))
    out = tmp_path / "policy"
    main(["train", "policy", "--data", str(tmp_path / "ds"), "--out", str(out), "--rephrase-bank", str(bank),
          "--preset", "tiny", "--steps", "4", "--seed", "1", "--num-threads", "1"])  # fmt: skip
    assert calls == [(str(tmp_path / "ds"), 6, 4)]
    summary = json.loads(capsys.readouterr().out)  # the CLI prints the result summary as JSON on stdout
    assert summary["steps"] == 4 and summary["rephrase"] is True and summary["train_flops"] > 0
    meta = FlowPolicy.read_metadata(out)
    assert meta["training"]["steps"] == 4 and meta["train_config"]["seed"] == 1
    policy = FlowPolicy.from_pretrained(out)  # loads the real MiniLM tower named by the checkpoint
    data = make_dataset(n_episodes=2, length=1)
    chunk = policy.sample_chunks(torch.from_numpy(data.images), torch.from_numpy(data.states), TASKS)
    assert chunk.shape == (2, 4, 7) and torch.isfinite(chunk).all()
    assert len(policy.text) == 2


def test_train_policy_cli_trains_on_the_extra_datasets_too(tmp_path, monkeypatch, capsys) -> None:
    sizes = {"ds": 6, "dagger": 4}
    calls = []

    def fake_load_windows(root, history, chunk):
        calls.append(root.name)
        return make_dataset(n_episodes=sizes[root.name], length=3)

    monkeypatch.setattr(lerobot_data, "load_windows", fake_load_windows)
    out = tmp_path / "policy"
    main(["train", "policy", "--data", str(tmp_path / "ds"), "--extra-data", str(tmp_path / "dagger"), "--out",
          str(out), "--preset", "tiny", "--steps", "2", "--seed", "1", "--num-threads", "1"])  # fmt: skip
    assert calls == ["ds", "dagger"]
    summary = json.loads(capsys.readouterr().out)
    # 10 episodes of 3 frames: every window is in the training or the held-out split
    assert summary["train_windows"] + summary["val_windows"] == 3 * (6 + 4), summary


def test_train_policy_cli_reports_a_missing_bank(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="rephrase bank"):
        main(["train", "policy", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--rephrase-bank",
              str(tmp_path / "missing.json"), "--preset", "tiny"])  # fmt: skip
