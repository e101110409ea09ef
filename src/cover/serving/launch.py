"""Build the per-robot agent factory from checkpoints (policy, optional verifier, rephraser) and serve it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Literal

from cover.inference.verified import VERIFIED_MODES, ActionHistory, ChunkChoice, Mode, ScoreText, VerifyConfig
from cover.rephrase.vlm import VLMConfig, VLMRephraser
from cover.serving.server import ServeConfig, serve
from cover.serving.sessions import VerifiedSessions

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
    rephrase_memory: bool = False  # mode cover: k* by the rephrase scores summed over the episode so far
    rephrase_commit: bool = False  # mode cover: k* chosen at the episode's first decision and kept
    rephrase_boot: bool = False  # mode cover: verify the first decision only, then the policy alone under k*
    rephrase_margin: float = 0.0  # mode cover: leave the instruction only for a rephrase z std. errors better
    chunk_choice: ChunkChoice = "verified"  # mode cover: k*'s best-scoring sample, or "policy": its first, unranked
    score_text: ScoreText = "instruction"  # score against the instruction, or the mean of all K phrasings
    action_history: ActionHistory = "executed"  # the verifier's h_t: the executed actions, or "none" (masked)
    seed: int = 0  # candidate-noise seed
    device: str = "cpu"  # torch device of the policy and verifier ("cuda" on a GPU host)
    vlm_base_url: str | None = (
        None  # OpenAI-compatible endpoint for boot-time rephrasing; None + no key = offline
    )
    vlm_model: str = "gpt-4o"  # VLM model name
    vlm_timeout: float = (
        20.0  # seconds per VLM request; a robot waits at most timeout × (retries + 1) at boot
    )
    vlm_retries: int = 1  # VLM transport retries (timeouts, 429, 5xx) before the offline rephrases are used
    rephrase_cache: str = "~/.cache/cover/rephrases"  # boot-time rephrase cache directory
    host: str = "127.0.0.1"  # bind address; loopback unless told otherwise
    port: int = 8000  # websocket port
    max_request_mb: float = 32.0  # largest accepted request frame
    max_image_side: int = 1024  # largest accepted image height / width in pixels
    max_prompt_chars: int = 1000  # longest accepted prompt
    max_connections: int = 32  # robots connected at once; more are refused (HTTP 503)
    idle_timeout: float = 300.0  # seconds without a request before a connection is closed
    action_low: tuple[float, ...] | None = (
        None  # the robot's lower action limits (one or A values); None = none
    )
    action_high: tuple[float, ...] | None = (
        None  # the robot's upper action limits (one or A values); None = none
    )

    def __post_init__(self) -> None:
        if not self.vlm_timeout > 0 or self.vlm_retries < 0:
            raise ValueError(
                f"need --vlm-timeout > 0 and --vlm-retries >= 0, got {self.vlm_timeout}, {self.vlm_retries}"
            )

    @property
    def boot_timeout_s(self) -> float:
        """The longest a robot waits for its rephrase set before the offline one is used."""
        return self.vlm_timeout * (self.vlm_retries + 1)

    def serve_config(self) -> ServeConfig:
        return ServeConfig(
            host=self.host,
            port=self.port,
            max_size=int(self.max_request_mb * 2**20),
            max_image_side=self.max_image_side,
            max_prompt_chars=self.max_prompt_chars,
            max_connections=self.max_connections,
            idle_timeout_s=self.idle_timeout,
            action_low=self.action_low,
            action_high=self.action_high,
        )


def load_policy(kind: PolicyKind, where: str, device: str = "cpu") -> Any:
    """The base ChunkPolicy: an embedded checkpoint folder or a remote openpi server."""
    if kind == "flow":
        from cover.policies.flow import FlowPolicy

        return FlowPolicy.from_pretrained(where, device=device)
    from cover.policies.openpi import OpenPIChunkPolicy

    return OpenPIChunkPolicy(host=where, port=None)


def build_agent(cfg: LaunchConfig) -> VerifiedSessions:
    """Policy + verifier + rephraser -> the per-connection agent factory (mode "base" serves the policy alone)."""
    if cfg.mode in VERIFIED_MODES and cfg.verifier is None:
        raise ValueError(f"mode {cfg.mode!r} needs --verifier DIR; use --mode base to serve the policy alone")
    policy = load_policy(cfg.policy_kind, cfg.policy, cfg.device)
    verifier = None
    if cfg.verifier is not None and cfg.mode in VERIFIED_MODES:
        from cover.ensemble import load_verifier

        verifier = load_verifier(cfg.verifier, device=cfg.device)
        verifier.eval()
    vlm = VLMConfig(
        base_url=cfg.vlm_base_url,
        model=cfg.vlm_model,
        cache_dir=cfg.rephrase_cache,
        timeout_s=cfg.vlm_timeout,
        max_retries=cfg.vlm_retries,
        reply_attempts=1,  # a re-ask would double the robot's wait; the offline top-up covers a short reply
    )
    verify = VerifyConfig(
        mode=cfg.mode, num_rephrases=cfg.num_rephrases, num_samples=cfg.num_samples, seed=cfg.seed,
        rephrase_memory=cfg.rephrase_memory, rephrase_margin=cfg.rephrase_margin, rephrase_commit=cfg.rephrase_commit,
        rephrase_boot=cfg.rephrase_boot, chunk_choice=cfg.chunk_choice,
        score_text=cfg.score_text, action_history=cfg.action_history,
    )
    return VerifiedSessions(policy, verifier, verify, VLMRephraser(vlm), boot_timeout_s=cfg.boot_timeout_s)


def launch(cfg: LaunchConfig) -> None:
    """Load everything, then serve until interrupted (one session per robot connection)."""
    sessions = build_agent(cfg)
    logger.info("agent ready: %s", sessions.metadata)
    try:
        serve(sessions, config=cfg.serve_config())
    finally:
        sessions.close()
