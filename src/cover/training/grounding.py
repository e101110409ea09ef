"""Grounding: the instruction's words look at the objects they name (an auxiliary verifier loss beyond the paper).

The paper's towers (SigLIP2, §3.2) were pretrained together on image–text pairs, so a text query already finds
the patches of the object it names, and the text-aware attention starts from there. The embedded suite's towers
never met: the MiniLM text tower and the conv net pretrained to localise objects (`cover.backbones.tower`) share
no space, and InfoNCE seldom forces the head to bind a name to a patch. Measured (docs/results.md, "Which objects
the words tell apart"): on fresh training-mix scenes the demo's verifier follows the name for some pairs of
objects and is at chance for others, the OOD tasks' pairs among them (the Red Bull vs the Coke can), although a
linear probe of the tower's tokens tells those two apart.

`grounding_loss` asks for the binding directly, from the privileged scene labels that generated data carries
(`WindowDataset.objects`, training-mix frames only): the first fusion layer's attention, averaged over heads and
text tokens (`VerifierHead.text_attention`), against a target with half its mass at the image position of the
object the row's instruction names and half at its receiver's (a Gaussian over patch centres each). A mirrored
row (`NegativesConfig.mirror`) names its counterfactual's task, so its target moves with the words.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def template_rows(data: Any) -> np.ndarray:
    """(N, 2) int64: per window, the rows in `data.objects` (the object catalogue's order) of the target and the
    receiver its template instruction names; -1 where the template is no (object, receiver) pair of the
    catalogue (e.g. a free-form task string)."""
    from cover.training.negatives import _catalogue

    names, instruction_for = _catalogue(data)
    lookup: dict[str, tuple[int, int]] = {}
    for t, target in enumerate(names):
        for r, receiver in enumerate(names):
            if t == r:
                continue
            try:
                text = instruction_for(target, receiver)
            except (KeyError, ValueError, AttributeError):
                continue
            if text and text not in lookup:
                lookup[text] = (t, r)
    per_task = np.array([lookup.get(task, (-1, -1)) for task in data.tasks], dtype=np.int64).reshape(-1, 2)
    return per_task[np.asarray(data.task_index)]


def patch_grid(patches: int) -> int:
    """The side of a square patch grid of `patches` tokens; an error for a tower whose tokens are not one."""
    grid = math.isqrt(patches)
    if grid * grid != patches:
        raise ValueError(f"grounding needs an image tower whose tokens form a square patch grid; this one gives "
                         f"{patches} tokens (a class token?): set TrainConfig.grounding to 0")
    return grid


def grounding_targets(
    objects: torch.Tensor, named: torch.Tensor, grid: int, sigma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """objects (B, O, 6) scene labels [present, image x, image y, ...] (x right, y down, in [-1, 1]); named (B, K)
    object rows (-1 = none); grid: patches per side; sigma: the Gaussian's std in patches. -> (target (B, P), a
    distribution over the row-major patches with equal mass around each named object in the frame; valid (B,)
    bool, False where none is)."""
    from cover.backbones.tower import patch_centres

    b = objects.shape[0]
    centres = patch_centres(grid).to(objects.device)  # (P, 2), the tower's own patch layout
    rows = named.clamp_min(0)
    picked = objects[torch.arange(b, device=objects.device)[:, None], rows]  # (B, K, 6)
    present = (named >= 0) & (picked[..., 0] > 0.5)  # (B, K)
    d2 = ((picked[..., None, 1:3] - centres) ** 2).sum(-1)  # (B, K, P)
    s = sigma * 2 / grid
    bumps = torch.softmax(-d2 / (2 * s * s), dim=-1) * present[..., None]
    count = present.sum(1)
    target = bumps.sum(1) / count.clamp_min(1)[:, None]
    return target, count > 0


def grounding_loss(attention: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-row cross-entropy of the attention (B, P) against the target (B, P): H(target, attention), 0 where
    not valid -> (B,). Its minimum is the target's entropy, reached where the attention equals the target."""
    ce = -(target * attention.clamp_min(1e-8).log()).sum(-1)
    return ce * valid.to(ce.dtype)


__all__ = ["grounding_loss", "grounding_targets", "patch_grid", "template_rows"]
