"""Build an Agent from checkpoints (base policy, optional verifier, boot-time rephraser) and serve it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Literal

from cover.inference.verified import VERIFIED_MODES, Mode, VerifiedPolicy, VerifyConfig
from cover.rephrase.vlm import VLMConfig, VLMRephraser
from cover.serving.server import ServeConfig, serve

logger = logging.getLogger(__name__)

PolicyKind = Literal["flow", "openpi"]


@dataclass(frozen=True)
class LaunchConfig:
    """`cover serve`: what to load and how to expose it."""

    policy: (
        str  # FlowPolicy checkpoint folder, or for --policy-kind openpi the upstream server ws://host:port
    )
    verifier: str | None = None  # verifier / ensemble checkpoint folder (needed by every verifying mode)
    policy_kind: PolicyKind = "flow"  # "flow": embedded flow policy; "openpi": a remote openpi server
    mode: Mode = (
        "cover"  # selection rule or baseline (cover, flat, gated, softmax, random_rephrase, gaussian, base)
    )
    num_rephrases: int = 8  # K, the user's instruction included
    num_samples: int = 5  # M chunks per rephrase
    seed: int = 0  # candidate-noise seed
    device: str = "cpu"  # torch device of the policy and verifier ("cuda" on a GPU host)
    vlm_base_url: str | None = (
        None  # OpenAI-compatible endpoint for boot-time rephrasing; None + no key = offline
    )
    vlm_model: str = "gpt-4o"  # VLM model name
    rephrase_cache: str = "~/.cache/cover/rephrases"  # boot-time rephrase cache directory
    host: str = "127.0.0.1"  # bind address; loopback unless told otherwise
    port: int = 8000  # websocket port
    max_request_mb: float = 32.0  # largest accepted request frame


def load_policy(kind: PolicyKind, where: str, device: str = "cpu") -> Any:
    """The base ChunkPolicy: an embedded checkpoint folder or a remote openpi server."""
    if kind == "flow":
        from cover.policies.flow import FlowPolicy

        return FlowPolicy.from_pretrained(where, device=device)
    from cover.policies.openpi import OpenPIChunkPolicy

    return OpenPIChunkPolicy(host=where, port=None)


def build_agent(cfg: LaunchConfig) -> VerifiedPolicy:
    """Policy + verifier + rephraser -> the Agent to serve (mode "base" serves the policy alone)."""
    if cfg.mode in VERIFIED_MODES and cfg.verifier is None:
        raise ValueError(f"mode {cfg.mode!r} needs --verifier DIR; use --mode base to serve the policy alone")
    policy = load_policy(cfg.policy_kind, cfg.policy, cfg.device)
    verifier = None
    if cfg.verifier is not None and cfg.mode in VERIFIED_MODES:
        from cover.ensemble import load_verifier

        verifier = load_verifier(cfg.verifier, device=cfg.device)
        verifier.eval()
    source = VLMRephraser(
        VLMConfig(base_url=cfg.vlm_base_url, model=cfg.vlm_model, cache_dir=cfg.rephrase_cache)
    )
    verify = VerifyConfig(
        mode=cfg.mode, num_rephrases=cfg.num_rephrases, num_samples=cfg.num_samples, seed=cfg.seed
    )
    return VerifiedPolicy(policy, verifier, verify, rephrase_source=source)


def launch(cfg: LaunchConfig) -> None:
    """Load everything, then serve until interrupted."""
    agent = build_agent(cfg)
    logger.info("agent ready: %s", agent.metadata)
    serve(agent, config=ServeConfig(host=cfg.host, port=cfg.port, max_size=int(cfg.max_request_mb * 2**20)))
