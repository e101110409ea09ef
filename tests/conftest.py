"""Shared test fixtures."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch


def _single_torch_thread() -> Iterator[None]:
    """Tiny models gain nothing from intra-op threads, and on a shared CPU extra threads stall each other."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# one torch thread for a whole module (module-scoped fixtures such as a trained policy run under it too)
one_torch_thread_per_module = pytest.fixture(scope="module")(_single_torch_thread)
# one torch thread, restored after every test (for code under test that sets threads and does not restore them)
one_torch_thread = pytest.fixture(_single_torch_thread)


@pytest.fixture
def tabletop_renders(monkeypatch):
    """{"n": frames the embedded suite's TabletopEnv rendered since the count was last set}; reset it with
    `renders["n"] = 0`."""
    from cover.sim.env import TabletopEnv

    renders = {"n": 0}
    real = TabletopEnv._render_image

    def counting(self):
        renders["n"] += 1
        return real(self)

    monkeypatch.setattr(TabletopEnv, "_render_image", counting)
    return renders


@pytest.fixture(scope="module")
def tiny_models():
    """A random-init "tiny" FlowPolicy (identity statistics) and a "debug" Verifier in eval mode."""
    import numpy as np
    import torch

    from cover.data.windows import ActionStats
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.verifier import Verifier, VerifierConfig

    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"]
    policy = FlowPolicy(
        cfg,
        ActionStats(np.zeros(cfg.action_dim, np.float32), np.ones(cfg.action_dim, np.float32)),
        ActionStats(np.zeros(cfg.state_dim, np.float32), np.ones(cfg.state_dim, np.float32)),
    )
    return policy, Verifier(VerifierConfig.preset("debug")).eval()


@pytest.fixture(scope="module")
def tiny_split():
    """The "tiny" synthetic windows split 75 / 25 by episode."""
    from cover.data.synthetic import make_synthetic, preset

    return make_synthetic(preset("tiny")).split_by_episode(0.25, seed=0)


@pytest.fixture
def os_replace_moves(monkeypatch) -> list[tuple[Path, Path]]:
    """Every (src, dst) that os.replace moves during the test, recorded while the real rename still happens."""
    moves: list[tuple[Path, Path]] = []
    real_replace = os.replace

    def spy(src, dst):
        moves.append((Path(src), Path(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    return moves
