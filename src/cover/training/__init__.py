"""Verifier training (paper §3.2, Alg. 1): rephrase-augmented contrastive learning of the verifier head."""

from cover.training.config import PRESETS, TrainConfig
from cover.training.trainer import MemberResult, StepInfo, TrainResult, train_verifier

__all__ = ["PRESETS", "MemberResult", "StepInfo", "TrainConfig", "TrainResult", "train_verifier"]
