"""Rephrase augmentation (paper §3.2, Alg. 1 stage 1): pair every window with every rephrase of its template.

The augmented set is never materialised as images: a pair is (window index, text index), so N rephrases cost
two int64 columns, and the same image features and actions are reused by all N pairs. Pairs of one window share
its index as `window_id`, which the loss turns into the same-target mask.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cover.data.windows import WindowDataset

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RephrasePairs:
    """M (window, instruction) pairs over a dataset; `texts` holds each unique instruction once."""

    window: np.ndarray  # (M,) int64 index into the dataset, also the pair's window_id
    text: np.ndarray  # (M,) int64 index into `texts`
    texts: list[str]  # unique instruction strings (templates and rephrases)

    def __len__(self) -> int:
        return int(self.window.shape[0])


def load_rephrase_bank(path: str | Path) -> dict[str, list[str]]:
    """Read and validate a bank JSON {template: [rephrase, ...]}."""
    path = Path(path)
    try:
        bank = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"rephrase bank {path} does not exist; build one with `cover data rephrase-bank`"
        ) from None
    except json.JSONDecodeError as e:
        raise ValueError(f"rephrase bank {path} is not valid JSON ({e})") from e
    return validate_bank(bank, source=str(path))


def validate_bank(bank: object, source: str = "rephrase bank") -> dict[str, list[str]]:
    if not isinstance(bank, dict):
        raise ValueError(
            f"{source} must be a JSON object {{template: [rephrases]}}, got {type(bank).__name__}"
        )
    for template, rephrases in bank.items():
        if not isinstance(rephrases, list) or not all(isinstance(r, str) and r.strip() for r in rephrases):
            raise ValueError(f"{source}: entry {template!r} must map to a list of non-empty strings")
    return {str(k): list(v) for k, v in bank.items()}


def instruction_sets(
    tasks: list[str], bank: dict[str, list[str]] | None, max_rephrases: int | None = None
) -> list[list[str]]:
    """Per task template, its instruction set I(l): the template first, then its distinct rephrases.

    `max_rephrases` caps |I(l)| (template included), e.g. 8 or 16 for the paper's 8x / 16x subsets.
    """
    if max_rephrases is not None and max_rephrases < 1:
        raise ValueError(
            f"max_rephrases must be >= 1 (the template itself counts as one), got {max_rephrases}"
        )
    if bank is not None and bank and not set(tasks) & set(bank):
        raise ValueError(
            f"the rephrase bank has none of the dataset's {len(tasks)} task instructions as a key "
            f"(e.g. {tasks[0]!r}); it was built for another dataset"
        )
    missing = [t for t in tasks if bank is not None and t not in bank]
    if missing:
        log.warning(
            "%d of %d templates have no rephrases in the bank, e.g. %r", len(missing), len(tasks), missing[0]
        )
    sets = []
    for template in tasks:
        seen = dict.fromkeys([template, *((bank or {}).get(template, []))])  # ordered de-duplication
        sets.append(list(seen)[:max_rephrases])
    return sets


def rephrase_pairs(
    dataset: WindowDataset, bank: dict[str, list[str]] | None, max_rephrases: int | None = None
) -> RephrasePairs:
    """Alg. 1 stage 1: each window paired with each instruction of I(its template); no bank -> templates only."""
    sets = instruction_sets(dataset.tasks, bank, max_rephrases)
    texts = list(dict.fromkeys(t for s in sets for t in s))
    position = {t: i for i, t in enumerate(texts)}
    per_task = [np.asarray([position[t] for t in s], dtype=np.int64) for s in sets]
    counts = np.asarray([len(s) for s in sets], dtype=np.int64)[dataset.task_index]  # (N,) pairs per window
    window = np.repeat(np.arange(len(dataset), dtype=np.int64), counts)
    text = (
        np.concatenate([per_task[k] for k in dataset.task_index]) if len(dataset) else np.zeros(0, np.int64)
    )
    return RephrasePairs(window=window, text=text.astype(np.int64), texts=texts)
