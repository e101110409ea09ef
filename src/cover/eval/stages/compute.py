"""Stage `compute`: training FLOPs of the two policies and the verifier ensemble, relative to the base policy."""

from __future__ import annotations

from typing import Any

import numpy as np

from cover.eval.artifacts import write_json_atomic
from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, load_verifier, save_manifest, verifier_windows
from cover.eval.progress import Hooks


def compute_costs(state: DemoState) -> list[dict[str, Any]]:
    """Training FLOPs of the base policy, the augmented policy and the verifier ensemble, relative to the base."""
    import torch

    from cover.data.augment import rephrase_pairs
    from cover.eval.compute import TrainingCost, cost_table, verifier_train_cost

    m = state.manifest
    costs = []
    for name, label in (("base", "base policy"), ("inst_aug", "policy w/ inst. aug.")):
        t = m["policies"][name]["training"]
        costs.append(TrainingCost(label, t["flops_per_sample"], t["samples_seen"], t["one_time_flops"], "measured (policy trainer)"))
    for r, rnd in enumerate(m.get("dagger", {}).get("rounds", [])):
        t = rnd["driver_training"]
        costs.append(TrainingCost(f"DAgger driver policy, round {r} (drives both policies' DAgger episodes)",
                                  t["flops_per_sample"], t["samples_seen"], t["one_time_flops"],
                                  "measured (policy trainer); the driven rollouts are not counted"))
    aug = m["policies"]["inst_aug"]["training"]
    variants = float(aug.get("instruction_variants", 1.0))
    costs.append(
        TrainingCost(
            f"policy w/ inst. aug., equal epochs over the {variants:.1f}x augmented set",
            aug["flops_per_sample"], int(aug["samples_seen"] * variants), aug["one_time_flops"],
            "extrapolated: measured per-sample FLOPs × samples an equal-epoch run over the augmented set would see",
        )
    )
    v = m["verifier"]
    verifier = load_verifier(m)
    probe = state.train.subset(np.arange(min(16, len(state.train))))
    trained_on = verifier_windows(state)
    pairs = rephrase_pairs(trained_on, state.bank, None)
    costs.append(
        verifier_train_cost(
            verifier,
            torch.from_numpy(probe.images), torch.from_numpy(probe.histories), torch.from_numpy(probe.chunks),
            torch.from_numpy(probe.history_mask), torch.from_numpy(probe.chunk_mask),
            [probe.instruction(i) for i in range(len(probe))],
            num_images=len(trained_on), num_texts=len(pairs.texts),
            # each step's rows: the batch's pairs plus its mirrored pairs (NegativesConfig.mirror)
            pairs_seen=v["steps"] * (v["batch_size"] + round(v.get("negatives", {}).get("mirror", 0.0) * v["batch_size"])),
            members=v["ensemble"],
        )
    )
    return cost_table(costs)


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    folder = state.out / "compute"
    table = compute_costs(state)
    write_json_atomic(folder / "compute.json", table)
    state.manifest["compute"] = {"json": str(folder / "compute.json")}
    save_manifest(state)
    hooks.done("compute", ", ".join(f"{c['name']}: {c['total_flops']:.2g} ({c['relative']:.2f}x)" for c in table))
