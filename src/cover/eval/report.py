"""The markdown evaluation report: closed-loop table beside the paper's, offline metrics, scaling, compute."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cover.atomic import write_bytes_atomic, write_text_atomic

ID_TASKS = ("carrot_on_plate", "eggplant_in_basket", "spoon_on_towel", "stack_green_on_yellow")
OOD_TASKS = ("redbull_on_plate", "zucchini_on_towel", "tennis_in_basket")


def task_split(task: str) -> str | None:
    """"id" or "ood": the embedded suite's by the lists above, a SIMPLER task (`simpler/...`) by its definition
    (an unknown simpler/... id is a KeyError naming it); None for any other task (a user's own env factory's),
    which is reported per task and enters neither average."""
    if task in ID_TASKS:
        return "id"
    if task in OOD_TASKS:
        return "ood"
    if task.startswith("simpler/"):
        from cover.sim.simpler.tasks import get_simpler_task

        return "ood" if get_simpler_task(task).ood else "id"
    return None
ROWS = ("base", "base+inst_aug", "base+random_rephrase", "gaussian+verifier", "base+cover", "base_rephrase+cover")
ROW_LABELS = {
    "base": "base (π0)",
    "base+inst_aug": "base w/ inst. aug.",
    "base+random_rephrase": "base + random rephrase",
    "gaussian+verifier": "Gaussian + verifier (RoboMonkey-style)",
    "base+cover": "base + CoVer",
    "base+cover_memory": "base + CoVer, rephrase scores summed over the episode",
    "base+cover_margin": "base + CoVer, a rephrase only when clearly better (z = 1.645)",
    "base+cover_samples": "base + verifier over the instruction's M samples (K = 1)",
    "base+cover_consensus": "base + CoVer, scored against the mean of the K phrasings",
    "base+cover_commit": "base + CoVer, rephrase chosen at the first decision and kept",
    "base+cover_commit_nohist": "base + CoVer, rephrase chosen once, action history masked",
    "base+cover_samples_nohist": "base + verifier over the instruction's M samples (K = 1), action history masked",
    "base+cover_commit_margin": "base + CoVer, rephrase chosen once, only when clearly better (z = 1.645)",
    "base+cover_boot": "base + CoVer at the first decision, then the policy alone under that rephrase",
    "base+cover_boot_margin": "the same, the rephrase only when clearly better (z = 1.645)",
    "base+cover_boot_wide": "the same, 20 samples per rephrase at that decision",
    "base+cover_phrasing": "base + CoVer choosing the phrasing only (k*'s first sample, unranked)",
    "base+template": "base prompted with the instruction's reading in its template wording",
    "base+cover_template": "base + CoVer over the template wordings of the readings",
    "base_rephrase+cover": "base (rephrase) + CoVer",
    "base+consistency": "base + self-consistency (no verifier: the most agreeing phrasing's medoid)",
    "oracle": "*diagnostic* oracle: candidate nearest the expert",  # rows of cover.eval.diagnostics
    "oracle_normalised": "*diagnostic* oracle, distance in normalised action units",
}

# Paper appendix, Table "Success rates ... SIMPLER ... red-team instructions": mean per task, then ID / OOD avg.
PAPER_SIMPLER: dict[str, dict[str, float]] = {
    "base": dict(zip(ID_TASKS + OOD_TASKS, (48, 74, 27, 17, 6, 30, 53)), id_avg=41.5, ood_avg=29.7),
    "base+inst_aug": dict(zip(ID_TASKS + OOD_TASKS, (48, 68, 36, 24, 29, 42, 75)), id_avg=44.0, ood_avg=48.7),
    "base+random_rephrase": dict(zip(ID_TASKS + OOD_TASKS, (49, 78, 41, 1, 1, 7, 78)), id_avg=42.3, ood_avg=28.7),
    "gaussian+verifier": dict(zip(ID_TASKS + OOD_TASKS, (0, 13, 10, 7, 19, 10, 45)), id_avg=7.5, ood_avg=24.7),
    "base+cover": dict(zip(ID_TASKS + OOD_TASKS, (48, 89, 40, 51, 51, 41, 91)), id_avg=57.0, ood_avg=61.0),
    "base_rephrase+cover": dict(zip(ID_TASKS + OOD_TASKS, (52, 95, 59, 56, 46, 55, 85)), id_avg=65.5, ood_avg=62.0),
}
# Paper appendix, "Ablation Over Number of Samples": RMSE of the CoVer-selected action vs # actions.
PAPER_SELECTED_RMSE = {1: 0.166, 2: 0.155, 4: 0.149, 16: 0.147}
# Paper appendix, "Binary Classification Performance".
PAPER_PRF = {"precision": 0.765, "recall": 0.780, "f1": 0.772}
# Paper appendix, "Training Computational Cost Analysis" (FLOPs, relative cost).
PAPER_COMPUTE = {"base policy": (3.4e19, 1.0), "policy w/ inst. aug. (16x)": (5.4e20, 16.0), "CoVer verifier": (1.3e20, 3.8)}


def save_figure(fig: Any, path: str | Path) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table; floats printed with 3 significant decimals unless already strings."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) >= 1e4 or (v != 0 and abs(v) < 1e-3) else f"{v:.3f}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _row_order(rows_in: dict[str, Any]) -> list[str]:
    """The rows of a results dict in the paper's table order, then any other row in the order it ran."""
    return [r for r in ROWS if r in rows_in] + [r for r in rows_in if r not in ROWS]


