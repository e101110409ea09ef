"""Shared data contracts. Shapes: B batch, C history steps, T chunk steps, A action dim, S state dim."""

from __future__ import annotations

from dataclasses import dataclass

import torch

# Bridge V2 convention (paper §4.3, DESIGN "Data contracts"): Δxyz, Δroll/pitch/yaw, gripper at 5 Hz.
BRIDGE_ACTION_DIM = 7
DEFAULT_HISTORY = 6  # past actions in the verifier's window
DEFAULT_CHUNK = 4  # future actions in the verifier's window
CONTROL_HZ = 5


@dataclass(frozen=True)
class ActionSpec:
    """Layout of one verifier action window: `history` past steps followed by `chunk` future steps."""

    dim: int = BRIDGE_ACTION_DIM  # action dimension A
    history: int = DEFAULT_HISTORY  # C
    chunk: int = DEFAULT_CHUNK  # T

    def __post_init__(self) -> None:
        if self.dim < 1 or self.history < 0 or self.chunk < 1:
            raise ValueError(f"invalid ActionSpec {self}: need dim >= 1, history >= 0, chunk >= 1")


@dataclass
class WindowBatch:
    """A minibatch of verifier training windows (torch tensors)."""

    images: torch.Tensor  # (B, H, W, 3) uint8
    histories: torch.Tensor  # (B, C, A) float32, zero where history_mask is False
    history_mask: torch.Tensor  # (B, C) bool, True = a real past step (False before the episode start)
    chunks: torch.Tensor  # (B, T, A) float32
    chunk_mask: torch.Tensor  # (B, T) bool, True = a real future step (False past the episode end)
    instructions: list[str]  # B strings
    window_ids: torch.Tensor  # (B,) int64: equal ids share one action window (not negatives of each other)

    def __len__(self) -> int:
        return int(self.histories.shape[0])
