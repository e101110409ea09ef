"""*Diagnostic* closed-loop tables (issue 9, "Diagnostics that bound the problem"), never deployable modes.

The rows `rephrase_<k>` (`cover.eval.agents.row_spec`) run the base policy with rephrase k of base+cover's set
fixed for the whole rollout. Per task they show how much choosing a rephrase alone could give (the best
rephrase's success against the mean over rephrases), and whether base+cover, which picks a rephrase at every
chunk (paper Alg. 2), mostly picks a good one. The `oracle` row needs no table of its own: it is a row of the
main table (`cover.eval.report.closed_loop_markdown`).

The same rows, one outcome per (layout, k), also value any rule that picks the rephrase once, at an
episode's first decision (`VerifyConfig.rephrase_boot`), without a closed loop per rule: rule r picking k_r(l)
at layout l is worth the mean over layouts of the rephrase_<k_r(l)> row's outcome there
(`first_choice_outcomes`, `first_choice_markdown`; `benchmarks/boot_choice.py` computes the first decision's
grids and runs it). It is a replay: the rule's own rollout would differ from the rephrase row's only in its
first chunk (the verifier's pick instead of one sample) and in the policy's noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cover.eval.report import ID_TASKS, OOD_TASKS, markdown_table, task_split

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


Layout = tuple[str, str, int, int]  # (task, instruction, seed, episode): one layout of the closed loop


def rephrase_outcomes(episodes: Sequence[Any]) -> dict[Layout, np.ndarray]:
    """{layout: (K,) success of each rephrase_<k> row there} from closed-loop episodes (rows rephrase_0 ..
    rephrase_{K-1}, each over the same layouts). A layout some k did not run is an error naming both."""
    per: dict[Layout, dict[int, float]] = {}
    ks: set[int] = set()
    for e in episodes:
        k = rephrase_index(e.row)
        if k is None:
            continue
        ks.add(k)
        per.setdefault((e.task, e.instruction, int(e.seed), int(e.episode)), {})[k] = float(e.success)
    if not per:
        raise ValueError("no rephrase_<k> rows among these episodes; run cover eval closed-loop --rows "
                         "rephrase_0 .. rephrase_<K-1> on the same layouts first")
    if ks != set(range(len(ks))):
        raise ValueError(f"rephrase rows must be rephrase_0 .. rephrase_<K-1> without gaps, got k = {sorted(ks)}")
    out = {}
    for layout, got in per.items():
        missing = sorted(set(range(len(ks))) - set(got))
        if missing:
            raise ValueError(f"layout {layout} has no outcome for rephrase k = {missing}; the rows must share layouts")
        out[layout] = np.array([got[k] for k in range(len(ks))], dtype=np.float64)
    return out


def first_choice_outcomes(
    outcomes: dict[Layout, np.ndarray], picks: dict[Layout, int | np.ndarray]
) -> dict[str, list[float]]:
    """Per task, the outcome of the rephrase each layout's rule picked, in sorted layout order (paired across
    rules). A pick may be an int k or a (K,) weight vector (e.g. uniform for "a random rephrase": its expected
    outcome). Every layout of `outcomes` needs a pick."""
    per: dict[str, list[float]] = {}
    for layout in sorted(outcomes):
        if layout not in picks:
            raise KeyError(f"no pick for layout {layout}")
        y, pick = outcomes[layout], picks[layout]
        if np.ndim(pick) == 0:
            if not 0 <= int(pick) < len(y):
                raise ValueError(f"pick {pick} at layout {layout} is outside the K = {len(y)} rephrases")
            value = float(y[int(pick)])
        else:
            w = np.asarray(pick, dtype=np.float64)
            if w.shape != y.shape or w.min() < 0 or not np.isclose(w.sum(), 1.0):
                raise ValueError(f"a weight pick must be {y.shape} non-negative weights summing to 1, got {w}")
            value = float(w @ y)
        per.setdefault(layout[0], []).append(value)
    return per


def first_choice_markdown(
    outcomes: dict[Layout, np.ndarray], rules: dict[str, dict[Layout, Any]], reference: str, seed: int = 0
) -> str:
    """One row per first-decision rule: per-task success (%), ID / OOD averages and the paired bootstrap
    difference against rule `reference` (same layouts)."""
    from cover.eval.stats import bootstrap_interval

    if reference not in rules:
        raise KeyError(f"reference rule {reference!r} is not among {list(rules)}")
    values = {name: first_choice_outcomes(outcomes, picks) for name, picks in rules.items()}
    tasks = [t for t in ID_TASKS + OOD_TASKS if t in values[reference]]
    tasks += sorted(set(values[reference]) - set(tasks))
    table = []
    for name, per in values.items():
        cells = [f"{100 * np.mean(per[t]):.0f}" for t in tasks]
        for split in ("id", "ood"):
            ts = [t for t in tasks if task_split(t) == split]
            if not ts:
                cells += ["–", "–"]
                continue
            mean = 100 * float(np.mean([np.mean(per[t]) for t in ts]))
            if name == reference:
                cells += [f"{mean:.1f}", "–"]
                continue
            iv = bootstrap_interval([per[t] for t in ts], [values[reference][t] for t in ts], seed=seed).scaled(100.0)
            cells += [f"{mean:.1f}", f"{iv.estimate:+.1f} [{iv.low:+.1f}, {iv.high:+.1f}]"]
        table.append([name, *cells])
    headers = ["rule at the first decision", *tasks, "ID avg", f"ID − {reference}", "OOD avg", f"OOD − {reference}"]
    return markdown_table(headers, table)