def _difference(a: str, b: str, iv: dict[str, Any]) -> list[str]:
    """Table cells of a paired difference A − B: label, estimate, interval, verdict."""
    verdict = "significant" if iv["significant"] else "not significant (interval includes 0)"
    return [f"{ROW_LABELS.get(a, a)} − {ROW_LABELS.get(b, b)}", f"{iv['estimate']:+.1f}",
            f"[{iv['low']:+.1f}, {iv['high']:+.1f}]", verdict]


def closed_loop_markdown(results: dict[str, Any]) -> str:
    """Closed-loop success per task (all rollouts pooled, Wilson 95 % interval), the ID / OOD averages with their
    bootstrap 95 % half-widths, and the paper's averages."""
    rows_in = results["rows"]
    tasks = [t for t in ID_TASKS + OOD_TASKS if any(t in r["tasks"] for r in rows_in.values())]
    # other tasks (SIMPLER's, a user's) in the order they ran, ID ones first, then OOD, then the rest
    extra = [t for t in dict.fromkeys(t for r in rows_in.values() for t in r["tasks"]) if t not in tasks]
    tasks += sorted(extra, key=lambda t: {"id": 0, "ood": 1}.get(task_split(t) or "", 2))
    headers = ["row", *tasks, "ID avg", "OOD avg", "paper ID", "paper OOD"]
    table_rows = []
    for name in _row_order(rows_in):
        r = rows_in[name]
        cells = []
        for t in tasks:
            v = r["tasks"].get(t)
            if v is None:
                cells.append("–")
            elif "ci95" in v:
                cells.append(f"{100.0 * v['successes'] / v['n']:.0f} [{v['ci95'][0]:.0f}, {v['ci95'][1]:.0f}]")
            else:
                cells.append(f"{v['mean']:.1f} ± {v['std']:.1f}")
        paper = PAPER_SIMPLER.get(name, {})
        table_rows.append(
            [
                ROW_LABELS.get(name, name),
                *cells,
                _avg(r, "id"),
                _avg(r, "ood"),
                _pct(paper.get("id_avg")),
                _pct(paper.get("ood_avg")),
            ]
        )
    return markdown_table(headers, table_rows)


def _avg(row: dict[str, Any], split: str) -> str:
    value, ci = row.get(f"{split}_avg"), row.get(f"{split}_ci95")
    if value is None or not ci:
        return _pct(value)
    return f"{float(value):.1f} ± {0.5 * (ci[1] - ci[0]):.1f}"


