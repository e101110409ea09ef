"""`LeRobotChunkPolicy` over LeRobot's real SmolVLA and π0 code (tiny random-weight configs, no hub).

LeRobot 0.7.1 needs Python 3.12, torch 2.14 and numpy 2, so it lives in a side venv (`make lerobot-policy-venv`:
.venv-lerobot-policy, with cover installed beside it) that `make test` builds and points
COVER_LEROBOT_POLICY_PYTHON at. One child process there (tests/lerobot_side/drive_adapter.py) builds both
checkpoints, drives the adapter, runs one closed-loop episode with `VerifiedPolicy`, and writes what it saw;
the assertions below check that record. When the variable is set, a missing interpreter or a failing child
is a failure, not a skip; the skip applies only to a bare `pytest` run on a machine without the side venv.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REQUIRED = "COVER_LEROBOT_POLICY_PYTHON" in os.environ
PYTHON = Path(os.environ.get("COVER_LEROBOT_POLICY_PYTHON", ".venv-lerobot-policy/bin/python"))
SCRIPT = Path(__file__).parent / "lerobot_side" / "drive_adapter.py"
REPHRASES = ["put the carrot on the plate", "place the carrot onto the dish", "move carrot to plate"]
K, M, T, A = 3, 2, 4, 7  # what drive_adapter.py asks for

pytestmark = pytest.mark.skipif(
    not REQUIRED and not PYTHON.exists(),
    reason=f"no LeRobot policy venv at {PYTHON}: run `make lerobot-policy-venv`",
)


@pytest.fixture(scope="module")
def record(tmp_path_factory) -> Path:
    assert PYTHON.exists(), (
        f"COVER_LEROBOT_POLICY_PYTHON={PYTHON} does not exist: run `make lerobot-policy-venv`"
    )
    out = tmp_path_factory.mktemp("lerobot_real")
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(out / "hf"),  # nothing cached from the hub may stand in for the local folders
        "OMP_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONPATH": "",  # the side venv's own cover install, not this venv's paths
    }
    proc = subprocess.run(
        [str(PYTHON), str(SCRIPT), str(out)], capture_output=True, text=True, env=env, timeout=900
    )
    sys.stderr.write(proc.stderr[-2000:])
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def _expected_tasks() -> list[str]:
    # rephrase k repeated M times; LeRobot's processors append the newline its tokenisers expect
    return [r + "\n" for r in REPHRASES for _ in range(M)]


@pytest.mark.parametrize("kind", ["smolvla", "pi0"])
def test_km_tasks_and_noise_reach_the_real_model(record: Path, kind: str) -> None:
    got = np.load(record / f"{kind}.npz")
    assert list(got["decoded"]) == _expected_tasks()  # decoded from the tokens LeRobot's model received

    model_noise, caller = got["model_noise"], got["caller_noise"]  # (calls, B, model chunk, max_action_dim)
    b = K * M
    assert model_noise.shape == (3, b, int(got["model_chunk"]), int(got["noise_dim"]))
    assert (
        model_noise.shape[-1] == 32 and model_noise.shape[-2] == 8
    )  # LeRobot's max_action_dim; our chunk_size
    np.testing.assert_array_equal(model_noise[0][:, :T, :A], caller)  # each candidate's own noise, in place
    np.testing.assert_array_equal(model_noise[0], model_noise[1])
    pad = model_noise[0].copy()
    pad[:, :T, :A] = 0.0
    assert np.all(pad == pad[:1])  # the padding beyond (T, A) is one fixed draw, the same for every row

    chunks = got["chunks"]  # (calls, B, T, A) from the adapter
    assert chunks.shape == (3, b, T, A) and np.isfinite(chunks).all()
    np.testing.assert_array_equal(chunks[0], chunks[1])  # same noise, same chunks
    assert np.abs(chunks[0] - chunks[2]).max() > 1e-4  # other noise, other chunks
    assert (
        np.abs(chunks[0][0] - chunks[0][1]).max() > 1e-4
    )  # same task, different noise: different candidates
    # the adapter returns the model's first T steps and A dims, un-normalised with the checkpoint's statistics
    raw = got["raw"]
    assert raw.shape == (3, b, 8, 32)
    expected = raw[:, :, :T, :A] * got["action_std"] + got["action_mean"]
    np.testing.assert_allclose(chunks, expected, rtol=1e-5, atol=1e-6)


def test_verified_policy_closed_loop_episode_over_real_smolvla(record: Path) -> None:
    ep = json.loads((record / "episode.json").read_text())
    assert ep["decisions"] >= 1
    assert ep["model_calls"] == ep["decisions"]  # one LeRobot call per chunk boundary ...
    assert ep["model_batch"] == [K * M] * ep["decisions"]  # ... holding all K·M candidates
    assert ep["first_call_tasks"] == _expected_tasks()
    assert ep["success"] or ep["steps"] == 50  # the episode ran to success or to the horizon
    assert ep["steps"] <= T * ep["decisions"]
    assert ep["action_shapes"] == [[T, A]] * ep["decisions"] and ep["actions_finite"]
    grids = np.asarray(ep["score_grids"])
    assert grids.shape == (ep["decisions"], K, M) and np.isfinite(grids).all()
    # hierarchical selection (paper §3.3): k* maximises the rephrase mean, j* the score within row k*
    for grid, (k, j) in zip(grids, ep["chosen"]):
        assert k == int(np.argmax(grid.mean(axis=1))) and j == int(np.argmax(grid[k]))
    assert ep["lerobot_version"] == "0.7.1"
