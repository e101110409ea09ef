"""The demo's manifest (`artifacts/demo/manifest.json`): what every stage produced, so `cover eval ...` finds the
last demo's checkpoints and `--resume` skips finished stages; `DemoState` is the same in memory."""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cover.eval.artifacts import write_json_atomic

DEFAULT_OUT = Path("artifacts/demo")
MANIFEST = "manifest.json"
# the packages whose versions decide a fixed-step run's floats (physics, kernels, tokenisation) beside the seed
ENVIRONMENT_PACKAGES = ("torch", "numpy", "mujoco", "gymnasium", "transformers", "safetensors", "mani-skill", "cover")


@dataclass
class DemoState:
    """What the stages produced so far (paths are relative to nothing: absolute or cwd-relative)."""

    out: Path
    manifest: dict[str, Any] = field(default_factory=dict)
    train: Any = None  # WindowDataset for policy / verifier training
    verifier_extra: Any = None  # WindowDataset the verifier also trains on (DemoConfig.verifier_extra_episodes)
    dagger: Any = None  # WindowDataset of the DAgger rounds' windows the policies also train on (stage policies)
    heldout: Any = None  # WindowDataset of unseen layouts
    bank: dict[str, list[str]] | None = None  # training rephrase bank {template: [rephrases]}
    heldout_phrasings: dict[str, list[str]] | None = None  # rephrases never trained on, per template
    testtime_bank: dict[str, list[str]] | None = None  # test-time rephrases per held-out template
    timings: dict[str, float] = field(default_factory=dict)
    # jobs of later stages to run beside this stage's processes ({stage: policies.Job}, `Stage.beside`), and the
    # summaries of those that ran ({stage: summary}): the later stage then records instead of training
    beside: dict[str, Any] = field(default_factory=dict)
    beside_done: dict[str, Any] = field(default_factory=dict)


def cpu_model() -> str:
    """The CPU's model name (`/proc/cpuinfo`), else what `platform.processor()` says, else "unknown"."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def environment() -> dict[str, Any]:
    """What decides a fixed-step run's floats besides its seed and thread count (`manifest["environment"]`):
    the package versions, the CPU and the instruction set torch's kernels dispatch to on it. Two same-seed demos
    are bit-identical only where these match; where they differ, they are the first place to look."""
    from importlib import metadata

    import torch

    packages: dict[str, str | None] = {}
    for name in ENVIRONMENT_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {
        "python": platform.python_version(),
        "packages": packages,
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def environment_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Where two runs' `environment()` records differ, one "key: A -> B" line each (packages by name)."""
    lines = []
    for key in sorted(set(a) | set(b)):
        if key == "packages":
            pa, pb = a.get(key) or {}, b.get(key) or {}
            lines += [f"{name}: {pa.get(name)} -> {pb.get(name)}" for name in sorted(set(pa) | set(pb))
                      if pa.get(name) != pb.get(name)]
        elif a.get(key) != b.get(key):
            lines.append(f"{key}: {a.get(key)} -> {b.get(key)}")
    return lines


def save_manifest(state: DemoState) -> None:
    """Write the manifest atomically (after every stage, so a crash keeps what finished)."""
    write_json_atomic(state.out / MANIFEST, state.manifest)


def load_manifest(out: str | Path = DEFAULT_OUT) -> dict[str, Any]:
    """The manifest of the last demo run in `out`, with a clear error when there is none."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"no demo manifest at {path}; run `cover demo --preset quick` (or `make demo`) first")
    return json.loads(path.read_text())


def state_from_manifest(manifest: dict[str, Any], out: str | Path | None = None) -> DemoState:
    """Reload the data a finished demo run trained and evaluated on."""
    from cover.data.windows import WindowDataset

    d = manifest.get("data")
    if not d:
        raise ValueError("the manifest records no data stage; rerun `cover demo`")
    state = DemoState(out=Path(out) if out else Path(d["train"]).parent.parent, manifest=manifest)
    state.train, state.heldout = WindowDataset.load(d["train"]), WindowDataset.load(d["heldout"])
    if "verifier_extra" in d:
        state.verifier_extra = WindowDataset.load(d["verifier_extra"]["file"])
    dagger = manifest.get("dagger")
    if dagger:
        state.dagger = WindowDataset.load(dagger["file"])
    state.bank = json.loads(Path(d["bank"]).read_text())
    state.heldout_phrasings = json.loads(Path(d["heldout_phrasings"]).read_text())
    state.testtime_bank = json.loads(Path(d["testtime_rephrases"]).read_text())
    return state


def read_json(path: str | None) -> Any:
    """The JSON artifact at `path`, or None when no path is recorded or the file is gone."""
    return json.loads(Path(path).read_text()) if path and Path(path).is_file() else None


def verifier_windows(state: DemoState, dagger: bool | None = None) -> Any:
    """The windows the demo's verifier trains and validates on: the policy's expert demos, then the verifier's extra
    demos, then (with `dagger`) the DAgger rounds' windows of the expert demos' templates (the bank rephrases no
    other). `dagger` None: as the manifest's verifier was trained (`manifest["verifier"]["dagger_windows"]`)."""
    if dagger is None:
        dagger = bool(state.manifest.get("verifier", {}).get("dagger_windows"))
    if dagger and state.dagger is None:
        raise ValueError("the verifier is to train on DAgger windows but the demo ran no DAgger round; set "
                         "policy_dagger_rounds > 0 or verifier_dagger False")
    parts = [state.train]
    if state.verifier_extra is not None:
        parts.append(state.verifier_extra)
    if dagger:
        parts.append(state.dagger.of_templates(state.train.tasks))
    if len(parts) == 1:
        return state.train
    from cover.data.windows import concat_windows

    return concat_windows(parts)


def policy_windows(state: DemoState) -> Any:
    """The windows the demo's policies train on: the expert demos, then the DAgger rounds' windows."""
    if state.dagger is None:
        return state.train
    from cover.data.windows import concat_windows

    return concat_windows([state.train, state.dagger])


def load_policy(state_or_manifest: DemoState | dict[str, Any], name: str) -> Any:
    """The demo's policy `name` ("base" or "inst_aug")."""
    from cover.policies.flow import FlowPolicy

    manifest = state_or_manifest.manifest if isinstance(state_or_manifest, DemoState) else state_or_manifest
    return FlowPolicy.from_pretrained(manifest["policies"][name]["dir"])


def load_verifier(manifest: dict[str, Any]) -> Any:
    """The demo's verifier (or ensemble), in eval mode."""
    from cover.ensemble import load_verifier as load

    v = load(manifest["verifier"]["dir"])
    v.eval()
    return v
