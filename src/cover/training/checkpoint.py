"""Resumable training checkpoints: the model via `Verifier.save_pretrained`, the rest via safetensors + JSON.

A checkpoint folder `step-XXXXXXXX/` holds config.json + model.safetensors (a loadable verifier) and
trainer_state.safetensors (optimizer moments, RNG states, loss parameters) + trainer_state.json (step, optimizer
hyper-parameters, resolved config). Nothing is pickled. The folder is assembled under a temporary name and
renamed into place, so an interrupted save leaves the previous checkpoint as the newest complete one.
trainer_state.json records the sha256 of trainer_state.safetensors (config.json that of model.safetensors);
`latest_checkpoint` returns the newest folder whose files all match, so a checkpoint damaged after it was
written (truncated by a full disk, a flipped bit) is skipped, with a warning, for the one before it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from cover.integrity import SHA256_KEY, file_sha256, verify_sha256
from cover.verifier import read_checkpoint

log = logging.getLogger(__name__)

STATE_TENSORS = "trainer_state.safetensors"
STATE_JSON = "trainer_state.json"
_STEP_DIR = re.compile(r"^step-(\d{8})$")


class ResumeError(RuntimeError):
    """A checkpoint cannot be resumed from (damaged, or written by an incompatible run)."""


@dataclass
class TrainerState:
    """Everything besides the model weights that a resumed run needs."""

    step: int  # optimizer steps completed
    tensors: dict[
        str, torch.Tensor
    ]  # optimizer moments ("optim.<param>.<name>"), RNG ("rng.*"), "loss.*" params
    meta: dict[str, Any]  # JSON: step, optimizer param groups and scalar state, config, metrics


def step_dir(root: Path, step: int) -> Path:
    return Path(root) / f"step-{step:08d}"


def list_checkpoints(root: Path) -> list[Path]:
    """Complete checkpoint folders under `root`, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if _STEP_DIR.match(p.name) and (p / STATE_JSON).is_file()]
    return sorted(found, key=lambda p: p.name)


def checkpoint_damage(folder: Path) -> str | None:
    """Why `folder` cannot be resumed from (a file missing, unreadable or not matching its sha256), or None."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / STATE_JSON).read_text())
        verify_sha256(folder / STATE_TENSORS, meta.get(SHA256_KEY, {}).get(STATE_TENSORS), ResumeError)
        if SHA256_KEY not in meta:  # written before digests were recorded: at least it must parse
            load_file(str(folder / STATE_TENSORS))
        read_checkpoint(folder)  # the model: sha256 of model.safetensors, finite weights, config
    except Exception as e:  # any failure means: not this one
        return f"{type(e).__name__}: {e}"
    return None


def latest_checkpoint(root: Path) -> Path | None:
    """The newest intact checkpoint under `root` (damaged newer ones are logged and skipped), or None."""
    for folder in reversed(list_checkpoints(root)):
        damage = checkpoint_damage(folder)
        if damage is None:
            return folder
        log.warning("skipping damaged checkpoint %s (%s); trying the one before it", folder, damage)
    return None


# -- optimizer and RNG state as flat tensors + JSON -------------------------------------------------------------
def optimizer_state(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split `optimizer.state_dict()` into tensors (safetensors) and JSON-safe scalars / param groups."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, state in sd["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{index}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer_state(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    for index, values in meta.get("scalars", {}).items():
        state.setdefault(int(index), {}).update(values)
    groups = meta["param_groups"]
    current = optimizer.state_dict()["param_groups"]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in current]:
        raise ResumeError(
            "the checkpoint's optimizer covers a different set of parameters than this run's model "
            f"({[len(g['params']) for g in groups]} vs {[len(g['params']) for g in current]} per group)"
        )
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def rng_state() -> dict[str, torch.Tensor]:
    out = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            out[f"rng.cuda.{i}"] = s
    return out


def set_rng_state(tensors: dict[str, torch.Tensor]) -> None:
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


# -- save / load ------------------------------------------------------------------------------------------------
def save_checkpoint(root: Path, model: Any, state: TrainerState, keep: int) -> Path:
    """Write `root/step-XXXXXXXX` atomically (model via `model.save_pretrained`), then prune to `keep` newest."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = step_dir(root, state.step)
    parent = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=root))
    try:
        tmp = parent / "ckpt"
        model.save_pretrained(tmp)
        save_file(
            {k: v.detach().cpu().contiguous() for k, v in state.tensors.items()}, str(tmp / STATE_TENSORS)
        )
        digests = {STATE_TENSORS: file_sha256(tmp / STATE_TENSORS)}
        (tmp / STATE_JSON).write_text(
            json.dumps({**state.meta, "step": state.step, SHA256_KEY: digests}, indent=1, default=str) + "\n"
        )
        if final.exists():  # a re-run of the same step: replace it
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(parent, ignore_errors=True)
    for old in list_checkpoints(root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    log.info("saved checkpoint %s", final)
    return final


def load_trainer_state(folder: Path) -> TrainerState:
    folder = Path(folder)
    try:
        meta = json.loads((folder / STATE_JSON).read_text())
        tensors = load_file(str(folder / STATE_TENSORS))
    except (OSError, json.JSONDecodeError) as e:
        raise ResumeError(
            f"{folder} is not a readable training checkpoint ({e}); delete it to start over"
        ) from e
    except Exception as e:  # safetensors raises its own error type on truncated files
        raise ResumeError(f"{folder}/{STATE_TENSORS} is corrupt ({type(e).__name__}: {e})") from e
    return TrainerState(step=int(meta["step"]), tensors=tensors, meta=meta)
