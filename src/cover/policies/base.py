"""The policy contracts (paper §3.3: one batched call yields all K×M proposals).

`ChunkPolicy` is what a base VLA offers the verifier: a batch of observations and instructions in, a batch of
action chunks out, with explicit per-candidate noise so K rephrases × M samples come from ONE call.
`Agent` is the openpi-style step interface that the closed loop and the server drive (`infer(obs) -> dict`);
a verified policy is an Agent that wraps a ChunkPolicy.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

# Keys of one observation dict, as sent by a robot, the simulator or an openpi client.
IMAGE_KEY = "observation/image"  # (H, W, 3) uint8
STATE_KEY = "observation/state"  # (S,) float32 proprio
PROMPT_KEY = "prompt"  # str, the user's instruction
ACTIONS_KEY = "actions"  # (T, A) float32 in the returned dict


@runtime_checkable
class ChunkPolicy(Protocol):
    """A chunked, language-conditioned policy that samples in batches."""

    action_dim: int  # A
    chunk_size: int  # T

    def sample_chunks(
        self,
        images: torch.Tensor,  # (B, H, W, 3) uint8
        states: torch.Tensor,  # (B, S) float32
        instructions: list[str],  # B strings (rephrase k repeated M times for K×M candidates)
        noise: torch.Tensor | None = None,  # (B, T, A) initial flow noise, one per candidate; None draws it
        generator: torch.Generator | None = None,  # used when noise is None
    ) -> torch.Tensor:  # (B, T, A) float32 actions in the environment's units
        ...

    def reset(self) -> None: ...


@runtime_checkable
class Agent(Protocol):
    """openpi's policy contract: one observation dict in, a dict with "actions" (T, A) out."""

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]: ...

    def reset(self) -> None: ...

    @property
    def metadata(self) -> dict[str, Any]: ...


def as_batch(obs: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, str]:
    """Validate one observation dict and return ((1, H, W, 3) uint8, (1, S) float32, prompt)."""
    for key in (IMAGE_KEY, STATE_KEY, PROMPT_KEY):
        if key not in obs:
            raise KeyError(f"observation is missing {key!r}; expected keys {IMAGE_KEY!r}, {STATE_KEY!r}, {PROMPT_KEY!r}")
    image = np.asarray(obs[IMAGE_KEY])
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{IMAGE_KEY} must be an (H, W, 3) uint8 array, got shape {image.shape} dtype {image.dtype}")
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf, which the check below rejects
        state = np.asarray(obs[STATE_KEY], dtype=np.float32)
    if state.ndim != 1 or not np.isfinite(state).all():
        raise ValueError(f"{STATE_KEY} must be a finite 1-D float array, got shape {state.shape}")
    prompt = obs[PROMPT_KEY]
    if not isinstance(prompt, str) or not prompt.strip():
        raise ValueError(f"{PROMPT_KEY} must be a non-empty string, got {prompt!r}")
    return torch.from_numpy(image.copy())[None], torch.from_numpy(state.copy())[None], prompt
