"""`cover serve`: argument parsing, checkpoint loading and an end-to-end verified round trip."""

from __future__ import annotations

import numpy as np
import pytest
import tyro
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cover.data.windows import ActionStats
from cover.policies.flow import POLICY_PRESETS, FlowPolicy
from cover.serving.launch import LaunchConfig, build_agent
from cover.serving.server import ServeConfig, start_server
from cover.verifier import Verifier, VerifierConfig


def test_cli_arguments_parse_into_the_launch_config():
    cfg = tyro.cli(
        LaunchConfig, args=["--policy", "ckpt/p", "--verifier", "ckpt/v", "--mode", "flat", "--port", "9001"]
    )
    assert not cfg.rephrase_memory
    assert tyro.cli(LaunchConfig, args=["--policy", "p", "--rephrase-memory"]).rephrase_memory
    assert cfg.rephrase_margin == 0.0
    assert tyro.cli(LaunchConfig, args=["--policy", "p", "--rephrase-margin", "1.645"]).rephrase_margin == 1.645
    assert cfg.score_text == "instruction"
    assert tyro.cli(LaunchConfig, args=["--policy", "p", "--score-text", "rephrases"]).score_text == "rephrases"
    assert cfg.action_history == "executed"
    assert tyro.cli(LaunchConfig, args=["--policy", "p", "--action-history", "none"]).action_history == "none"
    assert (cfg.policy, cfg.verifier, cfg.mode, cfg.port, cfg.host) == (
        "ckpt/p",
        "ckpt/v",
        "flat",
        9001,
        "127.0.0.1",
    )
    with pytest.raises(SystemExit):
        tyro.cli(LaunchConfig, args=["--policy", "p", "--mode", "best"])


def test_limits_and_vlm_bounds_reach_the_server_config():
    args = ["--policy", "p", "--vlm-timeout", "4", "--vlm-retries", "2", "--max-image-side", "320"]
    args += ["--max-prompt-chars", "200", "--max-connections", "3", "--idle-timeout", "9"]
    args += ["--action-low", "-1", "--action-high", "1"]
    cfg = tyro.cli(LaunchConfig, args=args)
    assert cfg.boot_timeout_s == 12.0  # a robot waits at most timeout × (retries + 1) for its rephrases
    serve = cfg.serve_config()
    assert (serve.max_image_side, serve.max_prompt_chars, serve.max_connections, serve.idle_timeout_s) == (
        320,
        200,
        3,
        9.0,
    )
    assert (serve.action_low, serve.action_high) == ((-1.0,), (1.0,))
    with pytest.raises(ValueError, match="--vlm-timeout > 0"):
        LaunchConfig(policy="p", vlm_timeout=0)


def test_verifying_modes_need_a_verifier():
    with pytest.raises(ValueError, match="needs --verifier"):
        build_agent(LaunchConfig(policy="unused", mode="cover"))


def test_served_verified_checkpoints_answer_the_stock_openpi_client(tmp_path):
    pcfg = POLICY_PRESETS["tiny"]
    FlowPolicy(
        pcfg,
        ActionStats(np.zeros(pcfg.action_dim, np.float32), np.ones(pcfg.action_dim, np.float32)),
        ActionStats(np.zeros(pcfg.state_dim, np.float32), np.ones(pcfg.state_dim, np.float32)),
    ).save_pretrained(tmp_path / "policy")
    Verifier(VerifierConfig.preset("debug")).save_pretrained(tmp_path / "verifier")
    cfg = LaunchConfig(
        policy=str(tmp_path / "policy"),
        verifier=str(tmp_path / "verifier"),
        num_rephrases=1,
        num_samples=3,
        rephrase_cache=str(tmp_path / "cache"),
        rephrase_margin=1.5,
        score_text="rephrases",
        action_history="none",
    )
    agent = build_agent(cfg)
    assert (agent.config.rephrase_margin, agent.config.score_text, agent.config.num_samples) == (1.5, "rephrases", 3)
    assert agent.config.action_history == "none"
    with start_server(agent, ServeConfig(port=0)) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        meta = client.get_server_metadata()
        assert meta["mode"] == "cover" and meta["action_dim"] == pcfg.action_dim
        obs = {
            "observation/image": np.zeros((32, 32, 3), np.uint8),
            "observation/state": np.zeros(pcfg.state_dim, np.float32),
            "prompt": "put the cup on the plate",
        }
        first = client.infer(obs)
        second = client.infer(obs)
    agent.close()
    assert (
        first["actions"].shape == (pcfg.chunk_size, pcfg.action_dim) and np.isfinite(first["actions"]).all()
    )
    assert first["scores"].shape == (1, 3) and np.isfinite(first["scores"]).all()
    assert np.all(np.abs(first["scores"]) <= 1.0 + 1e-5)  # cosine scores
    assert first["rephrase"] == "put the cup on the plate" and first["j"] == int(
        np.argmax(first["scores"][0])
    )
    assert set(first["timing"]) >= {"policy_ms", "context_ms", "actions_ms", "total_ms", "overlap"}
    assert "server_timing" in second and not np.array_equal(first["actions"], second["actions"])
