"""Lockstep closed loop: a cell's episodes stepped together (one batched agent call per chunk boundary) give the
same per-episode results as running them one by one, for the same seeds."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from cover.data.windows import ActionStats
from cover.eval.agents import CoverAgents
from cover.eval.closed_loop import ClosedLoopConfig, load_episodes, run_closed_loop
from cover.policies.flow import POLICY_PRESETS, FlowPolicy
from cover.verifier import Verifier, VerifierConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread_per_module")

STATE_DIM = 8
REPHRASES = ["place the carrot on the dish", "set the orange vegetable on the plate", "move the carrot over"]


def _agents(folder, state_dim: int = STATE_DIM, instructions=()) -> CoverAgents:
    torch.manual_seed(0)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=state_dim)
    # action scale 0.5 so the summed first coordinate of an untrained policy wanders past the goals below
    stats = ActionStats(np.zeros(cfg.action_dim, np.float32), np.full(cfg.action_dim, 0.5, np.float32))
    FlowPolicy(cfg, stats, ActionStats(np.zeros(state_dim, np.float32), np.ones(state_dim, np.float32))).save_pretrained(
        folder / "policy"
    )
    Verifier(VerifierConfig.preset("debug")).save_pretrained(folder / "verifier")
    return CoverAgents(
        policies={"base": str(folder / "policy"), "inst_aug": str(folder / "policy")},
        verifier=str(folder / "verifier"),
        num_rephrases=3,
        num_samples=2,
        fixed_rephrases={ins: REPHRASES for ins in instructions},
        random_rephrase={ins: REPHRASES[1] for ins in instructions},
    )


class _Env:
    """Success once the summed first action coordinate passes a seed-dependent goal; the image shows the position."""

    def reset(self, seed=None):
        self.goal = 0.5 + (seed % 4) * 0.5
        self.pos, self.t = 0.0, 0
        return self._obs(), {"success": False}

    def _obs(self):
        level = int(np.clip(128 + 40 * self.pos, 0, 255))
        image = np.full((32, 32, 3), level, np.uint8)
        image[: self.t + 1, :4] = 255 - level
        state = np.full(STATE_DIM, self.pos, np.float32)
        return {"image": image, "state": state}

    def step(self, action):
        self.pos += float(action[0])
        self.t += 1
        ok = self.pos >= self.goal
        return self._obs(), float(ok), ok, self.t >= 12, {"success": ok}


class _Envs:
    def make(self, task):
        return _Env()


def _run(cfg, agents, instructions, folder, envs=None):
    run_closed_loop(cfg, agents, instructions, folder, env_factory=envs)
    return {(e.row, e.task, e.seed, e.episode): e for e in load_episodes(folder / "episodes.jsonl")}


def _assert_same_episodes(one_by_one, lockstep):
    assert one_by_one.keys() == lockstep.keys()
    for key, a in one_by_one.items():
        b = lockstep[key]
        assert (a.success, a.steps, a.decisions) == (b.success, b.steps, b.decisions), key
        np.testing.assert_allclose(a.scores, b.scores, atol=1e-5)


def test_lockstep_matches_one_by_one_per_episode(tmp_path):
    instructions = {"task_a": ["put the carrot on the plate"], "task_b": ["put the spoon on the towel"]}
    agents = _agents(tmp_path, instructions=[i for v in instructions.values() for i in v])
    rows = ("base", "base+random_rephrase", "gaussian+verifier", "base+cover")
    base = dict(rows=rows, tasks=tuple(instructions), episodes=4, seeds=(0, 1), workers=0, videos_per_cell=0)
    one_by_one = _run(ClosedLoopConfig(**base, lockstep=False), agents, instructions, tmp_path / "seq", _Envs())
    lockstep = _run(ClosedLoopConfig(**base, lockstep=True), agents, instructions, tmp_path / "lock", _Envs())
    _assert_same_episodes(one_by_one, lockstep)
    successes = [e.success for e in one_by_one.values()]
    assert any(successes) and not all(successes), "the fake task must separate episodes for the check to bite"
    assert len({e.steps for e in one_by_one.values()}) > 2


def test_lockstep_matches_one_by_one_in_the_simulator(tmp_path):
    pytest.importorskip("mujoco")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from cover.eval.closed_loop import SimEnvFactory

    env = SimEnvFactory().make("carrot_on_plate")
    state_dim = int(env.reset(seed=0)[0]["state"].shape[0])
    env.close()
    instructions = {"carrot_on_plate": ["put the carrot on the plate"]}
    agents = _agents(tmp_path, state_dim, instructions["carrot_on_plate"])
    base = dict(rows=("base", "base+cover"), tasks=("carrot_on_plate",), episodes=3, seeds=(0,), workers=0,
                videos_per_cell=0, max_chunks=3)
    one_by_one = _run(ClosedLoopConfig(**base, lockstep=False), agents, instructions, tmp_path / "seq")
    lockstep = _run(ClosedLoopConfig(**base, lockstep=True), agents, instructions, tmp_path / "lock")
    _assert_same_episodes(one_by_one, lockstep)
