"""The unverified Agent: one sampled chunk per step (paper §4.3 rows "π0" and "π0 + Rand. Reph.").

`PolicyAgent(policy)` conditions on the observation's prompt; `PolicyAgent(policy, instruction=l)` ignores it
and conditions on a fixed instruction instead — the "random rephrase" baseline fixes one VLM rephrase for the
whole rollout and runs it without verification (appendix "Baselines").
"""

from __future__ import annotations

import time
from typing import Any

import torch

from cover.policies.base import ACTIONS_KEY, ChunkPolicy, as_batch


class PolicyAgent:
    """openpi-style Agent over a ChunkPolicy: `infer(obs) -> {"actions": (T, A), ...}`."""

    def __init__(
        self, policy: ChunkPolicy, instruction: str | None = None, seed: int = 0, name: str = "base"
    ) -> None:
        self.policy = policy
        self.name = name  # reported in metadata, e.g. "base" or "random_rephrase"
        self.seed = seed
        self._generator = torch.Generator().manual_seed(seed)
        self.set_instruction(instruction)

    def set_instruction(self, instruction: str | None) -> None:
        """Fix the instruction every step conditions on (None = use each observation's prompt)."""
        if instruction is not None and (not isinstance(instruction, str) or not instruction.strip()):
            raise ValueError(f"instruction override must be a non-empty string or None, got {instruction!r}")
        self.instruction = instruction

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One observation dict (openpi keys) -> {"actions": (T, A) float32, "instruction", "policy_timing"}."""
        images, states, prompt = as_batch(obs)
        used = self.instruction if self.instruction is not None else prompt
        # noise drawn here from the agent's own generator, so a seeded agent replays the same rollout
        noise = torch.randn(1, self.policy.chunk_size, self.policy.action_dim, generator=self._generator)
        start = time.perf_counter()
        chunk = self.policy.sample_chunks(images, states, [used], noise=noise)
        infer_ms = (time.perf_counter() - start) * 1e3
        return {
            ACTIONS_KEY: chunk[0].detach().cpu().numpy().astype("float32"),
            "instruction": used,
            "policy_timing": {"infer_ms": infer_ms},
        }

    def reset(self) -> None:
        """Start a new episode. The noise stream continues (it is not reseeded), so episodes differ."""
        self.policy.reset()

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            "agent": self.name,
            "action_dim": self.policy.action_dim,
            "chunk_size": self.policy.chunk_size,
            "instruction_override": self.instruction,
            "seed": self.seed,
        }
