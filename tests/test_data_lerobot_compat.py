"""Our v3.0 datasets load in LeRobot's own `LeRobotDataset` (the `lerobot-dataset` package, import `ledataset`).

That package pins numpy 2, so it lives in a separate venv, which `make test` builds (`make lerobot-venv`:
.venv-lerobot with torch 2.13.0, lerobot-dataset 0.4.4 and torchvision without its deps) and points
COVER_LEROBOT_PYTHON at. When that variable is set, a missing interpreter is a failure, not a skip; the skip
applies only to a bare `pytest` run on a machine without the side venv.
"""

from __future__ import annotations

import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cover.data.lerobot import ACTION_KEY, IMAGE_KEY, STATE_KEY, default_features, write_dataset

REQUIRED = "COVER_LEROBOT_PYTHON" in os.environ
PYTHON = Path(os.environ.get("COVER_LEROBOT_PYTHON", ".venv-lerobot/bin/python"))

# torchvision's PyPI wheel is a CUDA build whose C ops cannot load next to a CPU torch; LeRobot's image path
# only needs torchvision.transforms, so the op registrations are skipped in the child process.
LOADER = textwrap.dedent(
    """
    import sys, numpy as np, torch.library as L
    _orig = L.register_fake
    L.register_fake = lambda op, *a, **k: (lambda f: f) if str(op).startswith("torchvision::") else _orig(op, *a, **k)
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset("local/cover", root=sys.argv[1])
    items = [ds[i] for i in range(len(ds))]
    np.savez(sys.argv[2],
        images=np.stack([(it["IMG"].numpy().transpose(1, 2, 0) * 255).round() for it in items]).astype(np.uint8),
        states=np.stack([it["observation.state"].numpy() for it in items]),
        actions=np.stack([it["action"].numpy() for it in items]),
        episode=np.array([int(it["episode_index"]) for it in items]),
        tasks=np.array([it["task"] for it in items]))
    """
).replace("IMG", IMAGE_KEY)


@pytest.mark.skipif(not REQUIRED and not PYTHON.exists(), reason=f"no lerobot-dataset venv at {PYTHON}: run `make lerobot-venv`")
def test_lerobot_dataset_loads_our_dataset(tmp_path):
    assert PYTHON.exists(), f"COVER_LEROBOT_PYTHON={PYTHON} does not exist: run `make lerobot-venv`"
    rng = np.random.default_rng(0)
    eps = [
        {
            IMAGE_KEY: rng.integers(0, 256, (n, 24, 24, 3), dtype=np.uint8),
            STATE_KEY: rng.normal(size=(n, 7)).astype(np.float32),
            ACTION_KEY: rng.normal(size=(n, 7)).astype(np.float32),
            "task": task,
        }
        for n, task in ((5, "put carrot on plate"), (7, "put the spoon on the towel"))
    ]
    root = write_dataset(tmp_path / "ds", eps, 5, default_features(24, 7), robot_type="widowx")
    script = tmp_path / "load.py"
    script.write_text(LOADER)
    out = tmp_path / "out.npz"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    proc = subprocess.run([str(PYTHON), str(script), str(root), str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(out)
    np.testing.assert_array_equal(got["images"], np.concatenate([e[IMAGE_KEY] for e in eps]))
    np.testing.assert_array_equal(got["states"], np.concatenate([e[STATE_KEY] for e in eps]))
    np.testing.assert_array_equal(got["actions"], np.concatenate([e[ACTION_KEY] for e in eps]))
    assert got["episode"].tolist() == [0] * 5 + [1] * 7
    assert list(got["tasks"]) == ["put carrot on plate"] * 5 + ["put the spoon on the towel"] * 7