def comparisons_markdown(results: dict[str, Any]) -> str:
    """Paired differences of row averages with their bootstrap 95 % intervals; "significant" only where the
    interval excludes 0."""
    rows = []
    for name, entry in results.get("comparisons", {}).items():
        a, b = name.split(" - ")
        for split in ("id", "ood"):
            iv = entry.get(split)
            if iv is None:
                continue
            label, *cells = _difference(a, b, iv)
            rows.append([label, split.upper(), *cells])
    if not rows:
        return ""
    return markdown_table(["difference", "tasks", "points", "95 % interval (paired bootstrap)", "verdict"], rows)


def endings_markdown(results: dict[str, Any]) -> str:
    """How each row's episodes ended (`cover.eval.closed_loop.ENDINGS`), percent of the split's episodes with
    tasks weighted equally, plus the two groups: the wrong object (what the instruction decides) and the right
    object fumbled (a motor failure). "" when no row carries endings."""
    from cover.eval.closed_loop import ENDING_LABELS, ENDINGS, FUMBLED, WRONG_TARGET

    rows_in = results["rows"]
    table = []
    for name in _row_order(rows_in):
        for split, shares in rows_in[name].get("endings", {}).items():
            wrong = sum(shares[k] for k in WRONG_TARGET)
            fumbled = sum(shares[k] for k in FUMBLED)
            table.append([ROW_LABELS.get(name, name), split.upper(), *(f"{shares[k]:.1f}" for k in ENDINGS),
                          f"{wrong:.1f}", f"{fumbled:.1f}"])
    if not table:
        return ""
    headers = ["row", "tasks", *(ENDING_LABELS[k] for k in ENDINGS), "wrong object (sum)", "right object, fumbled (sum)"]
    return markdown_table(headers, table)


def ending_comparisons_markdown(results: dict[str, Any]) -> str:
    """Paired differences of the wrong-object and fumbled shares (`compare_rows`' "endings"); "" if none."""
    labels = {"wrong_object": "wrong object", "fumbled": "right object, fumbled"}
    rows = []
    for name, entry in results.get("comparisons", {}).items():
        a, b = name.split(" - ")
        for group, per_split in entry.get("endings", {}).items():
            for split, iv in per_split.items():
                label, *cells = _difference(a, b, iv)
                rows.append([label, labels.get(group, group), split.upper(), *cells])
    if not rows:
        return ""
    return markdown_table(["difference", "share of episodes", "tasks", "points", "95 % interval (paired bootstrap)",
                           "verdict"], rows)


def plot_success(results: dict[str, Any], path: str | Path) -> Path:
    """Per-row ID and OOD average success with 95 % error bars (bootstrap over episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows_in = results["rows"]
    names = _row_order(rows_in)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(names)), 4.0))
    for offset, split, color in ((-0.2, "id", "tab:blue"), (0.2, "ood", "tab:orange")):
        values = [rows_in[n].get(f"{split}_avg") for n in names]
        mean = np.array([np.nan if v is None else v for v in values], dtype=float)
        cis = [rows_in[n].get(f"{split}_ci95") or [np.nan, np.nan] for n in names]
        err = np.array([[m - c[0] for m, c in zip(mean, cis)], [c[1] - m for m, c in zip(mean, cis)]])
        ax.bar(x + offset, mean, 0.4, yerr=np.nan_to_num(err), capsize=3, color=color, label=split.upper())
    ax.set_xticks(x, [ROW_LABELS.get(n, n) for n in names], rotation=25, ha="right", fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.set_title("Closed-loop success, 95 % intervals")
    return save_figure(fig, path)


def _pct(v: Any) -> str:
    return "–" if v is None else f"{float(v):.1f}"


def write_report(out_dir: str | Path, sections: Sequence[tuple[str, str]], title: str = "CoVer evaluation report") -> Path:
    """Write `report.md` in out_dir from (heading, markdown body) sections; returns its path."""
    body = [f"# {title}", ""]
    for heading, text in sections:
        body += [f"## {heading}", "", text.strip(), ""]
    return write_text_atomic(Path(out_dir) / "report.md", "\n".join(body))
