"""Test-time verification (paper §3.3, Alg. 2): selection rules, `VerifiedPolicy` and its baselines, runtime monitor."""

from cover.inference.monitor import ScoreMonitor, StepScore
from cover.inference.selection import (
    gated,
    rephrase_scores,
    select_accumulated,
    select_flat,
    select_hierarchical,
    select_margin,
    select_softmax,
)
from cover.inference.verified import MODES, VERIFY_PRESETS, Mode, VerifiedPolicy, VerifyConfig

__all__ = [
    "MODES",
    "VERIFY_PRESETS",
    "Mode",
    "ScoreMonitor",
    "StepScore",
    "VerifiedPolicy",
    "VerifyConfig",
    "gated",
    "rephrase_scores",
    "select_flat",
    "select_accumulated",
    "select_hierarchical",
    "select_margin",
    "select_softmax",
]
