"""*Diagnostic* closed-loop tables (issue 9, "Diagnostics that bound the problem"), never deployable modes.

The rows `rephrase_<k>` (`cover.eval.agents.row_spec`) run the base policy with rephrase k of base+cover's set
fixed for the whole rollout. Per task they show how much choosing a rephrase alone could give (the best
rephrase's success against the mean over rephrases), and whether base+cover, which picks a rephrase at every
chunk (paper Alg. 2), mostly picks a good one. The `oracle` row needs no table of its own: it is a row of the
main table (`cover.eval.report.closed_loop_markdown`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cover.eval.report import ID_TASKS, OOD_TASKS, markdown_table

REPHRASE_ROW_PREFIX = "rephrase_"
GOOD_REPHRASE_MARGIN = 10.0  # percentage points below the best rephrase that still count as a good rephrase


def rephrase_index(row: str) -> int | None:
    """k of a diagnostic row "rephrase_<k>", else None."""
    suffix = row[len(REPHRASE_ROW_PREFIX) :] if row.startswith(REPHRASE_ROW_PREFIX) else ""
    return int(suffix) if suffix.isdigit() else None


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{float(v):.1f}"


def oracle_rephrase_markdown(
    results: dict[str, Any], episodes: Sequence[Any], cover_row: str = "base+cover", margin: float = GOOD_REPHRASE_MARGIN
) -> str:
    """Per task: the best fixed rephrase and its success, the mean over rephrases, `cover_row`'s most-selected
    rephrase (over all its decisions: `episodes`' per-decision `rephrases`) with its fixed-rephrase success, and
    whether it is good (within `margin` points of the best). "" when `results` holds no rephrase_<k> rows."""
    rows = {k: r for name, r in results["rows"].items() if (k := rephrase_index(name)) is not None}
    if not rows:
        return ""
    tasks = [t for t in ID_TASKS + OOD_TASKS if any(t in r["tasks"] for r in rows.values())]
    tasks += sorted({t for r in rows.values() for t in r["tasks"]} - set(tasks))
    table = []
    for task in tasks:
        success = {k: r["tasks"][task]["mean"] for k, r in sorted(rows.items()) if task in r["tasks"]}
        best_k = max(success, key=lambda k: (success[k], -k))  # ties to the lowest k
        choices = [k for e in episodes if e.row == cover_row and e.task == task for k in e.rephrases]
        chosen, chosen_success, good = "–", "–", "–"
        if choices:
            picked = max(set(choices), key=lambda k: (choices.count(k), -k))
            chosen = f"{picked} ({100 * choices.count(picked) / len(choices):.0f} % of decisions)"
            if picked in success:
                chosen_success = _pct(success[picked])
                good = "yes" if success[picked] >= success[best_k] - margin else "no"
        mean = float(np.mean(list(success.values())))
        table.append([task, best_k, _pct(success[best_k]), _pct(mean), chosen, chosen_success, good])
    headers = ["task", "best rephrase k", "its success", "mean over rephrases", f"{cover_row}: most selected k",
               "its success", f"good (within {margin:.0f} pts of best)"]
    return markdown_table(headers, table)
